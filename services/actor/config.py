"""Actor settings (frozen); the CLI of ``python -m services.actor`` is generated from them."""

from __future__ import annotations

import dataclasses
import math

from mintrl.config import require, setting
from mintrl.envs.push import GOALS_PER_ROLLOUT, PATHS_PER_GOAL


@dataclasses.dataclass(frozen=True, kw_only=True)
class ActorConfig:
    """A stateless actor: asks the learner for tasks, steps their envs, streams transitions."""

    run: str = setting("default", "run name (must match the learner's)")
    connect: tuple[str, ...] = setting(("tcp/127.0.0.1:7447",), "learner endpoints to connect to")
    slots: int = setting(1, "how many tasks this actor hosts")
    security: str = setting("", "JSON file with Zenoh credentials: user/password, TLS (mintrl.security)")
    metrics_port: int = setting(0, "Prometheus /metrics port (0: off)")
    metrics_addr: str = setting("127.0.0.1", "address /metrics binds to")
    chunk_size: int = setting(50, "env steps per transitions message")
    flush_seconds: float = setting(1.0, "send a partial chunk after this long")
    reask_seconds: float = setting(2.0, "ask for tasks again this often while slots are free")
    ident: str = setting("", "actor id (default: a random one)")
    max_steps_per_s: float = setting(0.0, "cap on env steps per second per task (0: none)")
    goals_per_rollout: int = setting(GOALS_PER_ROLLOUT, "goal-conditioned runs: buckets stepped "
                                     "at once, each on paths_per_goal envs (paper: 9)")
    paths_per_goal: int = setting(PATHS_PER_GOAL, "goal-conditioned runs: envs per bucket (paper: 3)")

    def __post_init__(self) -> None:
        require(self.slots >= 1, f"slots must be >= 1, got {self.slots}")
        require(1 <= self.chunk_size <= 10_000, f"chunk_size must be in [1, 10000]: {self.chunk_size}")
        require(0 < self.flush_seconds < math.inf,
                f"flush_seconds must be > 0 and finite, got {self.flush_seconds}")
        require(0 < self.reask_seconds < math.inf,
                f"reask_seconds must be > 0 and finite, got {self.reask_seconds}")
        require(self.max_steps_per_s >= 0,
                f"max_steps_per_s must be >= 0 (0: no cap), got {self.max_steps_per_s}")
        require(bool(self.connect), "connect needs at least one endpoint")
        require(self.goals_per_rollout >= 1 and self.paths_per_goal >= 1,
                "goals_per_rollout and paths_per_goal must be >= 1")
