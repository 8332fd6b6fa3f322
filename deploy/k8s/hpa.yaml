# Scale on streaming sessions per pod (kneecast_active_sessions, served by prometheus-adapter under
# the name kneecast_sessions_per_pod: prometheus-adapter/values.yaml), and on CPU as a floor for
# /predict traffic; the HPA follows whichever asks for more pods. Target 3 sessions = 75 % of the 4
# that one 2-core pod holds at p99 <= 10 ms (docs/performance.md, `kneecast loadtest --sweep`).
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: kneecast
  labels: {app.kubernetes.io/name: kneecast}
spec:
  scaleTargetRef: {apiVersion: apps/v1, kind: Deployment, name: kneecast}
  minReplicas: 2
  maxReplicas: 20
  metrics:
    - type: Pods
      pods:
        metric: {name: kneecast_sessions_per_pod}
        target: {type: AverageValue, averageValue: "3"}
    - type: Resource
      resource:
        name: cpu
        target: {type: Utilization, averageUtilization: 70}
  behavior:
    scaleDown:  # a scale-down drains sessions (they reconnect elsewhere): slowly, one pod a minute
      stabilizationWindowSeconds: 300
      policies: [{type: Pods, value: 1, periodSeconds: 60}]
    scaleUp:
      stabilizationWindowSeconds: 0
      policies: [{type: Pods, value: 2, periodSeconds: 30}]
