"""The forward math of every network kind, written once for numpy and torch.

This module imports no torch: the learner's ``torch.nn`` modules (``mintrl.nn.<kind>``) and the
actors' numpy policy (``mintrl.policy``) both call the functions here, so the two can never
disagree about what a network computes. Each function takes

- ``p``: the named parameter arrays of the network (see each kind's module for shapes),
- ``x``: a task-grouped input ``(U, B, in_dim)``: U groups of B rows, every row of group u
  belongs to task (or goal) u of ``cond``,
- ``cond``: which tasks the groups are; ``None`` means all ``num_tasks`` tasks in order (the
  learner's fast path: no parameter is gathered at all), otherwise an int array ``(U,)`` of task
  ids, or for goal-conditioned kinds a float array ``(U, goal_dim)`` of goals,

and returns ``(U, B, out_dim)``. Per-task parameters are applied with batched matrix products
over the task axis; nothing is gathered per sample and nothing loops over tasks. An optional
keyword ``ops`` supplies the four primitives (``linear``, ``task_affine``, ``relu``, ``tanh``;
default: numpy or torch, from the type of ``x``): the learner passes its own to run both SAC
critics as one stacked computation (:mod:`mintrl.sac.twin`) without restating any math here.

Layer arrangement, for ``depth`` = L hidden layers:
``a0 = T0_k(x)``, ``y_l = relu(W_l a_{l-1} + b_l)``, ``a_l = T_l,k(y_l)``,
``out = W_out a_L + b_out``, where ``T`` is the kind's task transform (Mint: ``M y + beta``, paper
eq. 1-3; FiLM: ``gamma * y + beta``; superposition: a fixed rotation ``R y``).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any

import numpy as np

Array = Any  # numpy.ndarray or torch.Tensor
Params = Mapping[str, Array]


class _NumpyOps:
    """Numpy primitives. Shared layers run as one 2-d ``matmul`` over all rows (numpy's stacked
    matmul costs microseconds more per call, which matters to an actor stepping a few envs), and
    biases and ReLU are applied in place to the fresh product."""

    @staticmethod
    def linear(x: Array, w: Array, b: Array) -> Array:
        rows = x.reshape(-1, x.shape[-1])
        y = (rows @ w.T).reshape(*x.shape[:-1], w.shape[0])
        y += b
        return y

    @staticmethod
    def task_affine(x: Array, m: Array, c: Array | None) -> Array:
        y = x @ m.swapaxes(-1, -2)
        if c is not None:
            y += c[:, None, :]
        return y

    @staticmethod
    def goal_bias(cond: Array, g: Array) -> Array:
        return cond @ g.T

    @staticmethod
    def relu(x: Array) -> Array:
        return np.maximum(x, 0.0, out=x)

    @staticmethod
    def tanh(x: Array) -> Array:
        return np.tanh(x)


class _TorchOps:
    def __init__(self) -> None:
        import torch  # imported only when torch tensors are passed in
        import torch.nn.functional as F

        self._torch = torch
        self._F = F

    def linear(self, x: Array, w: Array, b: Array) -> Array:
        return self._F.linear(x, w, b)

    def task_affine(self, x: Array, m: Array, c: Array | None) -> Array:
        mt = m.transpose(-1, -2)
        if c is None:
            return self._torch.bmm(x, mt)
        return self._torch.baddbmm(c.unsqueeze(1), x, mt)

    def goal_bias(self, cond: Array, g: Array) -> Array:
        return self._F.linear(cond, g)

    def relu(self, x: Array) -> Array:
        return self._torch.relu(x)

    def tanh(self, x: Array) -> Array:
        return self._torch.tanh(x)


_NUMPY = _NumpyOps()
_TORCH: _TorchOps | None = None


def _ops(x: Array) -> Any:
    global _TORCH
    if isinstance(x, np.ndarray):
        return _NUMPY
    if _TORCH is None:
        _TORCH = _TorchOps()
    return _TORCH


def _sel(a: Array, cond: Array | None) -> Array:
    """Per-task parameters for the groups: all of them (no copy) or the listed task ids."""
    return a if cond is None else a[cond]


def _task_bias(y: Array, e: Array, cond: Array | None) -> Array:
    return y + _sel(e, cond)[:, None, :]


# ---------------------------------------------------------------------------------------------
# Kinds with a per-task transform before every shared linear layer.


def _interleaved(
    p: Params, x: Array, depth: int, ops: Any = None, *,
    transform: Callable[..., Array] | None = None,
    affine: Callable[..., tuple[Array, Array]] | None = None,
) -> Array:
    """The layer arrangement above, with the kind's task transform ``transform(ops, y, layer)``.
    Affine kinds give ``affine(ops, layer)`` instead: the transform at ``layer`` as its
    per-group ``(M, beta)``, applied as ``M y + beta``, so that ops with a ``fold_pays`` rule
    (the learner's) can compute a map folded into the shared layer after it
    (:func:`_folded_linear`) wherever that saves products."""
    ops = ops or _ops(x)
    if transform is None:
        def transform(ops: Any, y: Array, layer: int) -> Array:
            return ops.task_affine(y, *affine(ops, layer))  # type: ignore[misc]
    pays = getattr(ops, "fold_pays", None) if affine is not None else None
    rows = x.shape[-2]
    y = x
    for layer in range(depth + 1):
        nxt = str(layer + 1) if layer < depth else "out"
        w, b = p[f"W{nxt}"], p[f"b{nxt}"]
        if pays is not None and pays(rows, w.shape[-2]):
            z = _folded_linear(ops, y, w, b, *affine(ops, layer))  # type: ignore[misc]
        else:
            z = ops.linear(transform(ops, y, layer), w, b)
        y = ops.relu(z) if layer < depth else z
    return y


def _folded_linear(ops: Any, y: Array, w: Array, b: Array, m: Array, beta: Array) -> Array:
    """``W (M y + beta) + b`` as ``(W M) y + (W beta + b)``: the same function (float rounding
    aside), each group's map folded into the shared layer once (``out x d x d`` per group)
    instead of applied to every row (``d x d`` each). Whether that saves products depends on
    the rows per group against the layer's outputs (the ops' ``fold_pays``): the narrow output
    layers (1 per critic, 2 x action dims for the actor) always gain at the learner's 128 rows
    per task, the hidden layers where only the input's gradient is wanted (BENCHMARKS.md)."""
    return ops.task_affine(y, ops.fold(w, m), ops.linear(beta, w, b))


def mint(p: Params, x: Array, cond: Array | None, depth: int, ops: Any = None) -> Array:
    """Mint (paper eq. 1-3): ``a_l = M_l[k] y_l + beta_l[k]`` before every shared layer."""

    def affine(ops: Any, layer: int) -> tuple[Array, Array]:
        return _sel(p[f"M{layer}"], cond), _sel(p[f"beta{layer}"], cond)

    return _interleaved(p, x, depth, ops, affine=affine)


def film(p: Params, x: Array, cond: Array | None, depth: int, ops: Any = None) -> Array:
    """FiLM (Perez et al. 2018): ``a_l = gamma_l[k] * y_l + beta_l[k]``, same arrangement."""

    def transform(ops: Any, y: Array, layer: int) -> Array:
        g = _sel(p[f"gamma{layer}"], cond)[:, None, :]
        return y * g + _sel(p[f"beta{layer}"], cond)[:, None, :]

    return _interleaved(p, x, depth, ops, transform=transform)


def goal_film(p: Params, x: Array, cond: Array, depth: int, ops: Any = None) -> Array:
    """FiLM conditioned on the goal with FiLM's linear generator: ``a_l = gamma_l(g) * y_l +
    beta_l(g)``, ``gamma_l(g) = Wgamma_l g + bgamma_l``, ``beta_l(g) = Wbeta_l g + bbeta_l``
    (goal-conditioned pushing's FiLM baseline)."""

    def transform(ops: Any, y: Array, layer: int) -> Array:
        gamma = ops.linear(cond, p[f"Wgamma{layer}"], p[f"bgamma{layer}"])[:, None, :]
        return y * gamma + ops.linear(cond, p[f"Wbeta{layer}"], p[f"bbeta{layer}"])[:, None, :]

    return _interleaved(p, x, depth, ops, transform=transform)


def superposition(p: Params, x: Array, cond: Array | None, depth: int,
                  ops: Any = None) -> Array:
    """Superposition (Cheung et al. 2019): fixed random per-task rotations ``a_l = R_l[k] y_l``.

    The rotations are not learned; they are regenerated from a seed (:func:`rotations`).
    """

    def transform(ops: Any, y: Array, layer: int) -> Array:
        return ops.task_affine(y, _sel(p[f"R{layer}"], cond), None)

    return _interleaved(p, x, depth, ops, transform=transform)


def rotations(seed: int, layer: int, dim: int, tasks: Array) -> np.ndarray:
    """Random orthogonal matrices ``(len(tasks), dim, dim)``, one per (seed, layer, task).

    Each matrix depends only on (seed, layer, task), so an actor hosting 2 of 50 tasks builds only
    those 2. Haar-distributed: QR of a Gaussian matrix with the signs of R's diagonal fixed.
    """
    out = np.empty((len(tasks), dim, dim), dtype=np.float32)
    for i, task in enumerate(np.asarray(tasks).tolist()):
        rng = np.random.default_rng([seed, layer, int(task)])
        q, r = np.linalg.qr(rng.standard_normal((dim, dim)))
        out[i] = q * np.sign(np.diag(r))
    return out


# ---------------------------------------------------------------------------------------------
# Generated Mint: M and beta produced by small networks from the task one-hot or the goal.


def _generated(p: Params, ops: Any, h: Array, layer: int) -> tuple[Array, Array]:
    """``(M(h), beta(h))`` of ``layer``; ``h`` holds each group's generator input (U, ...)."""
    hm = ops.relu(ops.linear(h, p[f"gM{layer}_W1"], p[f"gM{layer}_b1"]))
    hb = ops.relu(ops.linear(h, p[f"gB{layer}_W1"], p[f"gB{layer}_b1"]))
    beta = ops.linear(hb, p[f"gB{layer}_W2"], p[f"gB{layer}_b2"])
    n = beta.shape[-1]
    return ops.linear(hm, p[f"gM{layer}_W2"], p[f"gM{layer}_b2"]).reshape(-1, n, n), beta


def _generated_interleaved(p: Params, x: Array, h: Array, depth: int, ops: Any) -> Array:
    """:func:`_interleaved` with each layer's ``a = M(h) y + beta(h)``."""

    def affine(ops: Any, layer: int) -> tuple[Array, Array]:
        return _generated(p, ops, h, layer)

    return _interleaved(p, x, depth, ops, affine=affine)


def goal_mint(p: Params, x: Array, cond: Array, depth: int, ops: Any = None) -> Array:
    """Goal-conditioned Mint (paper eq. 5): per layer two 2-layer ReLU nets give M(g), beta(g).

    ``cond`` is the goal of each group, ``(U, goal_dim)``.
    """
    return _generated_interleaved(p, x, cond, depth, ops)


def mint_hyper(p: Params, x: Array, cond: Array | None, depth: int, ops: Any = None) -> Array:
    """Task-generated Mint: the generators of :func:`goal_mint` fed the task one-hot.

    The task one-hot enters through a learned embedding ``emb`` (K, task_embed), shared by all
    layers' generators, so the per-task cost is a vector, not a matrix, per task.
    """
    return _generated_interleaved(p, x, _sel(p["emb"], cond), depth, ops)


# ---------------------------------------------------------------------------------------------
# Plain MLP variants.


def _mlp(
    p: Params, x: Array, cond: Array | None, depth: int, *, bias_layers: tuple[int, ...],
    ops: Any = None, goal: bool = False,
) -> Array:
    """Shared MLP; layers in ``bias_layers`` add a per-task bias ``e{l}[k]`` (a one-hot input),
    or with ``goal`` the goal's share ``G{l} g`` (the goal vector as input).

    ``W [y; onehot_k] = W_y y + W_z[:, k]``: concatenating a one-hot task to a layer's input is
    exactly a per-task bias, with the same parameter count, computed without the concatenation;
    concatenating a goal ``g`` is ``W_y y + G g`` with ``G = W_g`` (out, goal_dim), one bias per
    group (the groups are goal-grouped).
    """
    ops = ops or _ops(x)

    def biased(z: Array, name: str) -> Array:
        if goal:
            return z + ops.goal_bias(cond, p[f"G{name}"])[:, None, :]
        return _task_bias(z, p[f"e{name}"], cond)

    a = x
    for layer in range(1, depth + 1):
        z = ops.linear(a, p[f"W{layer}"], p[f"b{layer}"])
        if layer in bias_layers:
            z = biased(z, str(layer))
        a = ops.relu(z)
    out = ops.linear(a, p["Wout"], p["bout"])
    if depth + 1 in bias_layers:
        out = biased(out, "out")
    return out


def concat(p: Params, x: Array, cond: Array | None, depth: int, ops: Any = None) -> Array:
    """SAC with the one-hot task appended to the input (Meta-World's MT-SAC)."""
    return _mlp(p, x, cond, depth, bias_layers=(1,), ops=ops)


def concat_all(p: Params, x: Array, cond: Array | None, depth: int, ops: Any = None) -> Array:
    """SAC (concat all fc): the one-hot task appended to every layer's input, output included."""
    return _mlp(p, x, cond, depth, bias_layers=tuple(range(1, depth + 2)), ops=ops)


def goal_concat(p: Params, x: Array, cond: Array, depth: int, ops: Any = None) -> Array:
    """SAC with the goal appended to the input (goal-conditioned pushing's SAC baseline)."""
    return _mlp(p, x, cond, depth, bias_layers=(1,), ops=ops, goal=True)


def goal_concat_all(p: Params, x: Array, cond: Array, depth: int, ops: Any = None) -> Array:
    """SAC (concat all fc) conditioned on the goal: the goal appended to every layer's input,
    output included (the baseline paper section 6.2 finds comparable to Mint on pushing)."""
    return _mlp(p, x, cond, depth, bias_layers=tuple(range(1, depth + 2)), ops=ops, goal=True)


def multihead(p: Params, x: Array, cond: Array | None, depth: int, ops: Any = None) -> Array:
    """Shared trunk on the observation, one output head per task (``Wout`` is (K, out, hidden))."""
    ops = ops or _ops(x)
    a = x
    for layer in range(1, depth + 1):
        a = ops.relu(ops.linear(a, p[f"W{layer}"], p[f"b{layer}"]))
    return ops.task_affine(a, _sel(p["Wout"], cond), _sel(p["bout"], cond))


def independent(p: Params, x: Array, cond: Array | None, depth: int, ops: Any = None) -> Array:
    """A separate MLP per task, all computed together as batched matrix products."""
    ops = ops or _ops(x)
    a = x
    for layer in range(1, depth + 1):
        a = ops.relu(ops.task_affine(a, _sel(p[f"W{layer}"], cond), _sel(p[f"b{layer}"], cond)))
    return ops.task_affine(a, _sel(p["Wout"], cond), _sel(p["bout"], cond))


def gaussian_head(out: Array, log_std_min: float, log_std_max: float, ops: Any = None
                  ) -> tuple[Array, Array]:
    """Split an actor output ``[mean, s]`` into mean and log-std, ``s`` squashed by tanh into
    ``[log_std_min, log_std_max]`` (smooth bounds, as in SAC implementations for Meta-World).
    ``ops`` as for the networks (the learner passes its own: under ``torch.compile``, the
    lazily made default would change a global during tracing and force a recompile)."""
    ops = ops or _ops(out)
    act_dim = out.shape[-1] // 2
    mean, s = out[..., :act_dim], out[..., act_dim:]
    log_std = log_std_min + 0.5 * (log_std_max - log_std_min) * (ops.tanh(s) + 1.0)
    return mean, log_std


FORWARD: dict[str, Callable[..., Array]] = {
    "mint": mint,
    "film": film,
    "concat": concat,
    "concat_all": concat_all,
    "multihead": multihead,
    "superposition": superposition,
    "independent": independent,
    "mint_hyper": mint_hyper,
    "goal_mint": goal_mint,
    "goal_concat": goal_concat,
    "goal_concat_all": goal_concat_all,
    "goal_film": goal_film,
}
GOAL_KINDS = frozenset({"goal_mint", "goal_concat", "goal_concat_all", "goal_film"})
KINDS = tuple(FORWARD)
