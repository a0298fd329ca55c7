# Grafana datasource provisioning: the stack's Prometheus, with a fixed uid that
# the dashboard panels reference (deploy/grafana/dashboards/pcads.json).
apiVersion: 1

datasources:
  - name: Prometheus
    uid: prometheus
    type: prometheus
    access: proxy
    url: http://prometheus:9090
    isDefault: true
    editable: false
    jsonData:
      timeInterval: 5s
      httpMethod: POST
