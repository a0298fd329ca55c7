# Prometheus configuration of the PCADS stack (mounted at /etc/prometheus/prometheus.yml).
# One job per service; the job name is the compose service name, so `job` is the
# "service" label of every series in the dashboard and the alerting rules. The detector and the
# mitm-proxy serve /metrics on their REST port, the simulators on --metrics-port.
global:
  scrape_interval: 5s
  scrape_timeout: 4s
  evaluation_interval: 15s
  external_labels:
    stack: pcads

# Relative to this file: /etc/prometheus/rules.yml in the container (compose mounts it beside
# this file), deploy/prometheus/rules.yml in the repository (promtool check config reads it).
rule_files:
  - rules.yml

scrape_configs:
  - job_name: detector
    static_configs:
      - targets: ["detector:8080"]

  - job_name: mitm-proxy
    static_configs:
      - targets: ["mitm-proxy:8082"]

  - job_name: vehicle-sim
    static_configs:
      - targets: ["vehicle-sim:9101"]

  - job_name: operator-sim
    static_configs:
      - targets: ["operator-sim:9102"]

  - job_name: prometheus
    static_configs:
      - targets: ["localhost:9090"]
