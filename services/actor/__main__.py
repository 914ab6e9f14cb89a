"""`python -m services.actor`: run the actor service (options: --help)."""

import os
import sys

# one env loop per process: a threaded OpenBLAS only stalls it (``mintrl up`` and the compose file
# set the same); read once, when numpy loads
os.environ.setdefault("OMP_NUM_THREADS", "1")

from mintrl.service_main import service_main
from services.actor.config import ActorConfig
from services.actor.service import build, check

if __name__ == "__main__":
    sys.exit(service_main("actor", ActorConfig, build, check))
