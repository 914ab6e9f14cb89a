"""Multi-task SAC configuration (frozen) and the paper's presets (appendix B)."""

from __future__ import annotations

import dataclasses
import math

from mintrl.config import require, setting
from mintrl.nn.functional import KINDS
from mintrl.policy import LOG_STD_LIMIT, MAX_DEPTH, MAX_DIM

#: Appendix B: hidden units per layer for each domain.
PAPER_WIDTH = {"MT10": 160, "MT50": 150, "push": 200}
#: Appendix B: Mint uses 3 layers, every other method 6.
PAPER_DEPTH = {"mint": 3, "mint_hyper": 3, "goal_mint": 3}
OTHER_DEPTH = 6
PRESETS = ("paper", "matched", "same_depth")
COMPILE_MODES = ("auto", "on", "off")
CPU_AUTO_MIN_HIDDEN = 128  # compile=auto on a CPU: full-size networks only (mintrl.sac.compiled)
COMPILE_HELP = (f"torch.compile the update: on, off, auto (on CUDA, and on a CPU for hidden >= "
                f"{CPU_AUTO_MIN_HIDDEN}, when a C/C++ compiler is found)")
MATMUL_PRECISIONS = ("highest", "high", "medium")
LOSS_FIELDS = ("gamma", "tau", "actor_lr", "critic_lr", "alpha_lr", "target_entropy_scale",
               "log_std_min", "log_std_max", "grad_clip")
"""The hyperparameters that say what the update optimises (a resumed run keeps them)."""
#: torch.compile's own modes, for a compiled update (mintrl.sac.compiled)
TORCH_COMPILE_MODES = ("default", "reduce-overhead", "max-autotune", "max-autotune-no-cudagraphs")
COMPILE_MODE_HELP = ("torch.compile mode of a compiled update: default; reduce-overhead (on CUDA "
                     "each phase runs as CUDA graphs, so the host issues a few launches per "
                     "update; a CPU compiles it as default); max-autotune: also CUDA graphs, "
                     "and inductor times its own GEMM kernels against ATen's (compiles for "
                     "minutes; max-autotune-no-cudagraphs: the same without CUDA graphs, slower "
                     "than default on a CPU, BENCHMARKS.md)")


@dataclasses.dataclass(frozen=True, kw_only=True)
class SACConfig:
    """Multi-task soft actor-critic hyperparameters."""

    method: str = setting("mint", "network kind of actor and critics", choices=KINDS)
    hidden: int = setting(160, "hidden units per layer")
    depth: int = setting(3, "hidden layers")
    gen_hidden: int = setting(32, "hidden units of the M/beta generators (mint_hyper, goal_mint)")
    task_embed: int = setting(32, "task embedding size (mint_hyper)")
    gamma: float = setting(0.99, "discount")
    tau: float = setting(0.005, "target network Polyak rate")
    actor_lr: float = setting(3e-4, "actor Adam learning rate")
    critic_lr: float = setting(3e-4, "critic Adam learning rate")
    alpha_lr: float = setting(3e-4, "temperature Adam learning rate")
    init_alpha: float = setting(1.0, "initial temperature of every task")
    target_entropy_scale: float = setting(1.0, "target entropy = -scale * act_dim")
    batch_per_task: int = setting(128, "samples per task in every update")
    log_std_min: float = setting(-10.0, "lower bound of the actor's log-std")
    log_std_max: float = setting(2.0, "upper bound of the actor's log-std")
    grad_clip: float = setting(0.0, "clip gradient norm per optimiser (0: off)")
    seed: int = setting(0, "seed of network initialisation and update noise")
    compile: str = setting("auto", COMPILE_HELP, choices=COMPILE_MODES)
    compile_mode: str = setting("default", COMPILE_MODE_HELP, choices=TORCH_COMPILE_MODES)
    matmul_precision: str = setting(
        "highest", "float32 matmuls of the update: highest (exact), high or medium (TF32 on "
        "CUDA; medium: bf16 products, fp32 sums on CPUs with AMX: ~3x faster, less exact)",
        choices=MATMUL_PRECISIONS)

    def __post_init__(self) -> None:
        require(self.method in KINDS, f"unknown method {self.method!r}; known: {', '.join(KINDS)}")
        # the actors' numpy policy takes networks within these (mintrl.policy): a learner
        # outside them would train while every actor refused its params
        require(self.hidden >= 1, f"hidden must be >= 1, got {self.hidden}")
        require(self.method != "superposition" or self.hidden <= MAX_DIM,
                f"superposition's hidden must be <= {MAX_DIM} (its rotations), got {self.hidden}")
        require(1 <= self.depth <= MAX_DEPTH, f"depth must be in [1, {MAX_DEPTH}], got {self.depth}")
        require(0.0 <= self.gamma <= 1.0, f"gamma must be in [0, 1], got {self.gamma}")
        require(0.0 < self.tau <= 1.0, f"tau must be in (0, 1], got {self.tau}")
        require(self.batch_per_task >= 1, f"batch_per_task must be >= 1, got {self.batch_per_task}")
        for name in (*LOSS_FIELDS, "init_alpha"):
            require(math.isfinite(getattr(self, name)), f"{name} must be finite, got "
                    f"{getattr(self, name)}")
        require(self.init_alpha > 0, f"init_alpha must be > 0, got {self.init_alpha}")
        require(self.grad_clip >= 0, f"grad_clip must be >= 0 (0: off), got {self.grad_clip}")
        # the actors' policy refuses bounds beyond its limit: they would never act
        require(-LOG_STD_LIMIT <= self.log_std_min < self.log_std_max <= LOG_STD_LIMIT,
                f"log-std bounds must satisfy -{LOG_STD_LIMIT} <= log_std_min < log_std_max <= "
                f"{LOG_STD_LIMIT}, got [{self.log_std_min}, {self.log_std_max}]")
        require(self.compile in COMPILE_MODES, f"compile must be one of {COMPILE_MODES}")
        require(self.compile_mode in TORCH_COMPILE_MODES,
                f"compile_mode must be one of {TORCH_COMPILE_MODES}, got {self.compile_mode!r}")
        require(self.matmul_precision in MATMUL_PRECISIONS,
                f"matmul_precision must be one of {MATMUL_PRECISIONS}")
        for name in ("actor_lr", "critic_lr", "alpha_lr"):
            require(getattr(self, name) > 0, f"{name} must be > 0, got {getattr(self, name)}")
