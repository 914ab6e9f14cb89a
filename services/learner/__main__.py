"""`python -m services.learner`: run the learner service (options: --help)."""

import os
import sys

# libgomp reads this once, when torch loads: a short spin before sleeping (BENCHMARKS.md)
os.environ.setdefault("GOMP_SPINCOUNT", "30000")

from mintrl.service_main import service_main
from services.learner.config import LearnerConfig
from services.learner.service import build
from services.learner.settings import check

if __name__ == "__main__":
    sys.exit(service_main("learner", LearnerConfig, build, check))
