# Published ports of docker-compose.yml. `docker compose up` (without -f) reads this file by
# itself; with -f name it explicitly:
#   docker compose -f docker-compose.yml -f docker-compose.override.yml -f deploy/compose.gpu.yml up -d
# The learner's Zenoh port is published on every interface (MINTRL_ZENOH_PUBLISH) so that actors on
# other machines can connect; /metrics, Prometheus and Grafana on loopback only (MINTRL_METRICS_PUBLISH).
services:
  learner:
    ports:
      - "${MINTRL_ZENOH_PUBLISH:-0.0.0.0}:${MINTRL_ZENOH_PORT:-7447}:${MINTRL_ZENOH_PORT:-7447}"
      - "${MINTRL_METRICS_PUBLISH:-127.0.0.1}:${MINTRL_LEARNER_METRICS_PORT:-7460}:${MINTRL_LEARNER_METRICS_PORT:-7460}"
  evaluator:
    ports:
      - "${MINTRL_METRICS_PUBLISH:-127.0.0.1}:${MINTRL_EVALUATOR_METRICS_PORT:-7461}:${MINTRL_EVALUATOR_METRICS_PORT:-7461}"
  prometheus:
    ports:
      - "${MINTRL_METRICS_PUBLISH:-127.0.0.1}:${PROMETHEUS_PORT:-9090}:9090"
  grafana:
    ports:
      - "${MINTRL_METRICS_PUBLISH:-127.0.0.1}:${GRAFANA_PORT:-3000}:3000"
