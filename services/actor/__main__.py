"""`python -m services.actor`: run the actor service (options: --help)."""

import sys

from mintrl.service_main import service_main
from services.actor.config import ActorConfig
from services.actor.service import build

if __name__ == "__main__":
    sys.exit(service_main("actor", ActorConfig, build))
