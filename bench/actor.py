"""Actor benchmark: env steps/s of one actor process vs a bare env loop, and its memory.

For each ``--tasks`` count (default 1 and 5 MT10 tasks) one child process (numpy only: it never
imports torch) builds the hosted tasks' envs and the numpy policy of the MT10 actor published by
the learner (``--method``, paper size), connects to this process over Zenoh like an actor, and
alternates three loops over the same envs, ``--phase-seconds`` / 2 each in turn:

- ``bare``: each env stepped with uniform random actions (``TaskEnv.step``/``reset``), nothing
  else: what the simulator alone costs;
- ``policy``: the bare loop with the actor's one batched policy call per step (sampled actions)
  instead of random ones, nothing else: what acting with the network costs, its cache footprint
  included (it slows the env step that follows it);
- ``actor``: the actor's own :class:`services.actor.loop.EnvLoop`: one batched policy call per
  step for every hosted task, transitions buffered, chunks encoded and published reliably to
  ``transitions/<task>`` (received and counted here), Prometheus counters updated.

``overhead`` = bare rate / actor rate - 1 (the target's figure), split into
``overhead_policy`` = bare / policy - 1 and ``overhead_bookkeeping`` = policy / actor - 1.
The policy phase's cost is split further: ``policy_call_us`` (one batched call, in the loop)
and ``env_step_us_after_policy`` against ``env_step_us_bare`` (per env step; the difference is
what the call's cache and branch-predictor footprint costs the simulator).
``rss_mb`` / ``peak_rss_mb``: the child's resident memory after the run (VmRSS, VmHWM), with the
envs, policy and Zenoh session alive.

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

from bench.common import child_env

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

def _bare(envs: list, obs: list, rng: np.random.Generator, seconds: float, spent: dict
          ) -> int:
    steps, end, clock = 0, time.perf_counter() + seconds, time.perf_counter
    while clock() < end:
        for i, env in enumerate(envs):
            a = rng.uniform(-1.0, 1.0, ACT_DIM).astype(np.float32)
            t = clock()
            r = env.step(a)
            spent["bare_env"] += clock() - t
            obs[i] = env.reset() if r.terminated or r.truncated else r.obs
        steps += len(envs)
    return steps


def _policy(envs: list, obs: list, policy: Any, rng: np.random.Generator, seconds: float,
            spent: dict) -> int:
    steps, end, clock = 0, time.perf_counter() + seconds, time.perf_counter
    while clock() < end:
        t = clock()
        x = obs[0][None] if len(obs) == 1 else np.stack(obs)
        actions = policy.act(x, rng).astype(np.float32)
        spent["policy_call"] += clock() - t
        for i, env in enumerate(envs):
            t = clock()
            r = env.step(actions[i])
            spent["policy_env"] += clock() - t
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
    from mintrl.service_main import NO_SHM_POOL, open_client_bus
    from services.actor.loop import EnvLoop, HostedTask

    suite = make_suite("MT10")
    infos = suite.tasks[: a.tasks]
    msg = wire.decode_params(Path(a.params).read_bytes(), run=RUN)
    policy = NumpyPolicy(msg.net, msg.tensors, tasks=[t.index for t in infos])
    bus = open_client_bus((a.connect,), zenoh_json5=NO_SHM_POOL)  # as services/actor's build
    pubs = {t.index: bus.publisher(wire.transitions_key(RUN, t.index), block=True) for t in infos}
    loop = EnvLoop(RUN, "bench-actor", ActorMetrics(), lambda k, b: pubs[k].put(b),
                   a.chunk_size, 1.0, np.random.default_rng(0))
    loop.hosted = [HostedTask(t.index, t.name, make_task_env(t.name, seed=task_seed(0, t.index)))
                   for t in infos]
    control = wire.Control(run=RUN, state="run", allowance=(10**15,) * 10, received=(0,) * 10)
    envs = [h.env for h in loop.hosted]
    rng = np.random.default_rng(1)
    steps = {"bare": 0, "policy": 0, "actor": 0}
    spent = dict.fromkeys(steps, 0.0)
    inner = dict.fromkeys(("bare_env", "policy_env", "policy_call"), 0.0)
    end = time.perf_counter() + a.seconds
    while time.perf_counter() < end:
        for phase in steps:
            obs = [h.obs for h in loop.hosted]
            t0 = time.perf_counter()
            if phase == "actor":
                steps[phase] += _actor(loop, policy, control, a.phase_seconds / 2)
            elif phase == "policy":
                steps[phase] += _policy(envs, obs, policy, rng, a.phase_seconds / 2, inner)
            else:
                steps[phase] += _bare(envs, obs, rng, a.phase_seconds / 2, inner)
            spent[phase] += time.perf_counter() - t0
            if phase != "actor":
                for h, o in zip(loop.hosted, obs, strict=True):
                    h.obs = o
    loop.flush(force=True)
    rate = {k: steps[k] / spent[k] for k in steps}
    out = {"tasks": a.tasks, "bare_steps_per_s": rate["bare"],
           "policy_steps_per_s": rate["policy"],
           "actor_steps_per_s": rate["actor"], "actor_steps": steps["actor"],
           "overhead": rate["bare"] / rate["actor"] - 1.0,
           "overhead_policy": rate["bare"] / rate["policy"] - 1.0,
           "overhead_bookkeeping": rate["policy"] / rate["actor"] - 1.0,
           "env_step_us_bare": 1e6 * inner["bare_env"] / max(steps["bare"], 1),
           "env_step_us_after_policy": 1e6 * inner["policy_env"] / max(steps["policy"], 1),
           "policy_call_us": 1e6 * inner["policy_call"] / max(steps["policy"], 1) * len(envs),
           "chunks_sent": sum(loop.seqs.values()), **rss_mb(),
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
                out = subprocess.run(cmd, capture_output=True, text=True, check=True,
                                     env=child_env())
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
            "policy_steps_per_s": {k: r["policy_steps_per_s"] for k, r in results.items()},
            "overhead_policy": {k: r["overhead_policy"] for k, r in results.items()},
            "overhead_bookkeeping": {k: r["overhead_bookkeeping"] for k, r in results.items()},
            "processes": results}


if __name__ == "__main__":
    if sys.argv[1:2] == ["--child"]:
        sys.exit(child(sys.argv[2:]))
    from bench.cli import main

    sys.exit(main(["actor", *sys.argv[1:]]))
