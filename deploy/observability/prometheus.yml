# Scrapes every RCI service of the compose cluster (RCI_METRICS_LISTEN=0.0.0.0:9464).
global:
  scrape_interval: 5s
scrape_configs:
  - job_name: rci
    static_configs:
      - targets:
          - coordinator:9464
          - redistributor:9464
          - learner:9464
          - actor-1:9464
          - actor-2:9464
