# Example Prometheus configuration for one kneecast server (README "Monitoring"):
#   prometheus --config.file=deploy/prometheus.yml
global:
  scrape_interval: 5s
  evaluation_interval: 5s

scrape_configs:
  - job_name: kneecast
    metrics_path: /metrics
    static_configs:
      - targets: ["localhost:8000"]   # host:port of `kneecast serve`; in Docker, the container name
    # With `kneecast serve --auth-token ...` (KNEECAST_AUTH_TOKEN), /metrics needs the token too:
    # authorization:
    #   type: Bearer
    #   credentials: "<the token>"
