# Actors' /metrics (`mintrl up`: learner's port + 2, + 3, ...; ten listed for `--actors 10`).
# Actors not running are shown as down on Prometheus' targets page; no alert depends on that.
- targets:
    - "127.0.0.1:7462"
    - "127.0.0.1:7463"
    - "127.0.0.1:7464"
    - "127.0.0.1:7465"
    - "127.0.0.1:7466"
    - "127.0.0.1:7467"
    - "127.0.0.1:7468"
    - "127.0.0.1:7469"
    - "127.0.0.1:7470"
    - "127.0.0.1:7471"
