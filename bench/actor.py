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

``overhead`` = bare rate / actor rate - 1 (the target's figure, over the whole run), split into
``overhead_policy`` = bare / policy - 1 and ``overhead_bookkeeping`` = policy / actor - 1;
``*_median_round``: the same ratios taken within each round (one turn of the three loops) and
their median over rounds, which a machine whose speed changes from second to second moves less.
The policy phase's cost is split further: ``policy_call_us`` (one batched call, in the loop)
and ``env_step_us_after_policy`` against ``env_step_us_bare`` (per env step; the difference is
what the call's cache and branch-predictor footprint costs the simulator).
``loop_us_per_step_instant_env``: what is left of the bookkeeping without the simulator, measured
once after the rounds: the actor's loop stepping instant envs (a fixed observation) with a fixed
policy, chunks taken and encoded but not sent, in us per env step.
``policy_call_us_{paper,width16}_{hot,cold}``: the policy call alone, measured once after the
rounds, right after another call (hot) or after a 16 MB write pass (cold, as after an env step),
for the actor's policy and for one of the same kind 16 units wide (almost no weights): the
narrow one's cold excess is what the call's code costs to fetch again, the rest of the wide
one's is its weights.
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

from bench.common import (
    at_least,
    child_env,
    chunk_rows,
    int_list,
    interleave,
    median_ratio,
    methods,
    port,
)

RUN = "bench"
OBS_DIM, ACT_DIM = 39, 4


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--tasks", default="1,5", type=int_list, help="hosted task counts, one process each")
    p.add_argument("--method", default="mint", choices=methods())
    p.add_argument("--seconds", type=at_least(float, 0, above=True), default=20.0,
                   help="measuring time per process")
    p.add_argument("--phase-seconds", type=at_least(float, 0, above=True), default=1.0)
    p.add_argument("--chunk-size", type=chunk_rows, default=50, help="env steps per message (actor's)")
    p.add_argument("--port", type=port, default=7761)


def params_payload(method: str, num_tasks: int = 10, hidden: int | None = None) -> bytes:
    """The params message a learner publishes for the MT10 actor of ``method`` (paper size, or
    ``hidden`` units wide)."""
    import dataclasses

    from mintrl import wire
    from mintrl.sac.networks import SACNetworks
    from mintrl.sac.presets import preset

    cfg = preset(method, "MT10")
    if hidden is not None:
        cfg = dataclasses.replace(cfg, hidden=hidden)
    nets = SACNetworks(cfg, obs_dim=OBS_DIM, act_dim=ACT_DIM, num_tasks=num_tasks)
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


def _policy(envs: list, obs: list, policy: Any, rng: Any, seconds: float,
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


class InstantEnv:
    """A stand-in env that costs nothing: returns a fixed observation, ends episodes on time."""

    def __init__(self, obs: np.ndarray, act_dim: int, length: int = 500) -> None:
        from mintrl.envs.env import StepResult

        self.obs, self.act_dim, self.length, self.t = obs, act_dim, length, 0
        self.result = StepResult

    def reset(self) -> np.ndarray:
        self.t = 0
        return self.obs

    def step(self, _action: np.ndarray) -> Any:
        self.t += 1
        return self.result(self.obs.copy(), 0.0, False, self.t >= self.length, False)

    def close(self) -> None:
        pass


class _FixedPolicy:
    def __init__(self, rows: int, act_dim: int) -> None:
        self.actions = np.zeros((rows, act_dim), np.float32)

    def act(self, _obs: np.ndarray, _rng: Any, **_: Any) -> np.ndarray:
        return self.actions


def _loop_cost(infos: list, act_dim: int, chunk_size: int, obs: list, control: Any,
               steps: int = 20_000) -> float:
    """The actor loop's own cost per env step, us: :class:`EnvLoop` on instant envs with a fixed
    policy, chunks taken and encoded but not sent. What is left of ``overhead_bookkeeping``
    without the simulator's time: a figure this machine's load barely moves."""
    from mintrl.metrics import ActorMetrics
    from services.actor.loop import EnvLoop, HostedTask

    loop = EnvLoop(RUN, "bench-loop", ActorMetrics(), lambda k, b: None, chunk_size, 1.0,
                   np.random.default_rng(0))
    loop.hosted = [HostedTask(t.index, t.name, InstantEnv(o, act_dim))
                   for t, o in zip(infos, obs, strict=True)]
    fixed = _FixedPolicy(len(infos), act_dim)
    for _ in range(200):
        loop.step(fixed, 1, control)
    t0, n = time.perf_counter(), 0
    while n < steps:
        n += loop.step(fixed, 1, control)
    return 1e6 * (time.perf_counter() - t0) / n


EVICT_BYTES = 16 * 2**20  # 8x this machine's 2 MB L2 per core: what an env step leaves cold


def _call_split(policies: dict[str, Any], x: np.ndarray, rounds: int = 300) -> dict[str, float]:
    """The policy call alone, median us: ``hot`` (right after another call) and ``cold`` (after
    a write pass over :data:`EVICT_BYTES`, as after an env step), for each policy. A policy of
    the same kind but 16 units wide holds almost no weights: its cold-minus-hot is what
    fetching the call's *code* (numpy's and the interpreter's) costs; the paper-width policy's
    excess over that is what fetching its weights costs."""
    from mintrl.policy import NoiseBlocks

    evict = np.ones(EVICT_BYTES // 4, np.float32)
    rng = NoiseBlocks(np.random.default_rng(2))  # as the actor draws
    times: dict[str, list[int]] = {f"{k}_{c}": [] for k in policies for c in ("hot", "cold")}
    clock = time.perf_counter_ns
    for _ in range(rounds):
        for name, pol in policies.items():
            evict += 1.0
            t = clock()
            pol.act(x, rng)
            times[f"{name}_cold"].append(clock() - t)
            t = clock()
            pol.act(x, rng)
            times[f"{name}_hot"].append(clock() - t)
    return {f"policy_call_us_{k}": float(np.median(v)) / 1000 for k, v in times.items()}


def child(argv: list[str]) -> int:
    """One actor-like process; prints one JSON line."""
    p = argparse.ArgumentParser()
    p.add_argument("--tasks", type=int)
    p.add_argument("--seconds", type=float)
    p.add_argument("--phase-seconds", type=float)
    p.add_argument("--chunk-size", type=int)
    p.add_argument("--params")
    p.add_argument("--tiny-params")
    p.add_argument("--connect")
    a = p.parse_args(argv)
    import services.actor.service  # noqa: F401 - the real actor's modules count in its memory
    from bench.common import rss_mb
    from mintrl import wire
    from mintrl.envs import make_suite, make_task_env, task_seed
    from mintrl.metrics import ActorMetrics
    from mintrl.policy import NoiseBlocks, NumpyPolicy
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
    noise = NoiseBlocks(np.random.default_rng(3))  # the policy's draws, as the actor's loop
    inner = dict.fromkeys(("bare_env", "policy_env", "policy_call"), 0.0)
    half = a.phase_seconds / 2

    def phase(run_steps: Any) -> Any:
        def fn() -> int:
            obs = [h.obs for h in loop.hosted]
            n = run_steps(obs)
            for h, o in zip(loop.hosted, obs, strict=True):
                h.obs = o
            return n
        return fn

    fns = {"bare": phase(lambda obs: _bare(envs, obs, rng, half, inner)),
           "policy": phase(lambda obs: _policy(envs, obs, policy, noise, half, inner)),
           "actor": lambda: _actor(loop, policy, control, half)}
    rates = interleave(fns, a.seconds, min_rounds=1)
    loop.flush(force=True)
    rate = {k: r["units_per_s"] for k, r in rates.items()}
    steps = {k: r["units"] for k, r in rates.items()}
    by_round = {k: r["rounds_per_s"] for k, r in rates.items()}
    tiny_msg = wire.decode_params(Path(a.tiny_params).read_bytes(), run=RUN)  # a few kB
    out = {"tasks": a.tasks, "rounds": rates["bare"]["rounds"],
           "bare_steps_per_s": rate["bare"], "policy_steps_per_s": rate["policy"],
           "actor_steps_per_s": rate["actor"], "actor_steps": steps["actor"],
           "overhead": rate["bare"] / rate["actor"] - 1.0,
           "overhead_policy": rate["bare"] / rate["policy"] - 1.0,
           "overhead_bookkeeping": rate["policy"] / rate["actor"] - 1.0,
           "overhead_median_round": median_ratio(by_round["bare"], by_round["actor"]) - 1.0,
           "overhead_policy_median_round": median_ratio(by_round["bare"], by_round["policy"]) - 1.0,
           "overhead_bookkeeping_median_round":
               median_ratio(by_round["policy"], by_round["actor"]) - 1.0,
           "env_step_us_bare": 1e6 * inner["bare_env"] / max(steps["bare"], 1),
           "env_step_us_after_policy": 1e6 * inner["policy_env"] / max(steps["policy"], 1),
           "policy_call_us": 1e6 * inner["policy_call"] / max(steps["policy"], 1) * len(envs),
           "loop_us_per_step_instant_env": _loop_cost(infos, envs[0].act_dim, a.chunk_size,
                                                      [h.obs for h in loop.hosted], control),
           "chunks_sent": sum(loop.seqs.values()), **rss_mb(),  # before the split's buffer
           **_call_split({"paper": policy, "width16": NumpyPolicy(
               tiny_msg.net, tiny_msg.tensors, tasks=[t.index for t in infos])},
                         np.stack([h.obs for h in loop.hosted])),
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
            tiny = Path(tmp) / "params-width16.bin"
            tiny.write_bytes(params_payload(args.method, hidden=16))
            for n in args.tasks:
                before = counter.messages
                cmd = [sys.executable, "-m", "bench.actor", "--child", "--tasks", str(n),
                       "--seconds", str(args.seconds), "--phase-seconds", str(args.phase_seconds),
                       "--chunk-size", str(args.chunk_size), "--params", str(params),
                       "--tiny-params", str(tiny), "--connect", endpoint]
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
            "overhead_median_round": {k: r["overhead_median_round"] for k, r in results.items()},
            "loop_us_per_step_instant_env": {k: r["loop_us_per_step_instant_env"]
                                             for k, r in results.items()},
            "rss_mb_one_task": first["rss_mb"], "peak_rss_mb_one_task": first["peak_rss_mb"],
            "env_steps_per_s": {k: r["actor_steps_per_s"] for k, r in results.items()},
            "bare_steps_per_s": {k: r["bare_steps_per_s"] for k, r in results.items()},
            "policy_steps_per_s": {k: r["policy_steps_per_s"] for k, r in results.items()},
            "overhead_policy": {k: r["overhead_policy"] for k, r in results.items()},
            "overhead_bookkeeping": {k: r["overhead_bookkeeping"] for k, r in results.items()},
            "policy_call_us": {k: {c: r[f"policy_call_us_{c}"] for c in (
                "paper_hot", "paper_cold", "width16_hot", "width16_cold")}
                for k, r in results.items()},
            "processes": results}


if __name__ == "__main__":
    if sys.argv[1:2] == ["--child"]:
        sys.exit(child(sys.argv[2:]))
    from bench.cli import main

    sys.exit(main(["actor", *sys.argv[1:]]))
