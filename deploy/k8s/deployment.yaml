# kneecast on Kubernetes: docs/deploy.md "Kubernetes". One pod = one `kneecast serve` on 2 dedicated
# cores, the machine every figure in docs/performance.md was measured on (4 real-time sessions hold
# p99 <= 10 ms there, `kneecast loadtest --sweep`).
apiVersion: apps/v1
kind: Deployment
metadata:
  name: kneecast
  labels: {app.kubernetes.io/name: kneecast}
spec:
  replicas: 2
  selector:
    matchLabels: {app.kubernetes.io/name: kneecast}
  strategy:
    type: RollingUpdate
    rollingUpdate: {maxSurge: 1, maxUnavailable: 0}  # a new pod is ready (warm) before an old one drains
  template:
    metadata:
      labels: {app.kubernetes.io/name: kneecast}
      annotations:  # the common scrape convention; prometheus-adapter reads kneecast_active_sessions from here
        prometheus.io/scrape: "true"
        prometheus.io/port: "8000"
        prometheus.io/path: /metrics
    spec:
      # The drain, worst case: preStop 5 s (the pod leaves the Service's endpoints before it stops
      # accepting) + shutdown_grace_s 5 s (in-flight forecasts sent, sessions closed with 1001) + uvicorn's
      # HTTP grace (shutdown_grace_s + 5 s) = 20 s; 30 s leaves room before the SIGKILL.
      terminationGracePeriodSeconds: 30
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001  # the image's `kneecast` user
        seccompProfile: {type: RuntimeDefault}
      containers:
        - name: kneecast
          image: kneecast:0.1.0  # docker build -t kneecast:0.1.0 . (the repository's Dockerfile)
          imagePullPolicy: IfNotPresent
          args: [kneecast, serve, --host, 0.0.0.0, --port, "8000"]
          ports:
            - {name: http, containerPort: 8000, protocol: TCP}
          env:
            - {name: KNEECAST_SHUTDOWN_GRACE_S, value: "5"}
            - {name: KNEECAST_MAX_SESSIONS, value: "8"}  # 2x the sweep's 4: beyond, too_many_sessions sends clients to another pod
            - {name: KNEECAST_WS_PING_INTERVAL_S, value: "1"}  # also how a client that stops reading is noticed (max_client_lag_s)
            - {name: KNEECAST_WS_PING_TIMEOUT_S, value: "10"}
            - name: KNEECAST_AUTH_TOKEN  # optional: create the Secret to require a bearer token (health stays public)
              valueFrom:
                secretKeyRef: {name: kneecast-auth, key: token, optional: true}
          resources:
            # Requests = limits, whole cores: Guaranteed QoS, and the static CPU manager may pin the two
            # cores (the event loop and the two inference workers share them, docs/serving.md).
            requests: {cpu: "2", memory: 512Mi}  # RSS ~110 MB idle with both bundled models
            limits: {cpu: "2", memory: 512Mi}
          startupProbe:  # the port opens only once every model is warm: allow up to 60 s for that
            httpGet: {path: /v2/health/live, port: http}
            periodSeconds: 2
            failureThreshold: 30
          readinessProbe:  # 503 while draining: the pod leaves the Service before its sessions close
            httpGet: {path: /v2/health/ready, port: http}
            periodSeconds: 2
            timeoutSeconds: 2
            failureThreshold: 1
          livenessProbe:  # the event loop answers; a restart only when it stops for 30 s
            httpGet: {path: /v2/health/live, port: http}
            periodSeconds: 10
            timeoutSeconds: 3
            failureThreshold: 3
          lifecycle:
            preStop:
              exec: {command: [sleep, "5"]}
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities: {drop: [ALL]}
