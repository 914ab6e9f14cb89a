"""What a learner checks before it continues a run from a checkpoint, or starts one afresh."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from mintrl import checkpoint
from mintrl.config import SettingError, as_dict
from mintrl.envs import make_suite
from mintrl.envs.suites import canonical_suite
from mintrl.sac.config import LOSS_FIELDS, SACConfig
from services.learner.config import LearnerConfig


class ResumeError(SettingError):
    """The checkpoint to resume belongs to a run with other settings: a bad setting (the
    service exits 2, and is not restarted), not a failure."""


RUN_NETWORK_FIELDS = ("method", "hidden", "depth", "gen_hidden", "task_embed")
"""The SAC settings a checkpoint must share with the run resuming it (the network it holds)."""
RUN_ALGORITHM_FIELDS = LOSS_FIELDS
"""... and the losses it trains with: resumed under others, the run would be two runs in one
(and the optimisers would keep the checkpoint's learning rates, whatever the flags said)."""


def check_same_run(path: Path, payload: dict, cfg: LearnerConfig, task_names: Sequence[str],
                   sac_cfg: SACConfig, replay_spec: Any) -> None:
    """A checkpoint resumes only the run it was saved by: the same tasks in the same order,
    the same network and the same replay. Replay buckets, temperatures and per-task parameters
    are indexed by task, so tasks in another order would load without an error, each task
    training on another's data and parameters."""
    saved_cfg, saved_sac = payload.get("config", {}), payload.get("sac_config", {})
    suite = canonical_suite(saved_cfg.get("suite", cfg.suite))
    names = payload.get("task_names")
    if names is None:  # checkpoints from before task_names: the suite's names as then
        names = make_suite(suite, saved_cfg.get("tasks") or None).names
    differ = []
    if list(names) != list(task_names):
        differ.append(f"tasks {list(names)} (now {list(task_names)})")
    if suite != canonical_suite(cfg.suite):
        differ.append(f"suite {suite!r} (now {canonical_suite(cfg.suite)!r})")
    now = as_dict(sac_cfg)
    differ += [f"{k} {saved_sac[k]!r} (now {now[k]!r})"
               for k in (*RUN_NETWORK_FIELDS, *RUN_ALGORITHM_FIELDS)
               if k in saved_sac and saved_sac[k] != now[k]]
    saved_replay, replay = payload.get("replay", {}).get("spec"), dataclasses.asdict(replay_spec)
    if saved_replay is not None and saved_replay != replay:
        differ.append(f"replay {saved_replay} (now {replay})")
    if differ:
        raise ResumeError(f"{path} was saved by a run with other settings: "
                          f"{'; '.join(differ)}. Resume with that run's settings, or start "
                          "another run (--run)")


def refuse_earlier_attempt(directory: Path, run: str) -> None:
    """A learner started without ``--resume`` must not find checkpoints of its run: pruning by
    update count would delete its own first checkpoints in favour of the older attempt's, and
    the first restart with ``--resume`` (``mintrl up`` restarts a crashed learner so) would
    silently continue that attempt."""
    found = checkpoint.latest(directory)
    if found is not None:
        raise ResumeError(f"{directory} holds checkpoints of an earlier attempt of run {run!r} "
                          f"(newest {found.name}): continue it with --resume true, or start "
                          "another run (--run)")
