# The evaluator's /metrics (`mintrl up`: learner's port + 1).
- targets: ["127.0.0.1:7461"]
