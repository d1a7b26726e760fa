apiVersion: 1
datasources:
  - name: Prometheus
    uid: rci-prometheus
    type: prometheus
    url: http://prometheus:9090
    isDefault: true
  - name: Loki
    uid: rci-loki
    type: loki
    url: http://loki:3100
