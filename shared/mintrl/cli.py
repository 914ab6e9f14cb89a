"""The ``mintrl`` command: one sub-command per job, each module imported only when used.

``mintrl params --suite MT10``   parameter counts of every method in every preset
``mintrl train ...``             the single-process test trainer (not the product runtime)
``mintrl up ...``                the distributed run on loopback (learner, actors, evaluator)
``mintrl ray-actors ...``        actor processes placed (and restarted) on a Ray cluster
``mintrl experiment ...``        a preset, several methods and seeds, each run with ``mintrl up``
``mintrl report RUN_DIR...``     learning curves, tables and a Markdown summary from eval logs
``mintrl analyze ...``           duplicate-task ℓ1 analysis and layer sharing of Mint snapshots
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable, Sequence

from mintrl.config import add_arguments, from_namespace


def _params(argv: Sequence[str]) -> int:
    p = argparse.ArgumentParser(prog="mintrl params", description=_params.__doc__)
    p.add_argument("--suite", default="MT10", choices=("MT10", "MT50"))
    p.add_argument("--json", action="store_true", help="print JSON rows instead of a table")
    args = p.parse_args(argv)
    from mintrl.sac.presets import parameter_table

    rows = parameter_table(args.suite)
    if args.json:
        print(json.dumps(rows, indent=1))
        return 0
    print(f"Actor + twin critics, {args.suite} (obs 39, action 4), learned parameters")
    print(f"{'preset':<11} {'method':<14} {'hidden':>6} {'depth':>5} {'parameters':>11} {'/mint':>6}")
    for r in rows:
        print(f"{r['preset']:<11} {r['method']:<14} {r['hidden']:>6} {r['depth']:>5} "
              f"{r['parameters']:>11,} {r['ratio_to_mint']:>6.2f}")
    return 0


_params.__doc__ = "Print the parameter count of every method in the paper and matched presets."


def _train(argv: Sequence[str]) -> int:
    from mintrl.sac.config import SACConfig
    from mintrl.sac.trainer import TrainerConfig, check_suite, train

    p = argparse.ArgumentParser(prog="mintrl train",
                                description="single-process multi-task SAC (tests, quick checks)")
    add_arguments(p, TrainerConfig)
    add_arguments(p, SACConfig, prefix="sac_")
    p.add_argument("--out", default="", help="append evaluation points as JSON lines here")
    args = p.parse_args(argv)
    try:  # a bad value or task name: the usage error, before any env is built
        cfg, sac = from_namespace(TrainerConfig, args), from_namespace(SACConfig, args, "sac_")
        check_suite(cfg, sac)
    except ValueError as e:
        p.error(str(e))

    def report(point: object) -> None:
        line = json.dumps(point.__dict__)
        print(line, flush=True)
        if args.out:
            with open(args.out, "a") as f:
                f.write(line + "\n")

    train(cfg, sac, on_eval=report)
    return 0


def _lazy(module: str, func: str = "main") -> Callable[[Sequence[str]], int]:
    def run(argv: Sequence[str]) -> int:
        import importlib

        return int(getattr(importlib.import_module(module), func)(list(argv)) or 0)

    return run


COMMANDS: dict[str, Callable[[Sequence[str]], int]] = {
    "params": _params,
    "train": _train,
    "up": _lazy("mintrl.launch"),
    "ray-actors": _lazy("mintrl.ray_actors"),
    "experiment": _lazy("mintrl.experiment"),
    "report": _lazy("mintrl.report"),
    "analyze": _lazy("mintrl.analysis"),
    "bench": _lazy("bench.cli"),
}


def main(argv: Sequence[str] | None = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    if not args or args[0] in ("-h", "--help") or args[0] not in COMMANDS:
        asked = bool(args) and args[0] in ("-h", "--help")
        print("usage: mintrl {" + ",".join(COMMANDS) + "} [options]   (mintrl CMD -h for help)",
              file=sys.stdout if asked else sys.stderr)
        if args and not asked:
            print(f"mintrl: error: unknown command {args[0]!r}", file=sys.stderr)
        return 0 if asked else 2
    return COMMANDS[args[0]](args[1:])


if __name__ == "__main__":
    sys.exit(main())
