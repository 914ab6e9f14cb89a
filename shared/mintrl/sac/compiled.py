"""``torch.compile`` of the update's two phases, with a clean fallback to eager.

The SAC update has two differentiated phases: the critic loss (eq. 5-6) and the actor plus
temperature losses (eq. 7, 18). Each :class:`Phase` runs its loss function and the backward pass
of its first output; compiled, the forward and backward of a phase become one generated graph
(element-wise work fused around the matrix products). The policy noise is drawn outside (eager),
so compiled and eager updates see the same random numbers.

Compilation happens at the first call and its wall time is kept (``compile_seconds``). If it
fails (no compiler, an unsupported op, a backend bug), the phase logs one warning, keeps the
error, and runs eagerly from then on: the update never fails because of ``torch.compile``. A
phase has no side effect before its backward pass completes, so the retry is exact.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from typing import Any

import torch

from mintrl.sac.config import COMPILE_MODES

log = logging.getLogger("mintrl.sac.compiled")

MODES = COMPILE_MODES


def wanted(mode: str, device: torch.device) -> bool:
    """``on``: always; ``auto``: on CUDA (where fusing pays most); ``off``: never."""
    if mode not in MODES:
        raise ValueError(f"compile mode {mode!r} not in {MODES}")
    return mode == "on" or (mode == "auto" and device.type == "cuda")


class Phase:
    """``run(backward, *args)``: ``out = fn(*args)``, then ``backward(out[0])``."""

    def __init__(self, name: str, fn: Callable[..., tuple[torch.Tensor, ...]], compile: bool
                 ) -> None:
        self.name = name
        self.eager = fn
        self.fn: Callable[..., tuple[torch.Tensor, ...]] = fn
        self.compiled = compile
        self.compile_seconds = 0.0
        self.error = ""
        self._first = compile
        if compile:
            self.fn = torch.compile(fn, dynamic=False)

    def run(self, backward: Callable[[torch.Tensor], None], *args: Any) -> tuple[torch.Tensor, ...]:
        if not self.compiled:
            out = self.eager(*args)
            backward(out[0])
            return out
        t0 = time.perf_counter()
        try:
            out = self.fn(*args)
            backward(out[0])
        except Exception as e:  # any compiler failure: fall back, never fail the update
            self.error = f"{type(e).__name__}: {str(e)[:500]}"
            log.warning("torch.compile of the %s phase failed (%s); running it eagerly",
                        self.name, self.error)
            self.fn, self.compiled = self.eager, False
            out = self.eager(*args)
            backward(out[0])
        if self._first:
            self._first = False
            self.compile_seconds = time.perf_counter() - t0
        return out


class Phases:
    """The critic and actor phases of one learner (eager, or compiled per :func:`wanted`)."""

    def __init__(self, critic: Callable[..., tuple[torch.Tensor, ...]],
                 actor: Callable[..., tuple[torch.Tensor, ...]], compile: bool) -> None:
        self.critic = Phase("critic", critic, compile)
        self.actor = Phase("actor", actor, compile)

    @property
    def compiled(self) -> bool:
        return self.critic.compiled and self.actor.compiled

    @property
    def compile_seconds(self) -> float:
        return self.critic.compile_seconds + self.actor.compile_seconds

    def errors(self) -> dict[str, str]:
        return {p.name: p.error for p in (self.critic, self.actor) if p.error}
