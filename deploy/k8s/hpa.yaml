# More replicas when the live sessions per pod pass 20 (of the 25 a replica held on the
# slowest measured machine), CPU as a fallback. The sessions metric reaches the HPA
# through the Prometheus adapter (deploy/k8s/prometheus-adapter-values.yaml maps
# gesturestream_sessions_held to the pods' custom metric of that name).
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: gesturestream
  labels:
    app.kubernetes.io/name: gesturestream
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: gesturestream
  minReplicas: 3
  maxReplicas: 50
  metrics:
    - type: Pods
      pods:
        metric:
          name: gesturestream_sessions_held
        target:
          type: AverageValue
          averageValue: "20"
    - type: Resource
      resource:
        name: cpu
        target:
          type: Utilization
          averageUtilization: 70
  behavior:
    scaleDown:
      # A pod scaled away drains for up to 5 minutes: scale down slowly, one at a time.
      stabilizationWindowSeconds: 600
      policies:
        - type: Pods
          value: 1
          periodSeconds: 300
