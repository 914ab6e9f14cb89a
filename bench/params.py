"""Params benchmark: time from the learner publishing actor params until every subscribed actor
has applied them.

This process plays the learner: it holds the MT10 SAC networks (``--method``, paper size) and,
``--count`` times, exports the actor and hands the ``params`` message to the learner's own
:class:`services.learner.publisher.ParamsPublisher` (its thread encodes it and puts it on a
latest-wins publisher), exactly as the learner's ``publish_params`` does. ``--actors`` child processes (numpy
only) connect as Zenoh clients and run the actor's own :class:`services.actor.params.ParamClient`
(decode and check the message, rebuild the numpy policy for the tasks they host, swap it in);
each records when a version became current. With ``--busy`` the children also step a Meta-World
env in their main thread the whole time, as a real actor does (the GIL is shared).

Reported: ``publish_ms`` (export + submit: what the update loop pays), ``send_ms`` (submit to
sent, on the publisher's thread: queueing + encode + put; ``put_ms`` the put alone), and latency
from
the start of publishing to applied, over every (version, actor): ``latency_ms_p50``, ``_p99``,
split into ``arrive_ms_*`` (until the actor's callback starts: encode, put, delivery) and
``apply_ms_*`` (the callback: decode, check, rebuild the policy),
``_max`` (the first ``--warmup`` publishes, which set up links and shared memory, are reported
apart), and ``missed`` (versions an actor never applied; latest-wins may skip one when a newer
one is already there).

    mintrl bench params --actors 4 --count 50 --json
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from typing import Any

from bench.common import at_least, child_env, methods, percentile, port

RUN = "bench"
OBS_DIM, ACT_DIM, TASKS = 39, 4, 10


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--actors", type=at_least(int, 1), default=4)
    p.add_argument("--method", default="mint", choices=methods())
    p.add_argument("--count", type=at_least(int, 1), default=50, help="params messages published")
    p.add_argument("--period", type=at_least(float, 0, above=True), default=0.2,
                   help="seconds between publishes")
    p.add_argument("--busy", action="store_true", help="children step an env meanwhile")
    p.add_argument("--warmup", type=at_least(int, 0), default=2,
                   help="first publishes left out of the statistics (links and shared memory "
                        "are set up on first use); their latency is reported apart")
    p.add_argument("--port", type=port, default=7763)


# ------------------------------------------------------------------------------ child process

def child(argv: list[str]) -> int:
    p = argparse.ArgumentParser()
    p.add_argument("--tasks")
    p.add_argument("--count", type=int)
    p.add_argument("--connect")
    p.add_argument("--busy", action="store_true")
    p.add_argument("--timeout", type=float)
    a = p.parse_args(argv)
    import numpy as np

    from mintrl import wire
    from mintrl.service_main import NO_SHM_POOL, open_client_bus
    from services.actor.params import ParamClient

    tasks = tuple(int(t) for t in a.tasks.split(","))
    client = ParamClient(RUN)
    client.set_tasks(tasks)
    applied: dict[int, float] = {}
    arrived: dict[int, float] = {}

    def on_params(key: str, payload: bytes) -> None:
        t = time.monotonic()
        client.on_params(key, payload)
        if client.version not in applied:
            applied[client.version], arrived[client.version] = time.monotonic(), t

    bus = open_client_bus((a.connect,), zenoh_json5=NO_SHM_POOL)  # as actors' sessions
    sub = bus.subscribe(wire.params_key(RUN), on_params)
    env = None
    if a.busy:
        from mintrl.envs import make_task_env

        env = make_task_env("reach-v3", seed=0)
        env.reset()
    time.sleep(1.0)
    print("ready", flush=True)
    rng, end = np.random.default_rng(0), time.monotonic() + a.timeout
    while client.version < a.count and time.monotonic() < end:
        if env is None:
            time.sleep(0.005)
            continue
        r = env.step(rng.uniform(-1, 1, 4).astype(np.float32))
        if r.truncated:
            env.reset()
    sub.close()
    bus.close()
    print(json.dumps({"tasks": list(tasks), "applied": applied, "arrived": arrived}), flush=True)
    return 0


# ------------------------------------------------------------------------------ parent

def _timed(fn: Any, *args: Any) -> float:
    t = time.monotonic()
    fn(*args)
    return time.monotonic() - t


def _split(n: int, k: int) -> list[list[int]]:
    return [list(range(i * k // n, (i + 1) * k // n)) for i in range(n)]


def run(args: argparse.Namespace) -> dict[str, Any]:
    from mintrl import wire
    from mintrl.bus import BusConfig, ZenohBus
    from mintrl.sac.networks import SACNetworks
    from mintrl.sac.presets import preset
    from services.learner.publisher import ParamsPublisher

    nets = SACNetworks(preset(args.method, "MT10"), obs_dim=OBS_DIM, act_dim=ACT_DIM,
                       num_tasks=TASKS)
    endpoint = f"tcp/127.0.0.1:{args.port}"
    bus = ZenohBus(BusConfig(mode="peer", listen=(endpoint,)))
    pub = bus.publisher(wire.params_key(RUN), block=False)
    timeout = args.count * args.period + 60
    cmd = [sys.executable, "-m", "bench.params", "--child", "--count", str(args.count),
           "--connect", endpoint, "--timeout", str(timeout)] + (["--busy"] if args.busy else [])
    procs = [subprocess.Popen([*cmd, "--tasks", ",".join(map(str, t))], stdout=subprocess.PIPE,
                              text=True, env=child_env()) for t in _split(args.actors, TASKS)]
    try:
        for p in procs:
            assert p.stdout is not None and p.stdout.readline().strip() == "ready"
        started, publish_s, put_s, sent = {}, [], [], {}
        publisher = ParamsPublisher(lambda b: put_s.append(_timed(pub.put, b)),
                                    on_sent=lambda v: sent.setdefault(v, time.monotonic()))
        for version in range(1, args.count + 1):
            t0 = started[version] = time.monotonic()
            publisher.submit(wire.Params(run=RUN, version=version, net=nets.actor_message_spec(),
                                         tensors=nets.actor.export()))
            publish_s.append(time.monotonic() - t0)
            time.sleep(args.period)
        publisher.close(timeout=10)
        size = len(publisher.payload or b"")
        outs = [json.loads(p.communicate(timeout=timeout)[0].strip().splitlines()[-1])
                for p in procs]
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
        bus.close()
    lat = [(t - started[int(v)]) * 1e3 for o in outs for v, t in o["applied"].items()
           if int(v) in started and int(v) > args.warmup]
    first = [(t - started[int(v)]) * 1e3 for o in outs for v, t in o["applied"].items()
             if int(v) in started and int(v) <= args.warmup]
    arrive = [(o["arrived"][v] - started[int(v)]) * 1e3 for o in outs for v in o["applied"]
              if int(v) in started and int(v) > args.warmup]
    apply = [(o["applied"][v] - o["arrived"][v]) * 1e3 for o in outs for v in o["applied"]
             if int(v) in started and int(v) > args.warmup]
    missed = sum(args.count - len(o["applied"]) for o in outs)
    publish_s = publish_s[args.warmup:] or publish_s
    send = [sent[v] - started[v] for v in sorted(sent) if v > args.warmup] or [float("nan")]
    return {"method": args.method, "actors": args.actors, "busy": args.busy,
            "count": args.count, "message_bytes": size,
            "publish_ms": 1e3 * sum(publish_s) / len(publish_s),
            "publish_ms_max": 1e3 * max(publish_s),
            "put_ms": 1e3 * sum(put_s) / len(put_s), "publish_ms_p50": 1e3 * percentile(publish_s, 50),
            "send_ms_p50": 1e3 * percentile(send, 50), "send_ms_max": 1e3 * max(send),
            "latency_ms_p50": percentile(lat, 50), "latency_ms_p99": percentile(lat, 99),
            "latency_ms_max": max(lat) if lat else float("nan"), "missed": missed,
            "arrive_ms_p50": percentile(arrive, 50), "arrive_ms_p99": percentile(arrive, 99),
            "apply_ms_p50": percentile(apply, 50), "apply_ms_p99": percentile(apply, 99),
            "warmup_latency_ms_max": max(first) if first else float("nan"),
            "samples": len(lat)}


if __name__ == "__main__":
    if sys.argv[1:2] == ["--child"]:
        sys.exit(child(sys.argv[2:]))
    from bench.cli import main

    sys.exit(main(["params", *sys.argv[1:]]))
