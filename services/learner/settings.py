"""What a learner configuration resolves to, checked before the bus opens: the suite and its
tasks, the SAC settings of the method's preset, the device, and where replay lives."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import torch

from mintrl.envs import make_suite, push
from mintrl.envs.suites import canonical_suite
from mintrl.nn.functional import GOAL_KINDS
from mintrl.policy import MAX_ROTATION_BYTES, rotation_bytes
from mintrl.replay import ReplaySpec, TaskReplay
from mintrl.sac.config import SACConfig
from mintrl.sac.device_replay import DeviceReplay
from mintrl.sac.presets import domain_for, preset
from mintrl.service_main import check_common
from services.learner.config import SAC_FIELDS, LearnerConfig

OBS_DIM, ACT_DIM = 39, 4


def check_method(suite: str, method: str) -> None:
    """Goal-conditioned suites train goal-conditioned networks, and only those."""
    goal_suite = canonical_suite(suite) in push.GOAL_SUITES
    if goal_suite and method not in GOAL_KINDS:
        raise ValueError(f"suite {suite!r} is goal-conditioned: --method must be one of "
                         f"{', '.join(GOAL_KINDS)} (or use the task-indexed suite push10)")
    if not goal_suite and method in GOAL_KINDS:
        raise ValueError(f"--method {method} conditions on goals; suite {suite!r} has none "
                         "(use --suite push)")


def sac_config(cfg: LearnerConfig, num_tasks: int, base: SACConfig | None = None) -> SACConfig:
    """The preset of ``cfg.method`` for the suite, with explicit width/depth overrides."""
    domain = domain_for(cfg.suite, num_tasks)
    base = base or SACConfig(seed=cfg.seed, batch_per_task=cfg.batch_per_task,
                             compile=cfg.compile, compile_mode=cfg.compile_mode,
                             **{k: getattr(cfg, k) for k in SAC_FIELDS})
    sac = preset(cfg.method, domain, cfg.preset, base)
    overrides = {k: v for k, v in (("hidden", cfg.hidden), ("depth", cfg.depth)) if v}
    return dataclasses.replace(sac, **overrides)


def check_rotations(sac: SACConfig, num_tasks: int) -> None:
    """Superposition's policy builds its fixed rotations for every task it hosts (the evaluator
    hosts all): over the policy's budget, actors and evaluator would refuse every params message
    while the learner trained."""
    if sac.method == "superposition":
        size = rotation_bytes(OBS_DIM, sac.hidden, sac.depth, num_tasks)
        if size > MAX_ROTATION_BYTES:
            raise ValueError(f"superposition at hidden {sac.hidden}, depth {sac.depth} for "
                             f"{num_tasks} tasks needs {size} bytes of rotations in the "
                             f"evaluator's policy, over its {MAX_ROTATION_BYTES}: use a "
                             "smaller --hidden or --depth")


def pick_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise ValueError("--device cuda requested but no CUDA device is available")
    return torch.device(name)


@dataclasses.dataclass(frozen=True)
class Settings:
    """What a learner configuration resolves to."""

    suite: Any
    sac: SACConfig
    goal_dim: int
    device: torch.device
    replay_on_device: bool


def check(cfg: LearnerConfig, sac: SACConfig | None = None) -> Settings:
    """Resolve and check the settings that one field alone cannot (run name, suite and tasks,
    method for the suite, network sizes, device, security files) without opening the bus: a
    ValueError here is a bad setting (``python -m services.learner`` exits 2 with its message)."""
    check_common(cfg)
    suite = make_suite(cfg.suite, cfg.tasks or None)
    if cfg.seed + len(suite.names) > 2**32:  # task i's envs are seeded seed + i, below 2**32
        raise ValueError(f"seed must be below 2**32 - {len(suite.names)} (the suite's tasks)")
    sac_cfg = sac or sac_config(cfg, len(suite.names))
    check_method(suite.name, sac_cfg.method)
    check_rotations(sac_cfg, len(suite.names))
    device = pick_device(cfg.device)
    goal_dim = domain_for(cfg.suite, len(suite.names)).goal_dim
    on_device = replay_on_device(cfg.replay_on, device)
    spec = replay_spec(cfg, len(suite.names), goal_dim)
    gpu_replay = on_device and device.type == "cuda"
    if gpu_replay:
        check_device_memory(spec, device)
    check_host_memory(spec, on_device=gpu_replay)
    return Settings(suite, sac_cfg, goal_dim, device, on_device)


def replay_on_device(replay_on: str, device: torch.device) -> bool:
    """``--replay-on``: ``device`` or ``host`` as said; ``auto`` the device when it is CUDA
    (on a CPU the numpy replay draws as fast: BENCHMARKS.md)."""
    return replay_on == "device" or (replay_on == "auto" and device.type == "cuda")


def replay_spec(cfg: LearnerConfig, num_tasks: int, goal_dim: int) -> ReplaySpec:
    return ReplaySpec(num_tasks=num_tasks, capacity=cfg.replay_capacity, obs_dim=OBS_DIM,
                      act_dim=ACT_DIM, goal_dim=goal_dim)


def check_device_memory(spec: ReplaySpec, device: torch.device, share: float = 0.8) -> None:
    """A replay on the GPU may take ``share`` of its free memory at most (the networks, their
    optimisers and the update's activations need the rest)."""
    need = spec.num_tasks * spec.capacity * spec.bytes_per_transition()
    free, _total = torch.cuda.mem_get_info(device)
    if need > share * free:
        raise ValueError(f"a replay of {need / 2**30:.2f} GiB does not fit in {share:.0%} of "
                         f"the {free / 2**30:.2f} GiB free on {device}: keep it on the host "
                         "(--replay-on host) or lower --capacity")


def available_memory() -> int | None:
    """Bytes this process may still take: ``MemAvailable``, or less under a cgroup (v2)
    memory limit (a container's: its usage less the page cache it can drop); None where
    neither can be read."""
    found: list[int] = []
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                found.append(int(line.split()[1]) * 1024)
        cg = Path("/sys/fs/cgroup")
        limit = (cg / "memory.max").read_text().strip()
        if limit != "max":  # its usage counts page cache the kernel takes back when needed
            stat = dict(line.split() for line in (cg / "memory.stat").read_text().splitlines())
            used = int((cg / "memory.current").read_text()) - int(stat.get("inactive_file", 0))
            found.append(int(limit) - used)
    except (OSError, ValueError):
        pass
    return min(found) if found else None


def check_host_memory(spec: ReplaySpec, on_device: bool = False, share: float = 0.9) -> None:
    """A host replay and the copy of it a checkpoint takes (under the ingest lock, so that it
    holds one instant) may take ``share`` of the memory available at most; a replay on the
    device needs that copy on the host only. Its arrays are allocated lazily, so one that
    does not fit would start and be killed hours later, as it filled, or at the first
    checkpoint after it was half full (and at every one after the restart)."""
    replay = spec.num_tasks * spec.capacity * spec.bytes_per_transition()
    need = replay if on_device else 2 * replay
    free = available_memory()
    if free is not None and need > share * free:
        what = "its checkpoint's host copy" if on_device else "a replay and its checkpoint's copy"
        raise ValueError(f"{what}, {need / 2**30:.2f} GiB for a replay of {replay / 2**30:.2f} "
                         f"GiB, does not fit in {share:.0%} of the {free / 2**30:.2f} GiB of "
                         "memory available: lower --capacity")


def make_replay(cfg: LearnerConfig, settings: Settings) -> TaskReplay:
    """The learner's per-task replay: on the host, or on the update's device
    (:class:`DeviceReplay`: sampled there, no batch copied per update)."""
    spec = replay_spec(cfg, len(settings.suite.names), settings.goal_dim)
    if settings.replay_on_device:
        return DeviceReplay(spec, settings.device, seed=cfg.seed)
    return TaskReplay(spec, seed=cfg.seed)
