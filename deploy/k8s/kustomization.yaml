# gesturestream on Kubernetes: `kubectl apply -k deploy/k8s` (render: `kubectl kustomize deploy/k8s`).
# Set the image you built and pushed (docker build -t REGISTRY/gesturestream:0.1.0 .):
#   kustomize edit set image gesturestream=REGISTRY/gesturestream:0.1.0
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - deployment.yaml
  - service.yaml
  - hpa.yaml
  - pdb.yaml
images:
  - name: gesturestream
    newTag: 0.1.0
