# One stable address for HTTP and WebSocket clients (ws://kneecast:8000/v1/stream). kube-proxy spreads
# connections, not requests: a streaming session stays on the pod it opened on, and a client closed with
# 1001 by a draining pod reconnects (docs/PROTOCOL.md) and lands on another.
apiVersion: v1
kind: Service
metadata:
  name: kneecast
  labels: {app.kubernetes.io/name: kneecast}
spec:
  selector: {app.kubernetes.io/name: kneecast}
  ports:
    - {name: http, port: 8000, targetPort: http, protocol: TCP}
