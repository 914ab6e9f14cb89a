# Prometheus for `docker compose --profile monitoring up`: scrapes every mintrl service of
# docker-compose.yml by its service name; the actor replicas are found by DNS (one A record per
# replica of the "actor" service). Alert rules: alerts.yml (shown on Prometheus' /alerts page; add an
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
    dns_sd_configs:
      - names: ["actor"]
        type: A
        port: 7462
        refresh_interval: 15s
