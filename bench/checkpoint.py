"""Checkpoint benchmark: writing and reading a learner checkpoint of a full replay.

For ``--suite`` (default MT10) one child process per way fills a replay of ``--capacity`` rows
per task (default the learner's 100,000) with random transitions, then writes the replay's state
with :func:`mintrl.checkpoint.save` and reads it back into a fresh replay, as the learner does
(``save_checkpoint`` / ``restore``; the networks' few MB left out), and reports the times and
how much the process's peak memory grew over what it held before (VmHWM):

- ``streamed``: the rows as tensors (:func:`mintrl.checkpoint.streamed`, the learner's way):
  ``torch.save`` writes each storage to the file;
- ``pickled``: the rows as numpy arrays (the learner's way until 2026-12-14): ``torch.save``
  pickles each into memory first.

Reading back, ``streamed`` maps the file (``checkpoint.load(mmap=True)``, the learner's way
since 2026-12-14 evening), and is also read into memory first (the ``*_read`` keys: the
learner's way before); ``pickled`` reads its file into memory first.

Each phase runs in its own process, so each peak is its own: ``save_peak_mb`` /
``load_peak_mb`` are the growth of the process's peak memory (VmHWM) over its resident memory
just before (VmRSS); the save's counts the replay's copy the snapshot takes (under the ingest
lock, so the write needs no lock), the load's the rows read and the fresh replay they go to.
VmHWM counts a mapped file's pages too, which the kernel can drop under pressure and read again:
``load_anon_mb`` is the growth of the anonymous memory (RssAnon) at the end of the load, the
payload still held, i.e. what reading back really needs.
``restored_equal``: the read-back replay equals the written one. ``check_s``: the CRC-32 check
of every record that each load begins with (:func:`mintrl.checkpoint.check_records`), timed
again by itself after the mapped load (the file in the page cache), and its share of
``load_s``, which includes it.

    mintrl bench checkpoint --json
"""

from __future__ import annotations

import argparse
import gc
import json
import subprocess
import sys
import tempfile
import time
from typing import Any

import numpy as np

from bench.common import (
    SUITES,
    at_least,
    child_env,
    rss_mb,
)

WAYS = ("streamed", "pickled")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--suite", default="MT10", type=str.upper, choices=SUITES,
                   help="MT10 or MT50 (tasks of the replay)")
    p.add_argument("--capacity", type=at_least(int, 1), default=100_000, help="rows per task, all filled")


def _filled(tasks: int, capacity: int) -> Any:
    """A replay of ``tasks`` x ``capacity`` seeded random rows (the same in every process)."""
    from mintrl.replay import ReplaySpec, TaskReplay

    replay = TaskReplay(ReplaySpec(num_tasks=tasks, capacity=capacity, obs_dim=39, act_dim=4))
    rng = np.random.default_rng(0)
    n = capacity
    for t in range(tasks):
        replay.insert(t, {"obs": rng.standard_normal((n, 39), dtype=np.float32),
                          "action": rng.uniform(-1, 1, (n, 4)).astype(np.float32),
                          "reward": rng.standard_normal(n, dtype=np.float32),
                          "next_obs": rng.standard_normal((n, 39), dtype=np.float32),
                          "terminated": rng.random(n) < 0.01})
    gc.collect()
    return replay


def child(argv: list[str]) -> int:
    """One phase in its own process (its peak memory is its own): ``save`` writes the
    checkpoint into ``--dir``, ``load`` reads it into a fresh replay and compares."""
    p = argparse.ArgumentParser()
    p.add_argument("--way", choices=WAYS)
    p.add_argument("--phase", choices=("save", "load"))
    p.add_argument("--tasks", type=int)
    p.add_argument("--capacity", type=int)
    p.add_argument("--dir")
    p.add_argument("--mmap", type=int, default=0)
    a = p.parse_args(argv)
    from mintrl import checkpoint
    from mintrl.replay import TaskReplay

    replay = _filled(a.tasks, a.capacity)
    start = rss_mb()  # growth above what the process holds now, to its new peak
    t0 = time.perf_counter()
    if a.phase == "save":
        state = replay.state_dict()
        if a.way == "streamed":
            state["data"] = checkpoint.streamed(state["data"])
        path = checkpoint.save(a.dir, 1, {"replay": state}, keep=1)
        out = {"save_s": time.perf_counter() - t0, "file_mb": path.stat().st_size / 2**20}
    else:
        fresh = TaskReplay(replay.spec)
        payload = checkpoint.load(checkpoint.latest(a.dir), restore_rng=False,
                                  mmap=bool(a.mmap))
        fresh.load_state_dict(payload["replay"])
        load_s = time.perf_counter() - t0
        t1 = time.perf_counter()  # the CRC check the load began with, once more by itself
        checkpoint.check_records(checkpoint.latest(a.dir))
        out = {"load_s": load_s, "check_s": time.perf_counter() - t1,
               "load_anon_mb": rss_mb()["anon_mb"] - start["anon_mb"],  # payload still held
               "restored_equal": all(np.array_equal(fresh.data[k], replay.data[k])
                                     for k in replay.data)}
        del payload
    out[f"{a.phase}_peak_mb"] = rss_mb()["peak_rss_mb"] - start["rss_mb"]
    print(json.dumps({"way": a.way, "replay_mb": replay.nbytes() / 2**20, **out}), flush=True)
    return 0


def run(args: argparse.Namespace) -> dict[str, Any]:
    tasks = {"MT10": 10, "MT50": 50}[args.suite.upper()]
    ways: dict[str, dict[str, Any]] = {}
    for way in WAYS:
        with tempfile.TemporaryDirectory() as d:
            # (phase, mmap, suffix): the streamed file is also read back unmapped (`_read`)
            reads = [("load", 1, ""), ("load", 0, "_read")] if way == "streamed" \
                else [("load", 0, "")]
            for phase, mmap, suffix in [("save", 0, ""), *reads]:
                out = subprocess.run(
                    [sys.executable, "-m", "bench.checkpoint", "--child", "--way", way, "--phase",
                     phase, "--tasks", str(tasks), "--capacity", str(args.capacity), "--dir", d,
                     "--mmap", str(mmap)], capture_output=True, text=True, check=True,
                    env=child_env())
                got = json.loads(out.stdout.strip().splitlines()[-1])
                ways.setdefault(way, {}).update({
                    f"{k}{suffix}" if k.startswith("load") or k == "restored_equal" else k: v
                    for k, v in got.items()})
    s, p = ways["streamed"], ways["pickled"]
    return {"suite": args.suite, "capacity": args.capacity, "replay_mb": s["replay_mb"],
            "save_peak_mb": s["save_peak_mb"], "save_s": s["save_s"], "load_s": s["load_s"],
            "check_s": s["check_s"], "check_share_of_load": s["check_s"] / s["load_s"],
            "load_peak_mb": s["load_peak_mb"], "load_anon_mb": s["load_anon_mb"],
            "load_s_read": s["load_s_read"], "load_anon_mb_read": s["load_anon_mb_read"],
            "load_anon_mb_pickled": p["load_anon_mb"], "save_peak_mb_pickled": p["save_peak_mb"],
            "save_s_pickled": p["save_s"], "load_s_pickled": p["load_s"],
            "load_peak_mb_pickled": p["load_peak_mb"],
            "save_peak_ratio": p["save_peak_mb"] / max(s["save_peak_mb"], 1e-9),
            "restored_equal": s["restored_equal"] and s["restored_equal_read"]
            and p["restored_equal"], "ways": ways}


if __name__ == "__main__":
    if sys.argv[1:2] == ["--child"]:
        sys.exit(child(sys.argv[2:]))
    from bench.cli import main

    sys.exit(main(["checkpoint", *sys.argv[1:]]))
