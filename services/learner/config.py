"""Learner settings (frozen); the CLI of ``python -m services.learner`` is generated from them."""

from __future__ import annotations

import dataclasses
import math
from typing import Any

from mintrl.config import check_choices, check_endpoints, check_port, require, setting
from mintrl.envs.env import REWARD_VERSIONS
from mintrl.envs.push import GOAL_SUITES, GOALS_PER_ROLLOUT, GOALS_PER_UPDATE, PATHS_PER_GOAL
from mintrl.envs.suites import canonical_suite
from mintrl.nn.functional import KINDS
from mintrl.sac.config import (
    COMPILE_HELP,
    COMPILE_MODE_HELP,
    COMPILE_MODES,
    LOSS_FIELDS,
    PRESETS,
    TORCH_COMPILE_MODES,
    SACConfig,
)

SAC_FIELDS = (*LOSS_FIELDS, "init_alpha", "matmul_precision")
"""The SAC hyperparameters a learner takes as they are (``SACConfig``'s defaults, help and
checks): every one settable on the command line, none hidden in code."""


def _sac_setting(name: str) -> Any:
    """``SACConfig``'s field ``name`` as a learner setting (one definition of each)."""
    f = SACConfig.__dataclass_fields__[name]
    return setting(f.default, f.metadata["help"], choices=f.metadata["choices"])


REPLAY_ON = ("auto", "device", "host")
TASK_CAPACITY = 100_000
GOAL_CAPACITY = 10_000
MIN_UTD, MAX_UTD = 1e-3, 1e3  # updates per env step of each task
MAX_STEPS = 10**12  # env steps per task of warm-up or lead


@dataclasses.dataclass(frozen=True, kw_only=True)
class LearnerConfig:
    """The learner: replay, SAC updates, task assignment, update-to-data control, checkpoints."""

    run: str = setting("default", "run name: keys mintrl/<run>/..., files runs/<run>/")
    suite: str = setting("MT10", "task suite: MT10, MT50, MT10-dup, custom, push (200 goal "
                         "buckets, goal-conditioned methods), push10 (10 buckets as tasks)")
    tasks: tuple[str, ...] = setting((), "task names of the custom suite (comma separated)")
    method: str = setting("mint", "network kind of actor and critics", choices=KINDS)
    preset: str = setting("paper", "network sizing preset (appendix B)", choices=PRESETS)
    hidden: int = setting(0, "hidden width; 0 takes the preset's")
    depth: int = setting(0, "hidden layers; 0 takes the preset's")
    listen: tuple[str, ...] = setting(("tcp/0.0.0.0:7447",), "Zenoh endpoints to listen on")
    security: str = setting("", "JSON file with Zenoh credentials: user/password, TLS (mintrl.security)")
    metrics_port: int = setting(7460, "Prometheus /metrics port (0: off)")
    metrics_addr: str = setting("127.0.0.1", "address /metrics binds to")
    runs_dir: str = setting("runs", "directory holding runs/<run>/")
    batch_per_task: int = setting(128, "samples per task in every update (paper: 128)")
    capacity: int = setting(0, "replay capacity per task (transitions; 0: 100000, or 10000 per "
                                 "bucket of a goal-conditioned suite)")
    updates_per_step: float = setting(1.0, "target gradient updates per env step of each task")
    warmup_steps: int = setting(1_000, "random-action env steps per task before updates start")
    lead_steps: int = setting(100, "env steps per task actors may run ahead of the ratio")
    param_period: int = setting(10, "publish actor params every this many updates")
    env_steps: int = setting(0, "total env step budget over all tasks (0: unlimited)")
    checkpoint_minutes: float = setting(10.0, "minutes between checkpoints (0: only on stop)")
    checkpoint_keep: int = setting(2, "checkpoints kept (0: all)")
    resume: bool = setting(False, "continue from the newest checkpoint of the run")
    max_actors_per_task: int = setting(1, "actors stepping one task; spare actors wait as standby")
    max_path_length: int = setting(500, "episode length the actors use")
    seed: int = setting(0, "seed of networks, replay sampling and the actors' envs")
    device: str = setting("auto", "torch device for the update", choices=("auto", "cpu", "cuda"))
    threads: int = setting(0, "torch CPU threads (0: auto, re-measured while running on CPU)")
    compile: str = setting("auto", COMPILE_HELP, choices=COMPILE_MODES)
    replay_on: str = setting("auto", "where replay lives: on the update's device (sampled "
                             "there, no batch copied per update) or the host; auto: the "
                             "device when it is CUDA", choices=REPLAY_ON)
    compile_mode: str = setting("default", COMPILE_MODE_HELP, choices=TORCH_COMPILE_MODES)
    reward_version: str = setting("v2", "Meta-World reward function of actors and evaluator "
                                  "(v2: Meta-World+'s; v1: the original)", choices=REWARD_VERSIONS)
    goals_per_update: int = setting(GOALS_PER_UPDATE, "goal-conditioned suites: buckets sampled "
                                    "per update, batch_per_task rows each (paper: 9)")
    pooled_steps: int = setting(GOALS_PER_ROLLOUT * PATHS_PER_GOAL, "goal-conditioned suites: "
                                "env steps over all buckets that count as one step of "
                                "updates_per_step, warmup_steps and lead_steps (paper: 9 x 3)")
    gamma: float = _sac_setting("gamma")
    tau: float = _sac_setting("tau")
    actor_lr: float = _sac_setting("actor_lr")
    critic_lr: float = _sac_setting("critic_lr")
    alpha_lr: float = _sac_setting("alpha_lr")
    init_alpha: float = _sac_setting("init_alpha")
    target_entropy_scale: float = _sac_setting("target_entropy_scale")
    log_std_min: float = _sac_setting("log_std_min")
    log_std_max: float = _sac_setting("log_std_max")
    grad_clip: float = _sac_setting("grad_clip")
    matmul_precision: str = _sac_setting("matmul_precision")

    @property
    def replay_capacity(self) -> int:
        if self.capacity:
            return self.capacity
        return GOAL_CAPACITY if canonical_suite(self.suite) in GOAL_SUITES else TASK_CAPACITY

    def __post_init__(self) -> None:
        check_choices(self)
        require(self.capacity >= 0, f"capacity must be >= 0, got {self.capacity}")
        require(self.goals_per_update >= 1, "goals_per_update must be >= 1")
        require(self.pooled_steps >= 1, "pooled_steps must be >= 1")
        require(MIN_UTD <= self.updates_per_step <= MAX_UTD,
                f"updates_per_step must be in [{MIN_UTD}, {MAX_UTD}], got {self.updates_per_step}")
        require(0 <= self.checkpoint_minutes < math.inf,
                f"checkpoint_minutes must be >= 0 and finite, got {self.checkpoint_minutes}")
        require(self.checkpoint_keep >= 0,
                f"checkpoint_keep must be >= 0 (0: all), got {self.checkpoint_keep}")
        for name in ("warmup_steps", "lead_steps"):  # per task, on the wire as uint64 sums
            value = getattr(self, name)
            require(1 <= value <= MAX_STEPS, f"{name} must be in [1, {MAX_STEPS}], got {value}")
        require(self.param_period >= 1, f"param_period must be >= 1, got {self.param_period}")
        require(0 <= self.env_steps <= MAX_STEPS * 2**16,
                f"env_steps must be in [0, {MAX_STEPS * 2**16}] (0: unlimited), got {self.env_steps}")
        require(self.threads >= 0, f"threads must be >= 0 (0: auto), got {self.threads}")
        require(0 <= self.seed < 2**32, f"seed must be in [0, 2**32), got {self.seed}")
        require(self.max_actors_per_task >= 1, "max_actors_per_task must be >= 1")
        require(1 <= self.max_path_length <= 500, "max_path_length must be in [1, 500]")
        check_endpoints("listen", self.listen)
        check_port("metrics_port", self.metrics_port)
