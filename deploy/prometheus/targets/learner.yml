# The learner's /metrics (--metrics-port, default 9100). On another machine: "HOST:9100" (start the
# learner with --metrics-addr 0.0.0.0 or the address Prometheus reaches).
- targets: ["127.0.0.1:9100"]
