# mintrl with Docker Compose. The default is the paper's configuration: MT50 with Mint, ten actors of
# five tasks each, Meta-World evaluation (50 episodes per task).
#
#   docker compose up -d --build                      # MT50, Mint, 10 actors
#   docker compose up -d --scale actor=25             # more actors (MINTRL_SLOTS=3 spreads them, with room)
#   docker compose --profile monitoring up -d         # + Prometheus (:9090) and Grafana (:3000)
#   docker compose -f docker-compose.yml -f docker-compose.override.yml -f deploy/compose.gpu.yml \
#       up -d --build                                 # GPU learner (with -f, name the override too)
#   docker compose down                               # stop (runs/ is kept in the "runs" volume)
#
# Every setting is a variable: copy .env.example to .env and edit it (or export the variables).
# Published ports are in docker-compose.override.yml, which `docker compose` reads by itself when
# no -f is given (with -f, name it too); deploy/compose.test.yml runs the same services on the host
# network instead (CI).
# The learner always starts with --resume true: `up` after `down` continues the run from its
# newest checkpoint. Actors get their tasks from the learner, so any number of replicas works.

x-mintrl: &mintrl
  restart: on-failure
  # tini as PID 1: Python as PID 1 ignores SIGTERM until a service has installed its handler
  # (after it builds: a learner restoring a checkpoint, an actor waiting for its learner), so
  # `docker compose down` waited out the grace period and killed it
  init: true
  environment:
    OMP_NUM_THREADS: "1"
    MINTRL_LOG: ${MINTRL_LOG:-INFO}
  logging:
    driver: json-file
    options: {max-size: "20m", max-file: "3"}

services:
  learner:
    <<: *mintrl
    image: ${MINTRL_LEARNER_IMAGE:-mintrl-learner:latest}
    build:
      context: .
      target: learner
      args:
        BASE_IMAGE: ${MINTRL_BASE_IMAGE:-python:3.11-slim-bookworm}
        TORCH_INDEX_URL: ${TORCH_INDEX_URL:-https://download.pytorch.org/whl/cpu}
        PIP_INDEX_URL: ${PIP_INDEX_URL:-https://pypi.org/simple}
    environment:
      MINTRL_LOG: ${MINTRL_LOG:-INFO}
    command: >-
      python -m services.learner
      --run ${MINTRL_RUN:-mt50-mint}
      --suite ${MINTRL_SUITE:-MT50} --tasks=${MINTRL_TASKS:-}
      --method ${MINTRL_METHOD:-mint} --preset ${MINTRL_PRESET:-paper}
      --env-steps ${MINTRL_ENV_STEPS:-0}
      --device ${MINTRL_DEVICE:-auto}
      --listen tcp/${MINTRL_LISTEN_ADDR:-0.0.0.0}:${MINTRL_ZENOH_PORT:-7447}
      --metrics-addr ${MINTRL_METRICS_ADDR:-0.0.0.0}
      --metrics-port ${MINTRL_LEARNER_METRICS_PORT:-7460}
      --runs-dir /app/runs
      --checkpoint-minutes ${MINTRL_CHECKPOINT_MINUTES:-10}
      --resume true
      ${MINTRL_LEARNER_ARGS:-}
    volumes:
      - runs:/app/runs
    stop_grace_period: 3m  # the learner writes a checkpoint (replay included) when it stops
    healthcheck:  # /metrics answers (with the metrics port set to 0 there is nothing to check)
      test: ["CMD", "python", "-c",
             "import sys, urllib.request; p = sys.argv[1]; p == '0' or urllib.request.urlopen('http://127.0.0.1:' + p + '/metrics', timeout=5)",
             "${MINTRL_LEARNER_METRICS_PORT:-7460}"]
      interval: 15s
      timeout: 10s
      retries: 4
      start_period: 3m

  actor:
    <<: *mintrl
    image: ${MINTRL_ACTOR_IMAGE:-mintrl-actor:latest}
    build: &actor-build
      context: .
      target: actor
      args:
        BASE_IMAGE: ${MINTRL_BASE_IMAGE:-python:3.11-slim-bookworm}
        PIP_INDEX_URL: ${PIP_INDEX_URL:-https://pypi.org/simple}
    command: >-
      python -m services.actor
      --run ${MINTRL_RUN:-mt50-mint}
      --connect tcp/${MINTRL_LEARNER_HOST:-learner}:${MINTRL_ZENOH_PORT:-7447}
      --slots ${MINTRL_SLOTS:-7}
      --metrics-addr ${MINTRL_METRICS_ADDR:-0.0.0.0}
      --metrics-port ${MINTRL_ACTOR_METRICS_PORT:-7462}
      ${MINTRL_ACTOR_ARGS:-}
    deploy:
      replicas: ${MINTRL_ACTORS:-10}
    depends_on:
      - learner
    healthcheck:  # /metrics answers (with the metrics port set to 0 there is nothing to check)
      test: ["CMD", "python", "-c",
             "import sys, urllib.request; p = sys.argv[1]; p == '0' or urllib.request.urlopen('http://127.0.0.1:' + p + '/metrics', timeout=5)",
             "${MINTRL_ACTOR_METRICS_PORT:-7462}"]
      interval: 15s
      timeout: 10s
      retries: 4
      start_period: 2m

  evaluator:
    <<: *mintrl
    image: ${MINTRL_ACTOR_IMAGE:-mintrl-actor:latest}  # the actor image: no torch
    build: *actor-build
    command: >-
      python -m services.evaluator
      --run ${MINTRL_RUN:-mt50-mint}
      --connect tcp/${MINTRL_LEARNER_HOST:-learner}:${MINTRL_ZENOH_PORT:-7447}
      --runs-dir /app/runs
      --eval-period ${MINTRL_EVAL_PERIOD:-2000}
      --episodes ${MINTRL_EVAL_EPISODES:-50}
      --max-steps ${MINTRL_EVAL_MAX_STEPS:-500}
      --metrics-addr ${MINTRL_METRICS_ADDR:-0.0.0.0}
      --metrics-port ${MINTRL_EVALUATOR_METRICS_PORT:-7461}
      ${MINTRL_EVALUATOR_ARGS:-}
    volumes:
      - runs:/app/runs
    depends_on:
      - learner
    healthcheck:  # /metrics answers (with the metrics port set to 0 there is nothing to check)
      test: ["CMD", "python", "-c",
             "import sys, urllib.request; p = sys.argv[1]; p == '0' or urllib.request.urlopen('http://127.0.0.1:' + p + '/metrics', timeout=5)",
             "${MINTRL_EVALUATOR_METRICS_PORT:-7461}"]
      interval: 15s
      timeout: 10s
      retries: 4
      start_period: 2m

  # -- monitoring profile: `docker compose --profile monitoring up -d` -------------------------
  prometheus:
    image: ${PROMETHEUS_IMAGE:-prom/prometheus:v2.53.2}
    profiles: ["monitoring"]
    restart: unless-stopped
    command:
      - --config.file=/etc/prometheus/prometheus.yml
      - --storage.tsdb.path=/prometheus
      - --storage.tsdb.retention.time=${PROMETHEUS_RETENTION:-30d}
    volumes:
      - ./deploy/prometheus:/etc/prometheus:ro
      - prometheus-data:/prometheus
    healthcheck:
      test: ["CMD", "wget", "-q", "-O", "/dev/null", "http://127.0.0.1:9090/-/ready"]
      interval: 15s
      timeout: 5s
      retries: 4

  grafana:
    image: ${GRAFANA_IMAGE:-grafana/grafana:11.2.2}
    profiles: ["monitoring"]
    restart: unless-stopped
    depends_on:
      - prometheus
    environment:
      GF_SECURITY_ADMIN_USER: ${GRAFANA_ADMIN_USER:-admin}
      GF_SECURITY_ADMIN_PASSWORD: ${GRAFANA_ADMIN_PASSWORD:-admin}
      GF_AUTH_ANONYMOUS_ENABLED: "true"
      GF_AUTH_ANONYMOUS_ORG_ROLE: Viewer
      GF_DASHBOARDS_DEFAULT_HOME_DASHBOARD_PATH: /etc/grafana/dashboards/mintrl.json
    volumes:
      - ./deploy/grafana/provisioning:/etc/grafana/provisioning:ro
      - ./deploy/grafana/dashboards:/etc/grafana/dashboards:ro
      - grafana-data:/var/lib/grafana
    healthcheck:
      test: ["CMD", "wget", "-q", "-O", "/dev/null", "http://127.0.0.1:3000/api/health"]
      interval: 15s
      timeout: 5s
      retries: 4

volumes:
  runs:
  prometheus-data:
  grafana-data:
