"""The update's optimiser steps, from gradients it holds as tensors (not ``param.grad``).

The update's phases return their gradients (:mod:`mintrl.sac.compiled`), so each optimiser is
stepped with a list of tensors in the order of its parameters. The optimisers stay
``torch.optim.Adam`` objects: their state (moments, step counts) and ``state_dict`` are torch's,
so checkpoints are unchanged.

:func:`step` calls the fused Adam kernel directly, once the optimiser's state exists, instead of
``Adam.step``: the same kernel, called the same way as torch's ``_fused_adam`` does, without
the per-call Python of ``Optimizer.step`` (grouping by device, hooks, profiler records: about
0.1-0.2 ms per optimiser on this CPU, three optimisers per update; BENCHMARKS.md). Any other
optimiser, the first step (which creates the state), and a torch without that private kernel,
go through ``opt.step()``.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterable, Iterator, Sequence

import torch
from torch import nn

_FUSED_ADAM = getattr(torch, "_fused_adam_", None)
"""Torch's fused Adam kernel (a private op: looked up once, so a torch without it falls back)."""


def adam(params: Iterable[nn.Parameter], lr: float) -> torch.optim.Optimizer:
    """Adam as one fused kernel per step where torch has one for the device, else foreach."""
    params = list(params)
    try:
        return torch.optim.Adam(params, lr=lr, fused=True)
    except (RuntimeError, ValueError):
        return torch.optim.Adam(params, lr=lr, foreach=True)


def parameters(opt: torch.optim.Optimizer) -> list[torch.Tensor]:
    """The optimiser's parameters in its order (the order :func:`step` takes gradients in)."""
    return [p for g in opt.param_groups for p in g["params"]]


def like_params(grads: Sequence[torch.Tensor], params: Sequence[torch.Tensor]
                ) -> list[torch.Tensor]:
    """Each gradient in its parameter's memory layout. Gradients from ``torch.autograd.grad``
    and ``torch.func`` keep whatever strides their last product left (a transposed view, for
    the actor's per-task matrices); ``param.grad`` is always laid out as the parameter, and the
    fused CPU kernel reads every tensor of a parameter as that layout."""
    return [g if g.stride() == p.stride() else torch.empty_like(p).copy_(g)
            for g, p in zip(grads, params, strict=True)]


def clipped(grads: list[torch.Tensor], max_norm: float) -> list[torch.Tensor]:
    """``clip_grad_norm_``'s scaling, in place on the gradients themselves (0: no clipping)."""
    if max_norm > 0:
        total = torch.linalg.vector_norm(torch.stack([torch.linalg.vector_norm(g) for g in grads]))
        torch._foreach_mul_(grads, torch.clamp(max_norm / (total + 1e-6), max=1.0))
    return grads


@torch.no_grad()
def step(opt: torch.optim.Optimizer, grads: Sequence[torch.Tensor]) -> None:
    """One step of ``opt`` with ``grads`` (one per parameter, in :func:`parameters` order)."""
    params = parameters(opt)
    if len(grads) != len(params):
        raise ValueError(f"{len(grads)} gradients for {len(params)} parameters")
    state = [opt.state.get(p) for p in params]
    group = opt.param_groups[0]
    if (_FUSED_ADAM is not None and isinstance(opt, torch.optim.Adam) and len(opt.param_groups) == 1
            and group["fused"]
            and not (group["amsgrad"] or group["capturable"] or group["differentiable"]
                     or group.get("decoupled_weight_decay")) and all(state)):
        steps = [s["step"] for s in state]  # type: ignore[index]
        torch._foreach_add_(steps, 1)
        beta1, beta2 = group["betas"]
        _FUSED_ADAM(params, list(grads), [s["exp_avg"] for s in state],  # type: ignore[index]
                    [s["exp_avg_sq"] for s in state], [], steps,  # type: ignore[index]
                    lr=group["lr"], beta1=beta1, beta2=beta2,
                    weight_decay=group["weight_decay"], eps=group["eps"], amsgrad=False,
                    maximize=group["maximize"], grad_scale=None, found_inf=None)
        return
    for p, g in zip(params, grads, strict=True):
        p.grad = g
    opt.step()
    for p in params:
        p.grad = None


@contextlib.contextmanager
def only_rows(opt: torch.optim.Optimizer, rows: torch.Tensor | None) -> Iterator[None]:
    """An Adam step inside changes only ``rows`` of its one parameter ("lazy" Adam; ``rows``
    None: every row). A goal suite's update samples 9 of 200 buckets, whose temperatures are
    one parameter; the others get a zero gradient, on which Adam would still move them by their
    decaying momentum (about four times their last real step, spread over the next updates):
    their values and moments are put back as they were. And each row is bias-corrected by its
    own count of steps (``state["row_step"]``), not the parameter's: a bucket sampled in 1 of 22
    updates has moments of that many steps, and the shared count's correction made its steps up
    to 3.8x the learning rate for thousands of updates (1x with its own count)."""
    if rows is None:
        yield
        return
    (param,) = parameters(opt)
    group = opt.param_groups[0]
    if group["weight_decay"] or group["maximize"] or group["amsgrad"]:
        raise ValueError("only_rows steps plain Adam only (no weight decay, maximize, amsgrad)")
    keep = torch.ones(param.shape[0], dtype=torch.bool, device=param.device).index_fill_(
        0, rows, False)  # a mask: a row listed twice is stepped once
    state = opt.state.get(param, {})  # none before the first step: its moments start at 0
    before = param.detach().clone()
    saved = [(t, t.detach().clone()) for t in (state.get("exp_avg"), state.get("exp_avg_sq"))
             if t is not None]
    yield
    state = opt.state[param]
    shape = (-1, *([1] * (param.dim() - 1)))
    with torch.no_grad():
        for t, old in saved:
            t.copy_(torch.where(keep.reshape(shape), old, t))
        counts = state.get("row_step")
        if counts is None:  # the first step (0 before it), or a checkpoint from before the
            prior = float(state["step"]) - 1  # counts: the parameter's, as it was stepped then
            counts = state["row_step"] = torch.full(param.shape[:1], prior,
                                                    dtype=torch.float32, device=param.device)
        counts.add_((~keep).to(counts.dtype))
        n = counts.reshape(shape)
        beta1, beta2 = group["betas"]
        correction1, correction2 = 1 - beta1 ** n, 1 - beta2 ** n  # 0 for a row never stepped
        step = (group["lr"] / correction1) * state["exp_avg"] / (
            state["exp_avg_sq"].sqrt() / correction2.sqrt() + group["eps"])
        param.copy_(torch.where(keep.reshape(shape), before, before - step))
