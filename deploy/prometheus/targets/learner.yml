# The learner's /metrics (--metrics-port, default 7460). On another machine: "HOST:7460" (start the
# learner with --metrics-addr 0.0.0.0 or the address Prometheus reaches).
- targets: ["127.0.0.1:7460"]
