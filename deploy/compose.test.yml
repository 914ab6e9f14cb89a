# Test override (CI): the services of docker-compose.yml on the host's network stack, so that
# nothing uses a Docker bridge network. Use it without docker-compose.override.yml (the published
# ports), with loopback addresses and distinct ports, as tests/test_docker.py does:
#   MINTRL_LISTEN_ADDR=127.0.0.1 MINTRL_LEARNER_HOST=127.0.0.1 MINTRL_METRICS_ADDR=127.0.0.1 \
#   MINTRL_ZENOH_PORT=P0 MINTRL_LEARNER_METRICS_PORT=P1 MINTRL_EVALUATOR_METRICS_PORT=P2 \
#   MINTRL_ACTOR_METRICS_PORT=0 \
#   docker compose -f docker-compose.yml -f deploy/compose.test.yml up -d
# Actors run with /metrics off: replicas sharing one network stack cannot share a port.
# The monitoring profile does not work with this override (host networking gives no service
# names, and deploy/prometheus/prometheus.yml and the Grafana data source use them): run
# Prometheus with deploy/prometheus/prometheus-local.yml instead, as tests/test_prometheus.py does.
services:
  learner:
    network_mode: host
  actor:
    network_mode: host
  evaluator:
    network_mode: host
  prometheus:
    network_mode: host
  grafana:
    network_mode: host
