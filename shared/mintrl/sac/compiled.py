"""``torch.compile`` of the update's two phases, with a clean fallback to eager.

The SAC update has two differentiated phases: the critic loss (eq. 5-6) and the actor plus
temperature losses (eq. 7, 18). A :class:`Phase` runs its loss function and returns the
gradients of its first output with respect to the parameters it is given (the optimiser's);
nothing is written to ``param.grad``. Eagerly that is ``torch.autograd.grad``. Compiled, the
loss and its gradient are one function of the parameters (``torch.func.grad_and_value`` over
``torch.func.functional_call``), traced whole (``fullgraph``) into one generated graph: the
forward and backward products with every element-wise op fused around them, and no autograd
engine, saved-tensor bookkeeping or backward node left to run on the host. The policy noise is
drawn outside (eager), so compiled and eager updates see the same random numbers.

On a CPU, the generated graphs make the Mint MT10 update about 1.2x faster than eager (1.5x
for small networks; BENCHMARKS.md), but compiling costs seconds to a minute on a
small machine and needs a C++ compiler, so ``auto`` compiles there only for full-size networks
(``hidden >= CPU_AUTO_MIN_HIDDEN``: the paper's sizes are 150-400) when a compiler is found;
short runs of small debugging networks start at once. (``torch.func`` run eagerly is slower
than autograd, so the eager phase keeps autograd.)

Compilation happens at the first call, and again whenever a guard fails (a new torch thread
count, set by :class:`~mintrl.sac.threads.ThreadTuner`); the wall time of every call that
compiled is summed in ``compile_seconds`` (``compiles`` counts them). If it fails (no
compiler, an unsupported op, a graph break, a backend bug, Dynamo's recompile limit reached),
the phase logs one warning, keeps the error, and runs eagerly from then on: the update never
fails because of ``torch.compile``, and ``compiled`` never claims a compiled update that Dynamo
quietly runs eagerly. A phase has no side effect (it only returns gradients), so the retry is
exact.

``mode`` is torch.compile's own (``SACConfig.compile_mode``). Under ``reduce-overhead`` on CUDA
each phase replays as a CUDA graph, so the host issues a handful of launches per update instead
of one per kernel (the optimisers and the Polyak average stay eager: fused and foreach kernels,
a few launches each); :meth:`Phases.step_begins` marks each update's start for torch's graph
trees. Not yet measured on a GPU (bench/gpu.sh runs it); a CPU compiles it as ``default``.
"""

from __future__ import annotations

import contextlib
import functools
import logging
import os
import shutil
import time
import types
from collections.abc import Callable
from typing import Any

import torch
from torch import nn

from mintrl.sac.config import COMPILE_MODES, CPU_AUTO_MIN_HIDDEN, TORCH_COMPILE_MODES
from mintrl.sac.optim import like_params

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


@functools.cache
def _loud_recompile_limit() -> Any:
    """Past Dynamo's recompile limit (8 versions of one function per process, e.g. after many
    network shapes in one long-lived process) a call would run eagerly while the phase still
    said ``compiled``: make it an error instead, so the phase falls back and says so. (One
    context manager, built once: torch's ``patch`` builds a class per call, ~20 us; it keeps
    its saved values per context, so reusing it is safe.)"""
    if _FAIL_ON_LIMIT is None:
        return contextlib.nullcontext()
    return torch._dynamo.config.patch(**{_FAIL_ON_LIMIT: True})


class _Bound(nn.Module):
    """The networks a phase reads, as a module whose call is ``fn(networks, *args)``: what
    ``torch.func.functional_call`` evaluates with substituted parameters."""

    def __init__(self, nets: nn.Module) -> None:
        super().__init__()
        self.nets = nets

    def forward(self, fn: Callable[..., tuple[torch.Tensor, ...]], *args: Any
                ) -> tuple[torch.Tensor, ...]:
        return fn(self.nets, *args)


def _grads_and_outputs(fn: Callable[..., tuple[torch.Tensor, ...]], name: str
                       ) -> Callable[..., tuple[list[torch.Tensor], tuple[torch.Tensor, ...]]]:
    """``(bound, names, values, *args) -> (grads, fn(nets, *args))``: the gradients of the first
    output with respect to the parameters ``names`` (of ``bound``), evaluated at ``values``.

    Each call returns a function with a code object of its own, named ``<name>_phase``: Dynamo
    keeps compiled versions, and counts them against its recompile limit, per code object, so
    phases (and learners in one process) do not share that budget, and its logs name the
    phase."""

    def run(bound: _Bound, names: tuple[str, ...], values: list[torch.Tensor], *args: Any
            ) -> tuple[list[torch.Tensor], tuple[torch.Tensor, ...]]:
        def loss(vs: list[torch.Tensor]) -> tuple[torch.Tensor, tuple[torch.Tensor, ...]]:
            # tie_weights=False: no scan of every parameter for ties (the networks have none;
            # q1/q2 are views, not the same Parameter), which would read, and make Dynamo
            # guard on, every tensor of the networks at each call: half the guards
            out = torch.func.functional_call(bound, dict(zip(names, vs, strict=True)),
                                             (fn, *args), tie_weights=False)
            return out[0], out

        grads, (_, out) = torch.func.grad_and_value(loss, has_aux=True)(values)
        return like_params(grads, values), out

    names = {"co_name": f"{name}_phase"}
    if hasattr(run.__code__, "co_qualname"):  # Python 3.11+
        names["co_qualname"] = names["co_name"]
    code = run.__code__.replace(**names)
    return types.FunctionType(code, run.__globals__, code.co_name, None, run.__closure__)


class Phase:
    """``run(params, nets, *args) -> (grads, out)``: ``out = fn(nets, *args)``, and the gradients
    of ``out[0]`` with respect to ``params`` (parameters of ``nets``), in that order."""

    def __init__(self, name: str, fn: Callable[..., tuple[torch.Tensor, ...]], compile: bool,
                 mode: str = "default") -> None:
        if mode not in TORCH_COMPILE_MODES:
            raise ValueError(f"torch.compile mode {mode!r} not in {TORCH_COMPILE_MODES}")
        self.name = name
        self.eager = fn
        self.compiled = compile
        self.mode = mode
        self.compile_seconds = 0.0
        self.compiles = 0
        self.error = ""
        self._bound: tuple[nn.Module, _Bound, dict[int, tuple[str, torch.Tensor]]] | None = None
        self.fn: Callable[..., tuple[list[torch.Tensor], tuple[torch.Tensor, ...]]] | None = None
        if compile:
            self.fn = torch.compile(_grads_and_outputs(fn, name), dynamic=False, fullgraph=True,
                                    mode=None if mode == "default" else mode)

    def run(self, params: list[torch.Tensor], nets: nn.Module, *args: Any
            ) -> tuple[list[torch.Tensor], tuple[torch.Tensor, ...]]:
        if not self.compiled:
            return self._run_eager(params, nets, *args)
        bound, names = self._names(nets, params)
        graphs = _graphs()
        t0 = time.perf_counter()
        try:
            with _loud_recompile_limit():
                result = self.fn(bound, names, [p.detach() for p in params],  # type: ignore[misc]
                                 *args)
        except Exception as e:  # any compiler failure: fall back, never fail the update
            self.error = f"{type(e).__name__}: {str(e)[:500]}"
            log.warning("torch.compile of the %s phase failed (%s); running it eagerly",
                        self.name, self.error)
            self.compiled = False
            return self._run_eager(params, nets, *args)
        if _graphs() != graphs:  # this call traced and compiled (the first, or a recompile)
            self.compile_seconds += time.perf_counter() - t0
            self.compiles += 1
        return result

    def _run_eager(self, params: list[torch.Tensor], nets: nn.Module, *args: Any
                   ) -> tuple[list[torch.Tensor], tuple[torch.Tensor, ...]]:
        # every parameter given must reach the loss (autograd raises otherwise; torch.func
        # would return zeros): each network kind's parameters all do, task subsets included
        out = self.eager(nets, *args)
        return like_params(torch.autograd.grad(out[0], params), params), out

    def _names(self, nets: nn.Module, params: list[torch.Tensor]
               ) -> tuple[_Bound, tuple[str, ...]]:
        """The module the compiled function substitutes into (one per networks object, so
        Dynamo's guards see the same one every call) and the names of ``params`` in it. The map
        holds the parameters themselves, so an id in it is never a recycled one; it is built
        again for new networks or a replaced parameter tensor."""
        for rebuild in (False, True):
            if rebuild or self._bound is None or self._bound[0] is not nets:
                bound = _Bound(nets)
                self._bound = (nets, bound, {id(p): (n, p) for n, p in bound.named_parameters()})
            _, bound, by_id = self._bound
            found = [by_id.get(id(p), ("", None)) for p in params]
            missing = [i for i, (p, (_, q)) in enumerate(zip(params, found, strict=True)) if q is not p]
            if not missing:
                return bound, tuple(n for n, _ in found)
        raise ValueError(f"parameters {missing} of the {self.name} phase are not the networks'")


class Phases:
    """The critic and actor phases of one learner (eager, or compiled per :func:`wanted`)."""

    def __init__(self, critic: Callable[..., tuple[torch.Tensor, ...]],
                 actor: Callable[..., tuple[torch.Tensor, ...]], compile: bool,
                 mode: str = "default") -> None:
        self.critic = Phase("critic", critic, compile, mode)
        self.actor = Phase("actor", actor, compile, mode)
        self.logged: tuple[bool, int] = (False, 0)  # (compiled, compiles) as last logged

    def log_change(self, device: torch.device) -> None:
        """Called after each update: log whether it runs compiled and what compiling took so far
        when that changed (a new thread count compiles again; a failure falls back to eager)."""
        seen = (self.compiled, self.compiles)
        if seen == self.logged:
            return
        self.logged = seen
        if self.compiled:
            log.info("update compiled (torch.compile, mode %s): %d compiles, %.1f s in all",
                     self.critic.mode, self.compiles, self.compile_seconds)
            if self.cudagraphs and device.type == "cuda" and (skips := cudagraph_skips()):
                log.warning("%d of the update's graphs run without CUDA graphs "
                            "(TORCH_LOGS=+cudagraphs says why)", skips)
        elif self.errors():
            log.warning("update runs eagerly: torch.compile failed (%s)", self.errors())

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
