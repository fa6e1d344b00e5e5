# Replicas of `gesturestream serve`. Sizes from docs/BENCHMARKS.md: a replica idles at
# ~340 MiB resident (server 94 MiB + inference child 225 MiB + resource tracker 12 MiB,
# the bundled model loaded) plus ~0.5 MiB a session; two cores (the event loop and the
# inference child) hold about 25 real-time speech sessions on this project's slowest
# measured machine and up to ~100 on a fast hour, hundreds of clip sessions.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: gesturestream
  labels:
    app.kubernetes.io/name: gesturestream
spec:
  replicas: 3
  selector:
    matchLabels:
      app.kubernetes.io/name: gesturestream
  template:
    metadata:
      labels:
        app.kubernetes.io/name: gesturestream
      annotations:
        # For a Prometheus that scrapes by annotation (the HPA's sessions metric comes from it).
        prometheus.io/scrape: "true"
        prometheus.io/port: "8765"
        prometheus.io/path: /metrics
    spec:
      # SIGTERM drains (new sessions refused with `draining`, /readyz 503 so the Service
      # stops sending any; running sessions go on for --drain-grace-s), then the rest get
      # `end` (shutdown) within --shutdown grace (5 s). The pod's grace covers both.
      terminationGracePeriodSeconds: 320
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        seccompProfile:
          type: RuntimeDefault
      affinity:
        podAntiAffinity:  # replicas on different nodes where the cluster has them
          preferredDuringSchedulingIgnoredDuringExecution:
            - weight: 100
              podAffinityTerm:
                topologyKey: kubernetes.io/hostname
                labelSelector:
                  matchLabels:
                    app.kubernetes.io/name: gesturestream
      containers:
        - name: gesturestream
          image: gesturestream
          args: ["serve", "--host", "0.0.0.0", "--drain-grace-s", "300", "--max-sessions", "64"]
          ports:
            - name: websocket
              containerPort: 8765
            - name: tcp
              containerPort: 8766
          startupProbe:  # the model loads in seconds (longer on a cold node)
            httpGet:
              path: /healthz
              port: websocket
            periodSeconds: 2
            failureThreshold: 60
          livenessProbe:  # 200 while draining too: a drain is no reason to restart
            httpGet:
              path: /healthz
              port: websocket
            periodSeconds: 10
            timeoutSeconds: 3
            failureThreshold: 3
          readinessProbe:  # 503 while full, while the inference is too busy for one more speech session, while draining
            httpGet:
              path: /readyz
              port: websocket
            periodSeconds: 2
            timeoutSeconds: 2
            failureThreshold: 1
            successThreshold: 2
          resources:
            requests:
              cpu: "2"
              memory: 512Mi
            limits:
              memory: 1Gi
          securityContext:
            allowPrivilegeEscalation: false
            capabilities:
              drop: ["ALL"]
