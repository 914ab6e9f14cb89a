"""`python -m services.learner`: run the learner service (options: --help)."""

import sys

from mintrl.service_main import service_main
from services.learner.config import LearnerConfig
from services.learner.service import build

if __name__ == "__main__":
    sys.exit(service_main("learner", LearnerConfig, build))
