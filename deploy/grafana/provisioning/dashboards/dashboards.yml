# Grafana dashboard provisioning: every JSON file under the mounted dashboards
# directory (compose mounts deploy/grafana/dashboards there) lands in the "PCADS"
# folder; edits in the UI are not saved back, the JSON in git is the source.
apiVersion: 1

providers:
  - name: pcads
    orgId: 1
    folder: PCADS
    type: file
    disableDeletion: true
    allowUiUpdates: false
    updateIntervalSeconds: 30
    options:
      path: /etc/grafana/dashboards
      foldersFromFilesStructure: false
