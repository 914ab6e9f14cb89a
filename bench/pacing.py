"""Pacing benchmark: the update rate an actor's pacing lets a fast learner reach.

The actor's own :class:`services.actor.loop.EnvLoop` (one task, instant env) against a simulated
learner that updates as soon as :class:`services.learner.ratelimit.UpdateToData` allows, on a
simulated clock (no sleeping, no processes): the actor can take ``--actor-steps-per-s`` env
steps a second, the learner counts a chunk ``--latency`` s after it was sent and publishes
control every 0.1 s (as the service does), which reaches the actor at once. What the pacing
itself costs a fast learner, e.g. a GPU one at 2,000 updates/s, which this machine cannot
show: ``updates_per_s`` for each ``(chunk size, lead)``, at ``updates_per_step`` 1, with the
control acking the chunks it counted (this learner), and as the baseline in the same run
``updates_per_s_time_rule``, the actor timing its chunks (a learner that sends no acks).

    mintrl bench pacing --seconds 20 --json
"""

from __future__ import annotations

import argparse
from typing import Any

import numpy as np

from bench.common import at_least, chunk_rows

CONTROL_PERIOD_S = 0.1  # services.learner.service's


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--seconds", type=at_least(float, 0, above=True), default=20.0,
                   help="simulated seconds per case")
    p.add_argument("--actor-steps-per-s", type=at_least(float, 0, above=True), default=2000.0)
    p.add_argument("--latency", type=at_least(float, 0), default=0.02,
                   help="seconds until a chunk is counted")
    p.add_argument("--cases", default="50:100,50:1000,1000:100", type=_cases,
                   help="comma list of chunk_size:lead_steps")


def _cases(text: str) -> list[tuple[int, int]]:
    """``--cases``: ``chunk:lead`` pairs, a chunk of 1 to 10000 rows and a lead >= 1."""
    try:
        pairs = [tuple(c.split(":")) for c in text.split(",")]
        cases = [(chunk_rows(chunk), at_least(int, 1)(lead)) for chunk, lead in pairs]
    except (ValueError, argparse.ArgumentTypeError):  # a pair that is not two items, or a bad one
        raise argparse.ArgumentTypeError(f"{text!r}: a comma list of chunk:lead, e.g. 50:100, "
                                         "chunk in [1, 10000], lead >= 1") from None
    return cases


class _Clock:
    def __init__(self) -> None:
        self.now = 1000.0

    def __call__(self) -> float:
        return self.now


def simulate(chunk: int, lead: int, seconds: float, steps_per_s: float, latency: float,
             warmup: int = 1000, acks: bool = True) -> float:
    """Updates a second after warm-up, simulated; ``acks``: control acks the chunks counted
    (this learner), else the actor times them (a learner that sends no acks)."""
    from bench.actor import InstantEnv
    from mintrl import wire
    from mintrl.metrics import ActorMetrics
    from services.actor import loop as loop_mod
    from services.learner.ratelimit import UpdateToData

    clock, real = _Clock(), loop_mod.time.monotonic
    loop_mod.time.monotonic = clock  # time.monotonic itself, for this process, until restored
    try:
        sent: list[tuple[float, int, int]] = []  # (sent at, rows, seq)
        loop = loop_mod.EnvLoop("r", "a", ActorMetrics(), lambda _t, _b: sent.append(
            (clock.now, *loop.hosted[0].recent[-1][1::2])), chunk_size=chunk, flush_seconds=1.0,
            rng=np.random.default_rng(0))
        loop.hosted = [loop_mod.HostedTask(0, "t0", InstantEnv(np.zeros(39, np.float32), 4))]
        pace, updates, next_control, control = UpdateToData(1.0, warmup, lead), 0, clock.now, None
        start, warm_at, warm_updates = clock.now, None, 0
        while clock.now - start < seconds:
            if clock.now >= next_control:
                arrived = [(n, seq) for t, n, seq in sent if clock.now - t >= latency]
                counted = sum(n for n, _ in arrived)
                while pace.can_update(updates, np.array([counted])):
                    updates += 1
                ack = {"a": {0: (arrived[-1][1], loop.epoch)}} if arrived else {}
                control = wire.Control(run="r", state="run", allowance=(pace.allowance(updates),),
                                       received=(counted,), warmup=0, acks=ack if acks else None)
                next_control = clock.now + CONTROL_PERIOD_S
                if warm_at is None and counted >= warmup:
                    warm_at, warm_updates = clock.now, updates
            stepped = loop.step(None, 0, control)
            clock.now += 1.0 / steps_per_s if stepped else 0.001
    finally:
        loop_mod.time.monotonic = real
    if warm_at is None or clock.now <= warm_at:
        return 0.0
    return (updates - warm_updates) / (clock.now - warm_at)


def run(args: argparse.Namespace) -> dict[str, Any]:
    cases, timed = {}, {}
    for chunk, lead in args.cases:
        name, sim = f"chunk{chunk}_lead{lead}", (chunk, lead, args.seconds, args.actor_steps_per_s,
                                                 args.latency)
        cases[name], timed[name] = simulate(*sim), simulate(*sim, acks=False)
    return {"actor_steps_per_s": args.actor_steps_per_s, "latency_s": args.latency,
            "seconds": args.seconds, "updates_per_s": cases,
            "updates_per_s_time_rule": timed,
            "ratio": {k: v / timed[k] if timed[k] else None for k, v in cases.items()}}
