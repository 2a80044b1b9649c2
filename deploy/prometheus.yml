# Prometheus scraping tikf: the monitor's /metrics (every family is described in the README's metrics table).
# In the compose stack: `docker compose --profile prometheus up` runs Prometheus beside the demo with this file
# (the monitor serves on monitor:8050; Prometheus' own page on http://127.0.0.1:9090/). Beside `tikf demo --http
# 127.0.0.1:8050` or `tikf monitor --http 127.0.0.1:8050`: replace the target by 127.0.0.1:8050.
# Checked by `promtool check config deploy/prometheus.yml`; tests/pipeline/test_dashboard.py runs Debian's
# Prometheus with it against a live dashboard.
global:
  scrape_interval: 5s  # the monitor's figures change every tick; the services' stats come once a second
  evaluation_interval: 5s
scrape_configs:
  - job_name: tikf-monitor
    metrics_path: /metrics
    static_configs:
      - targets: ["monitor:8050"]
