# Actors' /metrics (`mintrl up`: learner's port + 2, + 3, ...; ten listed for `--actors 10`).
# Actors not running are shown as down on Prometheus' targets page; no alert depends on that.
- targets:
    - "127.0.0.1:9102"
    - "127.0.0.1:9103"
    - "127.0.0.1:9104"
    - "127.0.0.1:9105"
    - "127.0.0.1:9106"
    - "127.0.0.1:9107"
    - "127.0.0.1:9108"
    - "127.0.0.1:9109"
    - "127.0.0.1:9110"
    - "127.0.0.1:9111"
