apiVersion: 1
providers:
  - name: rci
    folder: RCI
    type: file
    options:
      path: /var/lib/grafana/dashboards
