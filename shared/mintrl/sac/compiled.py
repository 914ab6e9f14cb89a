"""``torch.compile`` of the update's two phases, with a clean fallback to eager.

The SAC update has two differentiated phases: the critic loss (eq. 5-6) and the actor plus
temperature losses (eq. 7, 18). Each :class:`Phase` runs its loss function and the backward pass
of its first output; compiled, the forward and backward of a phase become one generated graph
(element-wise work fused around the matrix products). The policy noise is drawn outside (eager),
so compiled and eager updates see the same random numbers.

On a CPU, inductor's fused element-wise kernels make the Mint MT10 update 1.15-1.2x faster
than eager (1.5x for small networks; BENCHMARKS.md), but compiling costs seconds to a minute on a
small machine and needs a C++ compiler, so ``auto`` compiles there only for full-size networks
(``hidden >= CPU_AUTO_MIN_HIDDEN``: the paper's sizes are 150-400) when a compiler is found;
short runs of small debugging networks start at once.

Compilation happens at the first call, and again whenever a guard fails (a new torch thread
count, set by :class:`~mintrl.sac.threads.ThreadTuner`); the wall time of every call that
compiled is summed in ``compile_seconds`` (``compiles`` counts them). If it fails (no
compiler, an unsupported op, a backend bug, Dynamo's recompile limit reached), the phase logs
one warning, keeps the error, and runs eagerly from then on: the update never fails because of
``torch.compile``, and ``compiled`` never claims a compiled update that Dynamo quietly runs
eagerly. A phase has no side effect before its backward pass completes, so the retry is exact.

``mode`` is torch.compile's own (``SACConfig.compile_mode``). Under ``reduce-overhead`` on CUDA
each phase's forward and backward replay as CUDA graphs, so the host issues a handful of launches
per update instead of one per kernel (the optimisers and the Polyak average stay eager: fused
and foreach kernels, a few launches each); :meth:`Phases.step_begins` marks each update's start
for torch's graph trees. Not yet measured on a GPU (bench/gpu.sh runs it); a CPU compiles it as
``default``.
"""

from __future__ import annotations

import contextlib
import logging
import os
import shutil
import time
from collections.abc import Callable
from typing import Any

import torch

from mintrl.sac.config import COMPILE_MODES, CPU_AUTO_MIN_HIDDEN, TORCH_COMPILE_MODES

log = logging.getLogger("mintrl.sac.compiled")

MODES = COMPILE_MODES
CUDAGRAPH_MODES = ("reduce-overhead", "max-autotune")  # torch.compile modes with CUDA graphs


def has_cpp_compiler() -> bool:
    """Whether inductor finds a C++ compiler (``CXX``, ``g++``, ...) for its CPU kernels."""
    try:
        from torch._inductor.cpp_builder import get_cpp_compiler

        get_cpp_compiler()
    except Exception:  # noqa: BLE001 - any failure means: no usable compiler
        return False
    return True


def has_c_compiler() -> bool:
    """Whether a C compiler is on PATH (``CC``, ``cc``, ``gcc``, ``clang``): Triton builds its
    CUDA kernel launchers with one, so slim images without it cannot compile for CUDA either."""
    names = [os.environ.get("CC", ""), "cc", "gcc", "clang"]
    return any(n and shutil.which(n) for n in names)


def wanted(mode: str, device: torch.device, hidden: int = 0) -> bool:
    """``on``: always; ``off``: never; ``auto``: on CUDA when a C compiler is found, and on a
    CPU for networks of width ``hidden >= CPU_AUTO_MIN_HIDDEN`` when a C++ compiler is."""
    if mode not in MODES:
        raise ValueError(f"compile mode {mode!r} not in {MODES}")
    if mode != "auto":
        return mode == "on"
    if device.type == "cuda":
        return has_c_compiler()
    return device.type == "cpu" and hidden >= CPU_AUTO_MIN_HIDDEN and has_cpp_compiler()


def cudagraph_skips() -> int:
    """Graphs inductor compiled in this process without the CUDA graphs their mode asked for
    (always on a CPU; on CUDA a CPU tensor or a mutated input in the graph: ``TORCH_LOGS=
    +cudagraphs`` says why)."""
    from torch._dynamo.utils import counters

    return int(counters["inductor"]["cudagraph_skips"])


def _graphs() -> int:
    """Graphs Dynamo has compiled in this process (changes when a call compiles)."""
    from torch._dynamo.utils import counters

    return int(counters["stats"]["unique_graphs"])


# the flag's name in this torch (older ones: fail_on_cache_limit_hit; None: neither)
_FAIL_ON_LIMIT = next((k for k in ("fail_on_recompile_limit_hit", "fail_on_cache_limit_hit")
                       if hasattr(torch._dynamo.config, k)), None)


def _loud_recompile_limit() -> Any:
    """Past Dynamo's recompile limit (8 versions of one function per process, e.g. after many
    network shapes in one long-lived process) a call would run eagerly while the phase still
    said ``compiled``: make it an error instead, so the phase falls back and says so."""
    if _FAIL_ON_LIMIT is None:
        return contextlib.nullcontext()
    return torch._dynamo.config.patch(**{_FAIL_ON_LIMIT: True})


class Phase:
    """``run(backward, *args)``: ``out = fn(*args)``, then ``backward(out[0])``."""

    def __init__(self, name: str, fn: Callable[..., tuple[torch.Tensor, ...]], compile: bool,
                 mode: str = "default") -> None:
        if mode not in TORCH_COMPILE_MODES:
            raise ValueError(f"torch.compile mode {mode!r} not in {TORCH_COMPILE_MODES}")
        self.name = name
        self.eager = fn
        self.fn: Callable[..., tuple[torch.Tensor, ...]] = fn
        self.compiled = compile
        self.mode = mode
        self.compile_seconds = 0.0
        self.compiles = 0
        self.error = ""
        if compile:
            self.fn = torch.compile(fn, dynamic=False, mode=None if mode == "default" else mode)

    def run(self, backward: Callable[[torch.Tensor], None], *args: Any) -> tuple[torch.Tensor, ...]:
        if not self.compiled:
            out = self.eager(*args)
            backward(out[0])
            return out
        graphs = _graphs()
        t0 = time.perf_counter()
        try:
            with _loud_recompile_limit():
                out = self.fn(*args)
            backward(out[0])
        except Exception as e:  # any compiler failure: fall back, never fail the update
            self.error = f"{type(e).__name__}: {str(e)[:500]}"
            log.warning("torch.compile of the %s phase failed (%s); running it eagerly",
                        self.name, self.error)
            self.fn, self.compiled = self.eager, False
            out = self.eager(*args)
            backward(out[0])
        if _graphs() != graphs:  # this call traced and compiled (the first, or a recompile)
            self.compile_seconds += time.perf_counter() - t0
            self.compiles += 1
        return out


class Phases:
    """The critic and actor phases of one learner (eager, or compiled per :func:`wanted`)."""

    def __init__(self, critic: Callable[..., tuple[torch.Tensor, ...]],
                 actor: Callable[..., tuple[torch.Tensor, ...]], compile: bool,
                 mode: str = "default") -> None:
        self.critic = Phase("critic", critic, compile, mode)
        self.actor = Phase("actor", actor, compile, mode)

    @property
    def compiled(self) -> bool:
        return self.critic.compiled and self.actor.compiled

    @property
    def cudagraphs(self) -> bool:
        """Some phase still runs compiled in a mode that asks for CUDA graphs (one phase may
        have fallen back to eager while the other replays its graphs: steps are marked still)."""
        return any(p.compiled and p.mode in CUDAGRAPH_MODES for p in (self.critic, self.actor))

    def step_begins(self) -> None:
        """Called at the start of every update: under a CUDA-graph mode, tells torch's graph
        trees that the previous update's graph outputs (losses, gradients) are dead, so the
        next replays may reuse their memory instead of keeping it (a no-op otherwise)."""
        if self.cudagraphs:
            torch.compiler.cudagraph_mark_step_begin()

    @property
    def compile_seconds(self) -> float:
        return self.critic.compile_seconds + self.actor.compile_seconds

    @property
    def compiles(self) -> int:
        return self.critic.compiles + self.actor.compiles

    def errors(self) -> dict[str, str]:
        return {p.name: p.error for p in (self.critic, self.actor) if p.error}
