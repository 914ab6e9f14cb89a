# Prometheus for mintrl services on hosts you name: `mintrl up` on this machine (the targets in
# targets/ are its default ports: learner 7460, evaluator 7461), or a learner and actors on several
# machines (edit targets/*.yml, Prometheus re-reads them while it runs; the actors are found
# through the learner, below).
#   prometheus --config.file=deploy/prometheus/prometheus-local.yml
# Same jobs and alert rules as prometheus.yml (the compose variant), so the Grafana dashboard works
# with either.
global:
  scrape_interval: 10s
  scrape_timeout: 5s
  evaluation_interval: 10s

rule_files:
  - alerts.yml

scrape_configs:
  - job_name: mintrl-learner
    file_sd_configs:
      - files: ["targets/learner.yml"]
  - job_name: mintrl-evaluator
    file_sd_configs:
      - files: ["targets/evaluator.yml"]
  # The actors, wherever they run (`mintrl up`, by hand, `mintrl ray-actors` on other machines):
  # the learner lists every actor that serves /metrics, at the address it told the learner
  # (actor option --metrics-advertise; Ray actors bound to 0.0.0.0 tell their node's address).
  # On another host than the learner, point this at the learner's metrics port.
  - job_name: mintrl-actor
    http_sd_configs:
      - url: "http://127.0.0.1:7460/sd/actors"
        refresh_interval: 15s
