# Prometheus for `docker compose --profile monitoring up`: scrapes the learner and the evaluator of
# docker-compose.yml by their service names, and every actor the learner knows, as the learner
# lists them on /sd/actors: the compose replicas (each at its container's address) and actors on
# other machines connected to this learner (`mintrl ray-actors --metrics-port ...`). Alert rules: alerts.yml (shown on Prometheus' /alerts page; add an
# `alerting:` section to send them to an Alertmanager).
# For `mintrl up` or services on other machines use prometheus-local.yml (targets in targets/).
global:
  scrape_interval: 10s
  scrape_timeout: 5s
  evaluation_interval: 10s

rule_files:
  - alerts.yml

scrape_configs:
  - job_name: mintrl-learner
    static_configs:
      - targets: ["learner:7460"]
  - job_name: mintrl-evaluator
    static_configs:
      - targets: ["evaluator:7461"]
  - job_name: mintrl-actor
    http_sd_configs:
      - url: "http://learner:7460/sd/actors"
        refresh_interval: 15s
