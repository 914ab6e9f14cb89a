"""``mintrl experiment``: the paper's comparisons as one command on the distributed runtime.

For every (preset, method, seed) it runs ``mintrl up`` (learner, actors, evaluator as local
processes), one run after another, each with the same env-step budget, under
``<runs-dir>/<experiment>/<method>-s<seed>/`` (``<preset>-<method>-s<seed>`` when several presets
are compared), writes the run's manifest ``run.json`` (what was asked, the exact ``mintrl up``
command, how it ended), then writes the report (:mod:`mintrl.report`) to
``<runs-dir>/<experiment>/report/``. Run again with the same ``--name`` and it skips the runs that
finished and resumes the others from their checkpoints (and refuses to, before anything runs,
if they were made with other settings: :data:`SAME`).

Examples (appendix B sizing; the paper's figure 3 and figure 4 right)::

    mintrl experiment --suite MT10 --methods mint,concat,independent --seeds 0,1,2 \\
        --preset paper --env-steps 20000000
    mintrl experiment --suite MT10 --methods all --seeds 0,1 --preset same_depth --env-steps 1000000
    mintrl experiment --suite MT10-dup --methods mint --seeds 0 --env-steps 2000000  # figure 4 left
    mintrl experiment --suite push --methods all --seeds 0,1 --env-steps 2000000  # section 6.2

With ``--suite push`` the goal-conditioned methods (``goal_mint``, ``goal_film``,
``goal_concat``, ``goal_concat_all``: the goal appended to the input, or to every layer's) train
on all 200 goal buckets and the task-indexed ones (the paper's independent baseline) on the 10 buckets of
``push10``.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import re
import signal
import subprocess
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from mintrl.rundir import MANIFEST, write_json
from mintrl.sac.config import PAPER_DEPTH, PRESETS

METHODS = ("mint", "film", "concat", "concat_all", "multihead", "superposition", "independent")
"""The paper's methods (section 6) on task-indexed suites."""
PUSH_METHODS = ("goal_mint", "goal_film", "goal_concat", "goal_concat_all", "independent")
"""Goal-conditioned pushing (section 6.2): Mint generated from the goal, FiLM generated from it,
SAC with the goal appended to its input and SAC (concat all fc) with it appended to every layer,
all on the 200 buckets; independent SAC on 10 of them. (The other task-indexed methods, if named,
run on those 10 buckets as tasks.)"""


def suite_of(suite: str, method: str) -> str:
    """The suite a method runs on: the push comparison puts task-indexed methods on push10."""
    from mintrl.nn.functional import GOAL_KINDS

    return "push10" if suite.lower() == "push" and method not in GOAL_KINDS else suite
FINISHED = "mintrl up: finished"
OWN_OPTIONS = {"--seed": "--seeds", "--reward-version": "--reward-version", "--run": "--name",
               "--runs-dir": "--runs-dir", "--resume": "runs resume by themselves",
               "--suite": "--suite", "--tasks": "--tasks", "--method": "--methods",
               "--preset": "--preset", "--env-steps": "--env-steps", "--listen": "--port",
               "--metrics-port": "--metrics-port"}
"""Learner options the experiment (through ``mintrl up``) sets for each run: its manifest
records them, and a ``--learner-arg`` after them would win unrecorded."""


class UsageError(SystemExit):
    """A bad argument: said as ``mintrl experiment: error: ...``, exit status 2, before any
    run starts or any run directory is touched."""

    def __init__(self, message: str) -> None:
        print(f"mintrl experiment: error: {message}", file=sys.stderr, flush=True)
        super().__init__(2)
        self.message = message

    def __str__(self) -> str:
        return self.message
SAME = ("suite", "tasks", "method", "preset", "seed", "reward_version", "env_steps", "hidden",
        "depth", "eval", "learner_args")
"""Manifest fields a run made before must share with the experiment run again under its name:
a run skipped as finished, or resumed, under other settings would mix them in one curve."""


def parse(argv: Sequence[str]) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="mintrl experiment", description=__doc__.split("\n\n")[0])
    p.add_argument("--suite", default="MT10",
                   help="MT10, MT50, MT10-dup, custom, push (goal buckets) or push10")
    p.add_argument("--tasks", default="", help="comma-separated env names (custom suite)")
    p.add_argument("--methods", default="mint,concat",
                   help=f"comma list or 'all' ({','.join(METHODS)}; with --suite push: "
                        f"{','.join(PUSH_METHODS)})")
    p.add_argument("--seeds", default="0", help="comma-separated seeds")
    p.add_argument("--preset", default="paper", help=f"one or a comma list of {','.join(PRESETS)}")
    p.add_argument("--env-steps", type=int, default=1_000_000, help="env step budget per run, all tasks")
    p.add_argument("--name", default="", help="experiment name (default <suite>-<preset>-<time>)")
    p.add_argument("--runs-dir", default="runs")
    p.add_argument("--actors", type=int, default=2, help="actor processes per run")
    p.add_argument("--eval-period", type=int, default=10_000, help="learner updates between evaluations")
    p.add_argument("--eval-episodes", type=int, default=50, help="episodes per task (Meta-World+: 50)")
    p.add_argument("--eval-max-steps", type=int, default=500, help="steps per eval episode (500)")
    p.add_argument("--reward-version", default="v2", choices=("v1", "v2"),
                   help="Meta-World reward function of training and evaluation (Meta-World+: v2)")
    p.add_argument("--port", type=int, default=7447, help="learner's Zenoh port on 127.0.0.1")
    p.add_argument("--metrics-port", type=int, default=7460, help="first /metrics port")
    p.add_argument("--learner-arg", action="append", default=[],
                   help="extra learner option for every run, e.g. --learner-arg=--hidden=64")
    p.add_argument("--dry-run", action="store_true", help="print the runs' commands, run nothing")
    p.add_argument("--no-report", action="store_true", help="do not write the report at the end")
    return p.parse_args(list(argv))


def _items(text: str) -> list[str]:
    return [t.strip() for t in text.split(",") if t.strip()]


def _listed(text: str, what: str, known: Sequence[str] | None = None) -> list[str]:
    """A comma list: not empty, no item empty or repeated, each ``known`` (when given)."""
    items = [t.strip() for t in text.split(",")]
    if not text.strip() or "" in items:
        raise UsageError(f"--{what} {text!r}: an empty item")
    if len(set(items)) != len(items):
        raise UsageError(f"--{what} {text!r} names one more than once (the same run twice)")
    for item in items:
        if known is not None and item not in known:
            raise UsageError(f"unknown {what.rstrip('s')} {item!r}; known: {', '.join(known)}")
    return items


def check_numbers(args: argparse.Namespace) -> None:
    """The numeric options: ``--env-steps`` at least 1 (0, the learner's "unlimited", would
    never end a run), and those each run hands to ``mintrl up`` by up's own rules
    (:func:`mintrl.launch.check`: counts, ports, the metrics ports every child takes, tasks)."""
    from mintrl import launch

    if not 1 <= args.env_steps <= 10**15:
        raise UsageError(f"--env-steps must be in [1, 10**15], got {args.env_steps}")
    up = argparse.Namespace(
        actors=args.actors, slots=0, env_steps=args.env_steps, port=args.port,
        metrics_port=args.metrics_port, eval_period=args.eval_period,
        eval_episodes=args.eval_episodes, eval_max_steps=args.eval_max_steps, eval_grace=3600.0,
        tasks=args.tasks, learner_arg=[], run="")  # learner args: _check_names, its own words
    problem = launch.check(up)
    if problem:
        raise UsageError(problem)


def _suite(args: argparse.Namespace) -> str:
    """The suite as the learner names it (MT10 and mt10: one suite, one report group)."""
    from mintrl.envs.suites import canonical_suite

    try:
        suite = canonical_suite(args.suite)
    except ValueError as e:
        raise UsageError(str(e)) from None
    if (suite == "custom") != bool(args.tasks.strip()):
        raise UsageError("--tasks goes with --suite custom, and --suite custom needs --tasks")
    return suite  # an empty task item: check_numbers (up's rules); repeats are duplicate tasks


def _seeds(text: str) -> list[int]:
    try:
        seeds = [int(x) for x in _listed(text, "seeds")]
    except ValueError:
        raise UsageError(f"--seeds {text!r}: not a comma list of integers") from None
    if not all(0 <= x < 2**32 for x in seeds):
        raise UsageError(f"--seeds must be in [0, 2**32), got {text!r}")
    return seeds


def _check_names(args: argparse.Namespace) -> None:
    """``--name`` a run name (no path), and no ``--learner-arg`` the experiment sets itself."""
    from mintrl import wire
    from mintrl.launch import option_name

    if args.name:
        try:
            wire.check_run(args.name)
        except ValueError as e:
            raise UsageError(f"--name: {e}") from None
    for a in args.learner_arg:
        name = option_name(a)
        if name in OWN_OPTIONS:
            raise UsageError(f"--learner-arg={a}: {name} is the experiment's own "
                             f"({OWN_OPTIONS[name]})")


def grid(args: argparse.Namespace) -> list[dict[str, Any]]:
    """The runs of the experiment: one dict per (preset, method, seed), in run order; every
    argument checked first (:class:`UsageError`)."""
    from mintrl.nn.functional import GOAL_KINDS, KINDS

    check_numbers(args)
    suite = _suite(args)
    goal = suite.lower() == "push"
    every = PUSH_METHODS if goal else METHODS
    methods = list(every) if args.methods == "all" else _listed(
        args.methods, "methods", KINDS if goal else [k for k in KINDS if k not in GOAL_KINDS])
    presets = _listed(args.preset, "preset", PRESETS)
    seeds = _seeds(args.seeds)
    _check_names(args)
    runs = []
    for preset in presets:
        for method in methods:
            if preset == "matched" and "paper" in presets and method in PAPER_DEPTH:
                print(f"  {method}: --preset matched is its paper network (the one the others "
                      "are matched to): run once, under paper", flush=True)
                continue
            for seed in seeds:
                run = f"{method}-s{seed}" if len(presets) == 1 else f"{preset}-{method}-s{seed}"
                runs.append({"run": run, "method": method, "preset": preset, "seed": seed,
                             "suite": suite_of(suite, method)})
    return runs


def up_command(args: argparse.Namespace, spec: dict[str, Any], exp_dir: Path,
               resume: bool) -> list[str]:
    """The ``mintrl up`` command line of one run."""
    cmd = [sys.executable, "-m", "mintrl.cli", "up", "--suite", spec["suite"],
           "--method", spec["method"], "--preset", spec["preset"], "--run", spec["run"],
           "--runs-dir", str(exp_dir), "--env-steps", str(args.env_steps),
           "--actors", str(args.actors), "--eval-period", str(args.eval_period),
           "--eval-episodes", str(args.eval_episodes), "--eval-max-steps", str(args.eval_max_steps),
           "--eval-grace", "3600", "--port", str(args.port),
           "--metrics-port", str(args.metrics_port), "--no-ui",
           f"--learner-arg=--seed={spec['seed']}",
           f"--learner-arg=--reward-version={args.reward_version}",
           *[f"--learner-arg={a}" for a in args.learner_arg]]
    if args.tasks:
        cmd += ["--tasks", args.tasks]
    if resume:
        cmd.append("--resume")
    return cmd


def _override(learner_args: Sequence[str], name: str) -> int:
    """``--hidden=N`` / ``--depth=N`` among the learner args (0 if absent)."""
    for a in learner_args:
        m = re.fullmatch(rf"--{name}[= ](\d+)", a.strip())
        if m:
            return int(m.group(1))
    return 0


def manifest(args: argparse.Namespace, spec: dict[str, Any], exp: str, cmd: Sequence[str],
             argv: Sequence[str]) -> dict[str, Any]:
    """What ``mintrl report`` needs to know about a run, and how to run it again."""
    return {"experiment": exp, **spec, "tasks": _items(args.tasks),
            "reward_version": args.reward_version,
            "env_steps": args.env_steps, "actors": args.actors,
            "hidden": _override(args.learner_arg, "hidden"),
            "depth": _override(args.learner_arg, "depth"),
            "eval": {"period": args.eval_period, "episodes": args.eval_episodes,
                     "max_steps": args.eval_max_steps},
            "learner_args": list(args.learner_arg), "command": ["mintrl", *cmd[3:]],
            "experiment_command": ["mintrl", "experiment", *argv]}


def run_one(cmd: Sequence[str], run_dir: Path, meta: dict[str, Any]) -> str:
    """Run ``mintrl up`` to its end; returns the status written to the manifest.

    SIGINT or SIGTERM to this process (kill, a job scheduler, or a terminal Ctrl-C that the
    launcher in the same process group gets as well) is forwarded to the launcher as SIGINT,
    which stops its run cleanly. The handlers are this function's own, installed before the
    manifest says running and kept until it says how the run ended, so they work where SIGINT
    was inherited ignored (started with & or nohup, which also disables KeyboardInterrupt)."""
    run_dir.mkdir(parents=True, exist_ok=True)
    path = run_dir / MANIFEST
    t0 = time.time()
    log = run_dir / "up.log"
    proc: subprocess.Popen | None = None
    signalled: list[int] = []

    def forward(signum: int, _frame: object) -> None:
        signalled.append(signum)
        if proc is not None:
            with contextlib.suppress(ProcessLookupError):
                proc.send_signal(signal.SIGINT)

    handlers = {s: signal.signal(s, forward) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        write_json(path, {**meta, "status": "running", "started": t0})
        with open(log, "ab") as out:
            proc = subprocess.Popen(list(cmd), stdout=out, stderr=subprocess.STDOUT)
            if signalled:  # it came while the launcher was being started
                proc.send_signal(signal.SIGINT)
            code = proc.wait()
        text = log.read_text(errors="replace")
        status = "finished" if code == 0 and FINISHED in text else "interrupted" if code == 0 \
            else f"failed ({code})"
        write_json(path, {**meta, "status": status, "started": t0, "finished": time.time(),
                          "wall_seconds": round(time.time() - t0, 1)})
    finally:
        for s, h in handlers.items():
            signal.signal(s, h)
    return status


def _earlier(run_dir: Path) -> dict[str, Any]:
    """The manifest of a run made before under this name ({} if none reads)."""
    try:
        meta = json.loads((run_dir / MANIFEST).read_text())
    except (OSError, ValueError):
        return {}
    return meta if isinstance(meta, dict) else {}


def plan(run_dir: Path) -> str:
    """What the experiment does with a run's directory: ``skip`` it (it finished), ``resume``
    it (it has checkpoints) or start it ``fresh`` (an earlier failed start is set aside)."""
    if _earlier(run_dir).get("status") == "finished":
        return "skip"
    ckpts = run_dir / "checkpoints"
    return "resume" if ckpts.is_dir() and any(ckpts.iterdir()) else "fresh"


def check_same(args: argparse.Namespace, runs: Sequence[dict[str, Any]], exp: str,
               exp_dir: Path, argv: Sequence[str]) -> None:
    """Refuse, before anything runs, an experiment whose runs it would skip or resume were made
    under its name with other settings (:data:`SAME`)."""
    changed = []
    for spec in runs:
        run_dir = exp_dir / spec["run"]
        before = _earlier(run_dir)
        if not before or plan(run_dir) == "fresh":  # started afresh: nothing of it is kept
            continue
        now = manifest(args, spec, exp, [""] * 3, argv)
        diff = [f"{k} {before[k]!r} -> {now[k]!r}" for k in SAME  # a field an older
                if k in before and before[k] != now[k]]  # manifest lacks: unknown
        if diff:
            changed.append(f"{spec['run']}: {', '.join(diff)}")
    if changed:
        raise UsageError(f"experiment {exp}: runs made before under this name had other settings "
                         f"(use another --name, or the same settings):\n  " + "\n  ".join(changed))


def main(argv: Sequence[str]) -> int:
    args = parse(argv)
    exp = args.name or f"{args.suite}-{args.preset.replace(',', '+')}-{time.strftime('%Y%m%d-%H%M%S')}"
    exp_dir = Path(args.runs_dir) / exp
    runs = grid(args)
    check_same(args, runs, exp, exp_dir, argv)
    print(f"mintrl experiment {exp}: {len(runs)} runs of {args.env_steps:,} env steps in {exp_dir}",
          flush=True)
    unfinished: list[str] = []
    for spec in runs:
        run_dir = exp_dir / spec["run"]
        todo = plan(run_dir)
        if todo == "skip":
            print(f"  {spec['run']}: finished before, skipped", flush=True)
            continue
        resume = todo == "resume"
        cmd = up_command(args, spec, exp_dir, resume)
        if args.dry_run:
            print("  mintrl " + " ".join(cmd[3:]))
            continue
        if run_dir.exists() and not resume:  # a failed start: keep it aside, start clean
            aside = exp_dir / ".attempts" / f"{spec['run']}-{time.strftime('%Y%m%d-%H%M%S')}"
            aside.parent.mkdir(parents=True, exist_ok=True)
            run_dir.rename(aside)
            print(f"  {spec['run']}: an earlier start without checkpoints kept in {aside}; "
                  "starting afresh", flush=True)
        t0 = time.monotonic()
        try:
            status = run_one(cmd, run_dir, manifest(args, spec, exp, cmd, argv))
        except KeyboardInterrupt:  # a Ctrl-C between runs, outside run_one's handlers
            status = "interrupted"
        print(f"  {spec['run']}: {status} after {time.monotonic() - t0:.0f} s "
              f"(log {run_dir / 'up.log'})", flush=True)
        if status != "finished":
            unfinished.append(spec["run"])
        if status == "interrupted":
            break
    if not args.dry_run and not args.no_report:
        from mintrl import report

        print(f"report: {report.write([exp_dir], exp_dir / 'report')}", flush=True)
    if unfinished:
        print(f"mintrl experiment {exp}: runs not finished: {', '.join(unfinished)} (their "
              "up.log says why)", file=sys.stderr, flush=True)
        return 1
    return 0
