# Voluntary disruptions (node drains, upgrades) take one replica at a time; each drains.
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: gesturestream
  labels:
    app.kubernetes.io/name: gesturestream
spec:
  maxUnavailable: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: gesturestream
