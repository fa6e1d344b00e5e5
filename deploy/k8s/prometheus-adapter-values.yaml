# Values for the prometheus-community/prometheus-adapter Helm chart (not part of the
# kustomization): the rule that serves gesturestream_sessions_held, scraped from each pod's
# /metrics, as the pods' custom metric the HPA (hpa.yaml) reads.
#   helm install prometheus-adapter prometheus-community/prometheus-adapter -f deploy/k8s/prometheus-adapter-values.yaml
rules:
  custom:
    - seriesQuery: 'gesturestream_sessions_held{namespace!="",pod!=""}'
      resources:
        overrides:
          namespace: {resource: namespace}
          pod: {resource: pod}
      name:
        as: gesturestream_sessions_held
      metricsQuery: 'max(<<.Series>>{<<.LabelMatchers>>}) by (<<.GroupBy>>)'
