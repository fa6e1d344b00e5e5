# One address for every replica. A Service spreads connections, not load: the readiness
# probe takes a full, busy or draining pod out of its endpoints, so new sessions go to
# the others. For least-connections spreading put HAProxy in front (deploy/haproxy/,
# or the HAProxy Kubernetes ingress controller) or run kube-proxy in IPVS mode with `lc`.
apiVersion: v1
kind: Service
metadata:
  name: gesturestream
  labels:
    app.kubernetes.io/name: gesturestream
spec:
  selector:
    app.kubernetes.io/name: gesturestream
  ports:
    - name: websocket
      port: 8765
      targetPort: websocket
    - name: tcp
      port: 8766
      targetPort: tcp
