# Grafana data source: the Prometheus of docker-compose.yml's monitoring profile.
# Elsewhere, change url to your Prometheus (e.g. http://localhost:9090).
apiVersion: 1
datasources:
  - name: Prometheus
    uid: prometheus
    type: prometheus
    access: proxy
    url: http://prometheus:9090
    isDefault: true
    jsonData:
      timeInterval: 10s
