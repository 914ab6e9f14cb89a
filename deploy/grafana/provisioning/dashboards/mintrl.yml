# Grafana loads the dashboards in /etc/grafana/dashboards (deploy/grafana/dashboards, mounted
# by docker-compose.yml) into the folder "mintrl".
apiVersion: 1
providers:
  - name: mintrl
    folder: mintrl
    type: file
    disableDeletion: true
    allowUiUpdates: false
    updateIntervalSeconds: 30
    options:
      path: /etc/grafana/dashboards
      foldersFromFilesStructure: false
