"""``mintrl bench <name> [--json] [options]``: one entry point for every benchmark.

=============  ==============================================================================
``learner``    updates/s of the full SAC update vs the eager reference, FLOPs, GEMM utilisation
``actor``      env steps/s of an actor process hosting 1 and 5 tasks vs a bare env loop; RSS
``transport``  transitions/s from 1, 2, 4 publisher processes into the learner's ingest; loss
``params``     publish-to-applied latency of actor params with N subscribed actors
``e2e``        a ``mintrl up`` run: learner busy fraction, updates/s, env steps/s, UTD ratio
``loop``       the learner's step besides the update: sampling, guard, params hand-off
``checkpoint`` save and load of a full replay's checkpoint: time and peak memory, two ways
``pacing``     the update rate the actors' pacing lets a fast learner reach (simulated clock)
=============  ==============================================================================

Each prints one result (``--json``: one JSON object) with the date, machine, command and load
average. Figures and how to read them: ``BENCHMARKS.md``.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
from collections.abc import Sequence

from bench.common import emit, finish, header

BENCHES = {
    "learner": "bench.learner",
    "actor": "bench.actor",
    "transport": "bench.transport",
    "params": "bench.params",
    "e2e": "bench.e2e",
    "loop": "bench.loop",
    "checkpoint": "bench.checkpoint",
    "pacing": "bench.pacing",
}


def _omp_wait(argv: Sequence[str]) -> None:
    for i, a in enumerate(argv):
        value = a.split("=", 1)[1] if a.startswith("--omp-wait=") else (
            argv[i + 1] if a == "--omp-wait" and i + 1 < len(argv) else None)
        if value == "passive":
            os.environ["OMP_WAIT_POLICY"] = "PASSIVE"


def main(argv: Sequence[str] | None = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    if not args or args[0] not in BENCHES:
        print(__doc__)
        return 0 if args and args[0] in ("-h", "--help") else 2
    name, rest = args[0], args[1:]
    _omp_wait(rest)  # before the bench module imports torch (libgomp reads it once, at load)
    module = importlib.import_module(BENCHES[name])
    p = argparse.ArgumentParser(prog=f"mintrl bench {name}",
                                description=(module.__doc__ or "").split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--omp-wait", choices=("default", "passive"), default="default",
                   help="OpenMP threads sleep at once when idle (OMP_WAIT_POLICY=PASSIVE) instead "
                        "of spinning; inherited by the processes a bench starts")
    module.add_arguments(p)
    ns = p.parse_args(rest)
    result = header(name, rest)
    result.update(module.run(ns))
    emit(finish(result), ns.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
