"""`python -m services.evaluator`: run the evaluator service (options: --help)."""

import sys

from mintrl.service_main import service_main
from services.evaluator.config import EvaluatorConfig
from services.evaluator.service import build, check

if __name__ == "__main__":
    sys.exit(service_main("evaluator", EvaluatorConfig, build, check))
