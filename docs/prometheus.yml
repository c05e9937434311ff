# Example Prometheus scrape config for `neuropilot serve --metrics 127.0.0.1:9100`.
# Run: prometheus --config.file=docs/prometheus.yml
global:
  scrape_interval: 5s
  evaluation_interval: 5s

scrape_configs:
  - job_name: neuropilot
    metrics_path: /metrics
    static_configs:
      - targets: ["127.0.0.1:9100"]
        labels:
          instance: neuropilot-local
