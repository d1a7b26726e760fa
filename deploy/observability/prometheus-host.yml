# A Prometheus on the host scraping the compose cluster through its published /metrics ports
# (deploy/docker-compose.yml: coordinator 9464, redistributor 9465, learner 9466, actor-1
# 9467, actor-2 9468), e.g. Debian's: `prometheus --config.file=deploy/observability/prometheus-host.yml`.
global:
  scrape_interval: 5s
scrape_configs:
  - job_name: rci
    static_configs:
      - targets: ["127.0.0.1:9464"]
        labels: {service: coordinator}
      - targets: ["127.0.0.1:9465"]
        labels: {service: redistributor}
      - targets: ["127.0.0.1:9466"]
        labels: {service: learner}
      - targets: ["127.0.0.1:9467"]
        labels: {service: actor-1}
      - targets: ["127.0.0.1:9468"]
        labels: {service: actor-2}
