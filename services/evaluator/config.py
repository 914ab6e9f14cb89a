"""Evaluator settings (frozen); the CLI of ``python -m services.evaluator`` is generated from them."""

from __future__ import annotations

import dataclasses

from mintrl.config import check_endpoints, check_port, require, setting


@dataclasses.dataclass(frozen=True, kw_only=True)
class EvaluatorConfig:
    """Meta-World evaluation of published params; eval reports and parameter snapshots."""

    run: str = setting("default", "run name (must match the learner's)")
    connect: tuple[str, ...] = setting(("tcp/127.0.0.1:7447",), "learner endpoints to connect to")
    security: str = setting("", "JSON file with Zenoh credentials: user/password, TLS (mintrl.security)")
    metrics_port: int = setting(0, "Prometheus /metrics port (0: off)")
    metrics_addr: str = setting("127.0.0.1", "address /metrics binds to")
    runs_dir: str = setting("runs", "directory holding runs/<run>/")
    eval_period: int = setting(2_000, "evaluate params every this many learner updates")
    episodes: int = setting(50, "episodes per task (one per goal variation: 50 = Meta-World's)")
    max_steps: int = setting(500, "steps per evaluation episode at most (Meta-World: 500); "
                                      "never more than the run's max_path_length")
    keep_snapshots: int = setting(0, "snapshots kept on disk (0: all)")

    def __post_init__(self) -> None:
        require(self.eval_period >= 1, f"eval_period must be >= 1, got {self.eval_period}")
        require(self.keep_snapshots >= 0,
                f"keep_snapshots must be >= 0 (0: all), got {self.keep_snapshots}")
        require(1 <= self.episodes <= 50, f"episodes must be in [1, 50], got {self.episodes}")
        require(1 <= self.max_steps <= 500, f"max_steps must be in [1, 500], got {self.max_steps}")
        check_endpoints("connect", self.connect)
        check_port("metrics_port", self.metrics_port)
