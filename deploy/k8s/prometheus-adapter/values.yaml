# Helm values for prometheus-community/prometheus-adapter (helm upgrade --install prometheus-adapter
# prometheus-community/prometheus-adapter -n monitoring -f deploy/k8s/prometheus-adapter/values.yaml):
# exposes the sum over models of each pod's kneecast_active_sessions gauge as the custom metric
# kneecast_sessions_per_pod, which deploy/k8s/hpa.yaml scales on.
prometheus:
  url: http://prometheus-server.monitoring.svc
  port: 80
rules:
  default: false
  custom:
    - seriesQuery: 'kneecast_active_sessions{namespace!="",pod!=""}'
      resources:
        overrides:
          namespace: {resource: namespace}
          pod: {resource: pod}
      name:
        matches: ^kneecast_active_sessions$
        as: kneecast_sessions_per_pod
      metricsQuery: sum(<<.Series>>{<<.LabelMatchers>>}) by (<<.GroupBy>>)
