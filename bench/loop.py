"""Learner loop benchmark: what the learner's step costs besides the SAC update itself.

One in-process :class:`~services.learner.service.LearnerService` (the in-process bus; its replay
filled through its own ingest) runs ``--updates`` steps; each step samples replay, builds the
batch, runs the update, folds its losses into the guard, and every ``--param-period`` updates
checks the window, may keep a good copy of the state, exports the actor and hands it to the
params publisher. Reported:

- ``step_ms`` (wall time per step), ``update_ms`` (the update alone, timed inside the same
  steps), ``outside_ms`` = their difference and ``outside_share`` of the step;
- the guard's parts, each timed on the same state in the same run: ``check_ms`` (one window
  check: the actor's parameter sums plus the losses, one host read) against
  ``check_isfinite_ms`` (an element-wise ``isfinite`` over the same tensors, as the learner did
  once after every update), ``check_whole_ms`` (the check made before a copy is kept or a
  checkpoint written: every tensor of the state, moments included), and ``keep_ms`` (one copy
  of the whole state for rollbacks, taken as often as it costs at most ``keep_share`` of the
  time; it was taken at every publish);
- where the batch comes from (``--replay-on``, as the learner's: ``auto`` is the device replay
  on CUDA, the host replay on a CPU), and what drawing one costs the host either way, on copies
  of the learner's replay in the same run: ``draw_host_ms`` (host replay sample + the
  :class:`~mintrl.sac.staging.Stager`'s batch: one packed non-blocking copy on CUDA) against
  ``draw_device_ms`` (:class:`~mintrl.sac.device_replay.DeviceReplay`: drawn on the device).
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from typing import Any

import numpy as np
import torch

from bench.common import at_least
from bench.learner import add_compile_mode_argument, add_network_arguments
from mintrl import heap, wire
from mintrl.bus import LocalBus, LocalNetwork
from mintrl.replay import TaskReplay
from mintrl.sac.config import COMPILE_MODES
from mintrl.sac.device_replay import DeviceReplay
from mintrl.sac.staging import Stager
from services.learner import service as learner_service
from services.learner.config import REPLAY_ON, LearnerConfig
from services.learner.service import LearnerService

RUN = "bench-loop"
OBS_DIM, ACT_DIM, CHUNK = 39, 4, 512


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_network_arguments(p)
    p.add_argument("--param-period", type=at_least(int, 1), default=10, help="as the learner's")
    p.add_argument("--updates", type=at_least(int, 1), default=200, help="steps timed")
    p.add_argument("--rows", type=at_least(int, 1), default=2048, help="transitions ingested per task")
    p.add_argument("--threads", type=at_least(int, 0), default=0,
                   help="torch threads (0: torch's default)")
    p.add_argument("--compile", default="off", choices=COMPILE_MODES,
                   help="the update's (default off: the loop's cost does not depend on it)")
    add_compile_mode_argument(p)
    p.add_argument("--replay-on", default="auto", choices=REPLAY_ON,
                   help="where the learner's replay lives, as its --replay-on")


def _fill(learner: LearnerService, rows: int) -> None:
    rng = np.random.default_rng(0)
    for task in range(learner.num_tasks):
        for seq, start in enumerate(range(0, rows, CHUNK)):
            n = min(CHUNK, rows - start)
            learner.ingest.handle(wire.transitions_key(RUN, task), wire.Transitions(
                run=RUN, actor="bench", task=task, seq=seq, policy_version=0,
                obs=rng.standard_normal((n, OBS_DIM), dtype=np.float32),
                action=rng.uniform(-1, 1, (n, ACT_DIM)).astype(np.float32),
                reward=rng.standard_normal(n, dtype=np.float32),
                next_obs=rng.standard_normal((n, OBS_DIM), dtype=np.float32),
                terminated=np.zeros(n, bool), truncated=np.zeros(n, bool),
                success=np.zeros(n, bool)).encode())


def _ms(fn: Any, n: int) -> float:
    times = []
    for _ in range(n):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times) * 1e3


def _isfinite_check(learner: LearnerService) -> bool:
    params = [p.detach() for p in learner.state.nets.actor.parameters()]
    params.append(learner.state.nets.log_alpha.detach())
    return bool(torch.stack([torch.isfinite(p).all() for p in params]).all())


def _draw_costs(learner: LearnerService, n: int = 200) -> tuple[float, float]:
    """Host time to draw one batch (ms, median of ``n``) from a host replay plus the Stager,
    and from a device replay, both loaded with the learner's rows."""
    state, device = learner.replay.state_dict(), learner.device
    host, dev = TaskReplay(learner.replay.spec), DeviceReplay(learner.replay.spec, device)
    host.load_state_dict(state)
    dev.load_state_dict(state)
    stager, per_task = Stager(device), learner.sac_cfg.batch_per_task
    tasks = learner.schedule.tasks(host.size)
    timed = {"host": lambda: stager.batch(host.sample(per_task, tasks), tasks),
             "device": lambda: dev.sample_batch(per_task, tasks)}
    for fn in timed.values():  # first calls
        _ms(fn, 5)
    out = {name: _ms(fn, n) for name, fn in timed.items()}
    if device.type == "cuda":
        torch.cuda.synchronize()
    return out["host"], out["device"]


def run(args: argparse.Namespace) -> dict[str, Any]:
    if args.threads:
        torch.set_num_threads(args.threads)
    with tempfile.TemporaryDirectory(prefix="mintrl-bench-loop-") as runs:
        cfg = LearnerConfig(run=RUN, suite=args.suite, method=args.method, preset=args.preset,
                            hidden=args.hidden, depth=args.depth,
                            batch_per_task=args.batch_per_task, warmup_steps=1,
                            param_period=args.param_period, metrics_port=0, runs_dir=runs,
                            checkpoint_minutes=0, compile=args.compile,
                            compile_mode=args.compile_mode, replay_on=args.replay_on,
                            threads=args.threads or torch.get_num_threads())
        heap.keep_freed()  # as the learner's process (services.learner.service.build)
        learner = LearnerService(cfg, LocalBus(LocalNetwork()))
        learner.wire_up()
        try:
            _fill(learner, args.rows)
            learner.guard.remember(learner.state)
            inside = [0.0]
            update = learner_service.update_on_device

            def timed_update(*a: Any) -> Any:
                t0 = time.perf_counter()
                out = update(*a)
                inside[0] += time.perf_counter() - t0
                return out

            learner_service.update_on_device = timed_update  # type: ignore[assignment]
            try:
                for _ in range(2 * args.param_period):  # first calls (and compiles)
                    if not learner.step():
                        raise RuntimeError("the learner would not update: raise --rows")
                inside[0] = 0.0
                n = 0
                t0 = time.perf_counter()
                while n < args.updates and learner.step():
                    n += 1
                if learner.device.type == "cuda":  # queued work counts (update_ms: queueing)
                    torch.cuda.synchronize()
                wall = time.perf_counter() - t0
            finally:
                learner_service.update_on_device = update  # type: ignore[assignment]
            if n < args.updates:
                raise RuntimeError(f"only {n} updates paced by {args.rows} rows: raise --rows")
            learner.publisher.flush(10)
            losses = torch.zeros(4, device=learner.device)

            def window_check(whole: bool = False) -> bool:
                learner.guard.observe(losses)
                return learner.guard.settle(learner.state, whole)

            check = _ms(window_check, 20)
            check_whole = _ms(lambda: window_check(True), 20)
            check_old = _ms(lambda: _isfinite_check(learner), 20)
            keep = _ms(lambda: learner.guard.remember(learner.state), 5)
            draw_host, draw_device = _draw_costs(learner)
        finally:
            learner.close()
    step_ms, update_ms = wall / n * 1e3, inside[0] / n * 1e3
    return {"suite": args.suite, "method": args.method, "hidden": learner.sac_cfg.hidden,
            "depth": learner.sac_cfg.depth, "param_period": args.param_period, "updates": n,
            "threads": torch.get_num_threads(),
            "compiled": bool(learner.state.phases and learner.state.phases.compiled),
            "compile_mode": args.compile_mode, "replay_on_device": learner.replay_on_device,
            "draw_host_ms": draw_host, "draw_device_ms": draw_device,
            "draw_speedup": draw_host / draw_device,
            "step_ms": step_ms, "update_ms": update_ms, "outside_ms": step_ms - update_ms,
            "outside_share": (step_ms - update_ms) / step_ms,
            "check_ms": check, "check_isfinite_ms": check_old,
            "check_speedup": check_old / check, "check_whole_ms": check_whole, "keep_ms": keep,
            "keep_share": learner.guard.keep_share}
