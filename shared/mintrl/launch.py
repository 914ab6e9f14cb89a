"""``mintrl up``: the whole system as local processes on loopback, with a live terminal view.

Starts one learner (listening on ``tcp/127.0.0.1:<port>``), ``--actors`` actors and one
evaluator, each its own process with its own ``/metrics`` port and log file under
``runs/<run>/logs/``. It restarts a crashed actor or evaluator, restarts a crashed learner with
``--resume`` (a child that keeps crashing right after its start waits longer each time, up to
30 s; a learner that failed 8 times in a row so ends the run, exit status 1), and on Ctrl-C,
SIGTERM or SIGHUP (unless started under ``nohup``) stops the learner first (it writes a
checkpoint), then the rest. Its children stop by themselves if it dies without stopping them
(``kill -9``).
The live view reads the services' own Prometheus endpoints.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import math
import os
import signal
import subprocess
import sys
import time
from collections.abc import Sequence
from pathlib import Path

from mintrl.monitor import Monitor, render
from mintrl.nn.functional import KINDS
from mintrl.rundir import EVAL_LOG, learner_state
from mintrl.sac.config import PRESETS
from mintrl.service_main import PARENT_ENV

STOP_GRACE_S = 180.0  # the learner's final checkpoint (its replay included): compose gives it 3 min
EVAL_GRACE_S = 600.0  # an MT50 final evaluation of 10 episodes a task takes ~3 min on 2 cores
RESTART_MAX_S = 30.0  # a child crashing again and again is restarted at most this rarely
STABLE_S = 60.0  # a child that ran this long before it crashed restarts at once again
USAGE_ERROR = 2  # a service's exit status for a bad setting (argparse's)
REJECTED = "rejected its settings"
FAILED = "failed"
MAX_CRASHES = 8  # a learner failing this often in a row, each soon after its start: the run ends
INTERRUPTED: list[bool] = []  # set by SIGINT/SIGTERM once supervise has installed its handlers


@dataclasses.dataclass
class Child:
    role: str
    argv: list[str]
    log: Path
    metrics_port: int
    proc: subprocess.Popen | None = None
    restarts: int = 0
    crashes: int = 0  # crashes in a row, each within STABLE_S of its start
    started_at: float = 0.0
    down_since: float | None = None

    def restart_due(self, now: float) -> bool:
        """Whether a crashed child may start again: at once after a crash that followed a
        stable run, then after 1, 3, 7, 15, 30, 30, ... s while it keeps crashing (a crash that
        repeats on the same input would otherwise restart it every second, for ever)."""
        if self.down_since is None:
            self.down_since = now
            stable = now - self.started_at >= STABLE_S
            self.crashes = 0 if stable else self.crashes + 1
        wait = 0.0 if self.crashes <= 1 else min(RESTART_MAX_S, 2.0 ** (self.crashes - 1) - 1)
        return now - self.down_since >= wait

    def start(self, env: dict[str, str]) -> None:
        self.started_at, self.down_since = time.monotonic(), None
        self.log.parent.mkdir(parents=True, exist_ok=True)
        out = open(self.log, "ab")  # noqa: SIM115 - handed to the child, closed with it
        self.proc = subprocess.Popen([sys.executable, "-m", *self.argv], stdout=out,
                                     stderr=subprocess.STDOUT, env=env, start_new_session=True)
        out.close()

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def signal(self, sig: int) -> None:
        if self.alive():
            self.proc.send_signal(sig)  # type: ignore[union-attr]


def parse(argv: Sequence[str]) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="mintrl up", description=__doc__.split("\n\n")[0])
    p.add_argument("--suite", default="MT10",
                   help="MT10, MT50, MT10-dup, custom, push (goal buckets) or push10")
    p.add_argument("--tasks", default="", help="comma-separated task names (custom suite)")
    p.add_argument("--method", default="mint", choices=KINDS)
    p.add_argument("--preset", default="paper", choices=PRESETS)
    p.add_argument("--run", default="", help="run name (default: <suite>-<method>-<time>)")
    p.add_argument("--actors", type=int, default=2, help="actor processes")
    p.add_argument("--slots", type=int, default=0, help="tasks per actor (0: spread evenly)")
    p.add_argument("--env-steps", type=int, default=0, help="env step budget, all tasks (0: none)")
    p.add_argument("--port", type=int, default=7447, help="learner's Zenoh port on 127.0.0.1")
    p.add_argument("--metrics-port", type=int, default=7460,
                   help="first /metrics port: learner, evaluator, then one per actor")
    p.add_argument("--eval-period", type=int, default=2000, help="updates between evaluations")
    p.add_argument("--eval-episodes", type=int, default=10, help="eval episodes per task (max 50)")
    p.add_argument("--eval-max-steps", type=int, default=500,
                   help="steps per eval episode at most (max 500; never more than the learner's "
                        "--max-path-length)")
    p.add_argument("--eval-grace", type=float, default=EVAL_GRACE_S,
                   help="seconds the evaluator may take for its final evaluation after the run "
                        "(Ctrl-C skips the wait)")
    p.add_argument("--runs-dir", default="runs")
    p.add_argument("--resume", action="store_true", help="continue the run from its checkpoint")
    p.add_argument("--no-ui", action="store_true", help="print a status line instead of the view")
    p.add_argument("--learner-arg", action="append", default=[],
                   help="extra learner option, e.g. --learner-arg=--capacity=50000 (repeatable)")
    args = p.parse_args(list(argv))
    problem = check(args)
    if problem:
        p.error(problem)
    return args


OWN_LEARNER_OPTIONS = ("--run", "--suite", "--tasks", "--method", "--preset", "--listen",
                       "--runs-dir", "--metrics-port", "--env-steps", "--resume")
"""The learner options ``mintrl up`` sets from its own: a ``--learner-arg`` after them would
win, and split the run (another run name or port than its actors and evaluator have)."""


def option_name(arg: str) -> str:
    """The option a ``--learner-arg`` value sets (``--capacity`` of ``--capacity=5`` or
    ``--capacity 5``)."""
    return arg.strip().split("=")[0].split(" ")[0]


def check(args: argparse.Namespace) -> str:
    """What is wrong with ``args`` before anything starts ("" if nothing): before, ``--actors
    0`` ran a learner that nothing fed, a path as ``--run`` wrote outside the runs dir, and a
    port out of range failed the learner eight times before the run ended."""
    from mintrl import wire

    last_port = args.metrics_port + 1 + args.actors  # learner, evaluator, one per actor
    rules = [
        (1 <= args.actors <= 512, f"--actors must be in [1, 512], got {args.actors}"),
        (args.slots >= 0, f"--slots must be >= 0 (0: spread evenly), got {args.slots}"),
        (args.env_steps >= 0, f"--env-steps must be >= 0 (0: none), got {args.env_steps}"),
        (1 <= args.port <= 65535, f"--port must be in [1, 65535], got {args.port}"),
        (args.metrics_port >= 1 and last_port <= 65535,
         f"--metrics-port {args.metrics_port}: the learner, the evaluator and {args.actors} "
         f"actors take ports up to {last_port}, which must be in [1, 65535]"),
        (args.eval_period >= 1, f"--eval-period must be >= 1, got {args.eval_period}"),
        (1 <= args.eval_episodes <= 50, f"--eval-episodes must be in [1, 50], got {args.eval_episodes}"),
        (1 <= args.eval_max_steps <= 500,
         f"--eval-max-steps must be in [1, 500], got {args.eval_max_steps}"),
        (math.isfinite(args.eval_grace) and args.eval_grace >= 0,
         f"--eval-grace must be >= 0 and finite, got {args.eval_grace}"),
        ("" not in args.tasks.split(",") or not args.tasks, f"--tasks {args.tasks!r}: an empty item"),
    ]
    for ok, problem in rules:
        if not ok:
            return problem
    for a in args.learner_arg:
        name = option_name(a)
        if name in OWN_LEARNER_OPTIONS:
            return f"--learner-arg={a}: {name} is mintrl up's own (use its option)"
    if args.run:
        try:
            wire.check_run(args.run)
        except ValueError as e:
            return f"--run: {e}"
    return ""


def plan(args: argparse.Namespace) -> list[Child]:
    """The processes of the run (pure: nothing is started)."""
    from mintrl.envs import make_suite

    tasks = [t for t in args.tasks.split(",") if t]
    n_tasks = len(make_suite(args.suite, tasks or None))
    slots = args.slots or -(-n_tasks // max(1, args.actors))
    logs = Path(args.runs_dir) / args.run / "logs"
    endpoint = f"tcp/127.0.0.1:{args.port}"
    common = ["--run", args.run]
    learner = ["services.learner", *common, "--suite", args.suite, "--method", args.method,
               "--preset", args.preset, "--listen", endpoint, "--runs-dir", args.runs_dir,
               "--metrics-port", str(args.metrics_port), "--env-steps", str(args.env_steps),
               *(["--tasks", args.tasks] if tasks else []), *(["--resume", "true"]
                                                             if args.resume else []),
               *args.learner_arg]
    evaluator = ["services.evaluator", *common, "--connect", endpoint, "--runs-dir",
                 args.runs_dir, "--metrics-port", str(args.metrics_port + 1),
                 "--eval-period", str(args.eval_period), "--episodes", str(args.eval_episodes),
                 "--max-steps", str(args.eval_max_steps)]
    children = [Child("learner", learner, logs / "learner.log", args.metrics_port),
                Child("evaluator", evaluator, logs / "evaluator.log", args.metrics_port + 1)]
    for i in range(args.actors):
        port = args.metrics_port + 2 + i
        argv = ["services.actor", *common, "--connect", endpoint, "--slots", str(slots),
                "--metrics-port", str(port), "--ident", f"{args.run}-actor{i}"]
        children.append(Child(f"actor{i}", argv, logs / f"actor{i}.log", port))
    return children


def _child_env() -> dict[str, str]:
    env = dict(os.environ)
    env.setdefault("OMP_NUM_THREADS", "1")  # actors and evaluator: one core each at most
    env[PARENT_ENV] = str(os.getpid())  # each child stops when this process dies (service_main)
    return env


def _learner_env(env: dict[str, str]) -> dict[str, str]:
    """The learner's environment: every core for torch; a short OpenMP spin (a user's value wins)."""
    learner = {**env, "OMP_NUM_THREADS": str(os.cpu_count() or 1)}
    # libgomp spins ~300k times at each barrier by default; 30k gave 1.24x e2e (BENCHMARKS.md)
    learner.setdefault("GOMP_SPINCOUNT", "30000")
    return learner


def catch_signals() -> None:
    """SIGINT/SIGTERM/SIGHUP (a closed terminal) from now on only mark the run interrupted
    (supervise stops it cleanly); installed first thing, so a signal while the run is being
    planned is not lost, even where SIGINT was inherited ignored."""
    for s in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
        if s == signal.SIGHUP and signal.getsignal(s) is signal.SIG_IGN:
            continue  # started under nohup: a closed terminal must not stop the run
        signal.signal(s, lambda *_: INTERRUPTED.append(True))


def _tend(children: list[Child], run_dir: Path, env: dict[str, str],
          learner_env: dict[str, str]) -> str | None:
    """Restart what crashed; why the run is over, or None while it goes on."""
    for c in children:  # a usage error repeats on every restart: end the run instead
        if not c.alive() and c.proc is not None and c.proc.returncode == USAGE_ERROR:
            return f"{c.role} {REJECTED} (exit {USAGE_ERROR}, see {c.log})"
    learner = children[0]
    if not learner.alive():
        if learner.proc is not None and learner.proc.returncode == 0:
            # 0 also when a signal from elsewhere stopped it: its status file tells
            return "finished" if learner_state(run_dir) == "finished" else "learner stopped"
        if learner.restart_due(time.monotonic()) and learner.crashes >= MAX_CRASHES:
            return (f"learner {FAILED} {learner.crashes} times in a row, each within "
                    f"{STABLE_S:.0f} s of its start (see {learner.log})")
        if learner.restart_due(time.monotonic()):
            learner.restarts += 1
            if "--resume" not in learner.argv:
                learner.argv += ["--resume", "true"]
            learner.start(learner_env)
    for c in children[1:]:
        if (not c.alive() and c.proc is not None and c.proc.returncode != 0
                and c.restart_due(time.monotonic())):
            c.restarts += 1
            c.start(env)
    return None


def supervise(children: list[Child], monitor: Monitor, no_ui: bool, run_dir: Path) -> str:
    """Run until the learner ends or Ctrl-C; returns why: ``finished`` (its budget reached),
    ``learner stopped`` (a signal from elsewhere ended it first), ``interrupted``, or that a
    child rejected its settings (exit status 2: restarting it would fail the same way)."""
    catch_signals()
    env = _child_env()
    learner_env = _learner_env(env)
    if INTERRUPTED:  # a signal while the run was being planned: start nothing
        return "interrupted"
    for c in children:
        c.start(learner_env if c.role == "learner" else env)
    ui = render(monitor, no_ui)
    view_failed = False
    try:
        while not INTERRUPTED:
            why = _tend(children, run_dir, env, learner_env)
            if why is not None:
                return why
            try:
                ui.update()
            except Exception as e:  # noqa: BLE001 - the view only shows the run: never ends it
                if not view_failed:
                    print(f"mintrl up: the live view failed ({type(e).__name__}: {e}); the run "
                          "goes on, its services' /metrics and logs still tell", file=sys.stderr)
                view_failed = True
            time.sleep(1.0)
        return "interrupted"
    finally:
        ui.close()


def shutdown(children: list[Child]) -> None:
    """Learner first (it checkpoints), then everyone else; kill what does not stop in time."""
    order = [children[0], *children[1:]]
    for c in order:
        c.signal(signal.SIGINT)
        if c.role == "learner" and c.proc is not None:
            with contextlib.suppress(subprocess.TimeoutExpired):
                c.proc.wait(STOP_GRACE_S)
    deadline = time.monotonic() + 20
    for c in order:
        if c.proc is None:
            continue
        try:
            c.proc.wait(max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            c.proc.kill()
            c.proc.wait()


def main(argv: Sequence[str]) -> int:
    args = parse(argv)
    catch_signals()
    if not args.run:
        args.run = f"{args.suite}-{args.method}-{time.strftime('%Y%m%d-%H%M%S')}".replace("#", "")
    try:
        children = plan(args)
    except ValueError as e:  # an unknown suite or task: before anything starts
        print(f"mintrl up: error: {e}", file=sys.stderr)
        return USAGE_ERROR
    monitor = Monitor(run=args.run, endpoints={c.role: c.metrics_port for c in children},
                      eval_log=Path(args.runs_dir) / args.run / EVAL_LOG)
    print(f"mintrl up: run {args.run}, {len(children) - 2} actors, logs in "
          f"{Path(args.runs_dir) / args.run / 'logs'}", flush=True)
    try:  # whatever ends the supervision (an error too), the children are stopped
        why = supervise(children, monitor, args.no_ui, Path(args.runs_dir) / args.run)
        if why == "finished":
            deadline = time.monotonic() + args.eval_grace  # the evaluator's final evaluation
            while children[1].alive() and time.monotonic() < deadline and not INTERRUPTED:
                time.sleep(0.5)  # Ctrl-C here skips the wait
    finally:
        shutdown(children)
    print(f"mintrl up: {why}; checkpoints in {Path(args.runs_dir) / args.run / 'checkpoints'}")
    return USAGE_ERROR if REJECTED in why else 1 if why.startswith(f"learner {FAILED}") else 0
