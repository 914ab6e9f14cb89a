"""Actor benchmark: env steps/s of one actor process vs a bare env loop, and its memory.

For each ``--tasks`` count (default 1 and 5 MT10 tasks) one child process (numpy only: it never
imports torch) builds the hosted tasks' envs and the numpy policy of the MT10 actor published by
the learner (``--method``, paper size), connects to this process over Zenoh like an actor, and
alternates, in phases of ``--phase-seconds``, two loops over the same envs:

- ``bare``: each env stepped with uniform random actions (``TaskEnv.step``/``reset``), nothing
  else: what the simulator alone costs;
- ``actor``: the actor's own :class:`services.actor.loop.EnvLoop`: one batched policy call per
  step for every hosted task, transitions buffered, chunks encoded and published reliably to
  ``transitions/<task>`` (received and counted here), Prometheus counters updated.

``overhead`` = bare rate / actor rate - 1. ``rss_mb`` / ``peak_rss_mb``: the child's resident
memory after the run (VmRSS, VmHWM), with the envs, policy and Zenoh session alive.

    mintrl bench actor --seconds 20 --json
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

RUN = "bench"
OBS_DIM, ACT_DIM = 39, 4


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--tasks", default="1,5", help="hosted task counts, one process each")
    p.add_argument("--method", default="mint")
    p.add_argument("--seconds", type=float, default=20.0, help="measuring time per process")
    p.add_argument("--phase-seconds", type=float, default=1.0)
    p.add_argument("--chunk-size", type=int, default=50, help="env steps per message (actor's)")
    p.add_argument("--port", type=int, default=7761)


def params_payload(method: str, num_tasks: int = 10) -> bytes:
    """The params message a learner publishes for the MT10 actor of ``method`` (paper size)."""
    from mintrl import wire
    from mintrl.sac.networks import SACNetworks
    from mintrl.sac.presets import preset

    nets = SACNetworks(preset(method, "MT10"), obs_dim=OBS_DIM, act_dim=ACT_DIM,
                       num_tasks=num_tasks)
    return wire.Params(run=RUN, version=1, net=nets.actor_message_spec(),
                       tensors=nets.actor.export()).encode()


# ------------------------------------------------------------------------------ child process

def _bare(envs: list, obs: list, rng: np.random.Generator, seconds: float) -> int:
    steps, end = 0, time.perf_counter() + seconds
    while time.perf_counter() < end:
        for i, env in enumerate(envs):
            r = env.step(rng.uniform(-1.0, 1.0, ACT_DIM).astype(np.float32))
            obs[i] = env.reset() if r.terminated or r.truncated else r.obs
        steps += len(envs)
    return steps


def _actor(loop: Any, policy: Any, control: Any, seconds: float) -> int:
    steps, end = 0, time.perf_counter() + seconds
    while time.perf_counter() < end:
        steps += loop.step(policy, 1, control)
    return steps


def child(argv: list[str]) -> int:
    """One actor-like process; prints one JSON line."""
    p = argparse.ArgumentParser()
    p.add_argument("--tasks", type=int)
    p.add_argument("--seconds", type=float)
    p.add_argument("--phase-seconds", type=float)
    p.add_argument("--chunk-size", type=int)
    p.add_argument("--params")
    p.add_argument("--connect")
    a = p.parse_args(argv)
    from bench.common import rss_mb
    from mintrl import wire
    from mintrl.envs import make_suite, make_task_env, task_seed
    from mintrl.metrics import ActorMetrics
    from mintrl.policy import NumpyPolicy
    from mintrl.service_main import open_client_bus
    from services.actor.loop import EnvLoop, HostedTask

    suite = make_suite("MT10")
    infos = suite.tasks[: a.tasks]
    msg = wire.decode_params(Path(a.params).read_bytes(), run=RUN)
    policy = NumpyPolicy(msg.net, msg.tensors, tasks=[t.index for t in infos])
    bus = open_client_bus((a.connect,))
    pubs = {t.index: bus.publisher(wire.transitions_key(RUN, t.index), block=True) for t in infos}
    loop = EnvLoop(RUN, "bench-actor", ActorMetrics(), lambda k, b: pubs[k].put(b),
                   a.chunk_size, 1.0, np.random.default_rng(0))
    loop.hosted = [HostedTask(t.index, t.name, make_task_env(t.name, seed=task_seed(0, t.index)))
                   for t in infos]
    control = wire.Control(run=RUN, state="run", allowance=(10**15,) * 10, received=(0,) * 10)
    envs = [h.env for h in loop.hosted]
    rng = np.random.default_rng(1)
    bare = actor = 0
    bare_s = actor_s = 0.0
    end = time.perf_counter() + a.seconds
    while time.perf_counter() < end:
        obs = [h.obs for h in loop.hosted]
        t0 = time.perf_counter()
        bare += _bare(envs, obs, rng, a.phase_seconds / 2)
        t1 = time.perf_counter()
        for h, o in zip(loop.hosted, obs, strict=True):
            h.obs = o
        actor += _actor(loop, policy, control, a.phase_seconds / 2)
        t2 = time.perf_counter()
        bare_s, actor_s = bare_s + t1 - t0, actor_s + t2 - t1
    loop.flush(force=True)
    out = {"tasks": a.tasks, "bare_steps_per_s": bare / bare_s,
           "actor_steps_per_s": actor / actor_s, "actor_steps": actor,
           "overhead": (bare / bare_s) / (actor / actor_s) - 1.0,
           "chunks_sent": sum(s.seq for s in loop.hosted), **rss_mb(),
           "torch_imported": "torch" in sys.modules}
    bus.close()
    print(json.dumps(out), flush=True)
    return 0


# ------------------------------------------------------------------------------ parent

class _Counter:
    def __init__(self) -> None:
        self.messages = 0
        self.bytes = 0
        self.lock = threading.Lock()

    def __call__(self, _key: str, payload: bytes) -> None:
        with self.lock:
            self.messages += 1
            self.bytes += len(payload)


def run(args: argparse.Namespace) -> dict[str, Any]:
    from mintrl import wire
    from mintrl.bus import BusConfig, ZenohBus

    endpoint = f"tcp/127.0.0.1:{args.port}"
    bus = ZenohBus(BusConfig(mode="peer", listen=(endpoint,)))
    counter = _Counter()
    sub = bus.subscribe(wire.transitions_wildcard(RUN), counter)
    results: dict[str, Any] = {}
    try:
        with tempfile.TemporaryDirectory() as tmp:
            params = Path(tmp) / "params.bin"
            params.write_bytes(params_payload(args.method))
            for n in (int(x) for x in args.tasks.split(",")):
                before = counter.messages
                cmd = [sys.executable, "-m", "bench.actor", "--child", "--tasks", str(n),
                       "--seconds", str(args.seconds), "--phase-seconds", str(args.phase_seconds),
                       "--chunk-size", str(args.chunk_size), "--params", str(params),
                       "--connect", endpoint]
                out = subprocess.run(cmd, capture_output=True, text=True, check=True)
                r = json.loads(out.stdout.strip().splitlines()[-1])
                time.sleep(0.5)
                r["chunks_received"] = counter.messages - before
                results[f"tasks_{n}"] = r
    finally:
        sub.close()
        bus.close()
    first = results[next(iter(results))]
    return {"method": args.method, "chunk_size": args.chunk_size,
            "overhead": max(r["overhead"] for r in results.values()),
            "rss_mb_one_task": first["rss_mb"], "peak_rss_mb_one_task": first["peak_rss_mb"],
            "env_steps_per_s": {k: r["actor_steps_per_s"] for k, r in results.items()},
            "bare_steps_per_s": {k: r["bare_steps_per_s"] for k, r in results.items()},
            "processes": results}


if __name__ == "__main__":
    if sys.argv[1:2] == ["--child"]:
        sys.exit(child(sys.argv[2:]))
    from bench.cli import main

    sys.exit(main(["actor", *sys.argv[1:]]))
