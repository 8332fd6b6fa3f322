# A voluntary disruption (node drain, cluster upgrade) takes one pod at a time: its sessions drain
# and reconnect to the others while they keep serving.
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: kneecast
  labels: {app.kubernetes.io/name: kneecast}
spec:
  maxUnavailable: 1
  selector:
    matchLabels: {app.kubernetes.io/name: kneecast}
