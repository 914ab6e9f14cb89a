# Prometheus for mintrl services on hosts you name: `mintrl up` on this machine (the targets in
# targets/ are its default ports: learner 7460, evaluator 7461, actors 7462...), or a learner and
# actors on several machines (edit targets/*.yml; Prometheus re-reads them while it runs).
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
  - job_name: mintrl-actor
    file_sd_configs:
      - files: ["targets/actors.yml"]
