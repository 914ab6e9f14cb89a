"""Numpy inference of a published actor network: what actors and the evaluator run.

Imports no torch. A :class:`NumpyPolicy` is rebuilt from a params message (its ``net`` spec and
``tensors``) for the tasks a process hosts: per-task tensors are sliced to those tasks once, so
stepping U hosted envs costs one batched forward pass of U groups.

For the kinds whose per-task parts are fixed for a fixed task (every kind but the generated and
goal-conditioned ones), the policy also folds each task transform into the shared layer after it
once, at construction (:func:`fold_layers`): ``W (M y + beta) + b = (W M) y + (W beta + b)``. The
forward pass is then ``depth + 1`` affine layers instead of ``2 * depth + 2`` products, half the
weights in cache, and for one hosted task plain 2-d products: what an actor stepping one env pays
per step. The result equals :mod:`mintrl.nn.functional`'s forward up to float32 rounding
(tests/test_policy.py checks every kind against the torch actor).
"""

from __future__ import annotations

import math
import threading
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from mintrl.nn import functional
from mintrl.wire.base import MAX_DIM, MAX_TASKS, _short

MAX_DEPTH = 64
"""Hidden layers a published actor network may have."""
LOG_STD_LIMIT = 20.0
"""Bound on the magnitude of a published network's log-std bounds (``exp(20)`` ~ 5e8)."""
MAX_ROTATION_BYTES = 2 * 1024**3
"""Superposition's fixed rotations a policy may build for its hosted tasks (MT50 at the
parameter-matched size: ~30 MB)."""


def rotation_bytes(obs_dim: int, hidden: int, depth: int, num_tasks: int) -> int:
    """Bytes of the fixed rotations a superposition policy builds for ``num_tasks`` tasks."""
    return 4 * num_tasks * sum(d * d for d in [obs_dim] + [hidden] * depth)


def _size(net: Mapping[str, Any], key: str, low: int, high: int) -> int:
    """``net[key]``, an integer in ``[low, high]``, or a :class:`PolicyError`."""
    v = net[key]
    if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or not low <= v <= high:
        raise PolicyError(f"net {key} {_short(v)} is not an integer in [{low}, {high}]")
    return int(v)


class PolicyError(ValueError):
    """The params message does not describe a usable actor network."""


class NumpyPolicy:
    """Squashed-Gaussian SAC actor: ``tanh(mean)`` deterministic, ``tanh(mean + std * eps)`` sampled."""

    def __init__(self, net: Mapping[str, Any], tensors: Mapping[str, np.ndarray],
                 tasks: Sequence[int] | None = None) -> None:
        kind = net.get("kind")
        if type(kind) is not str or kind not in functional.FORWARD:  # str() of any value may raise
            raise PolicyError(f"unknown network kind {kind!r}" if type(kind) is str else
                              f"network kind of type {type(kind).__name__}, not a kind name")
        self.kind = kind
        self._net, self._tensors = net, tensors
        self._forward = functional.FORWARD[self.kind]
        self.goal_conditioned = self.kind in functional.GOAL_KINDS
        try:
            self.depth = _size(net, "depth", 1, MAX_DEPTH)
            self.act_dim = _size(net, "act_dim", 1, MAX_DIM)
            self.obs_dim = _size(net, "in_dim", 1, MAX_DIM)
            self.goal_dim = _size(net, "goal_dim", 1, MAX_DIM) if self.goal_conditioned else 0
            num_tasks = _size(net, "num_tasks", 1, MAX_TASKS)
            self.log_std_min = float(net["log_std_min"])
            self.log_std_max = float(net["log_std_max"])
            if not -LOG_STD_LIMIT <= self.log_std_min < self.log_std_max <= LOG_STD_LIMIT:
                raise PolicyError(f"log-std bounds [{self.log_std_min}, {self.log_std_max}] not "
                                  f"an interval inside [-{LOG_STD_LIMIT}, {LOG_STD_LIMIT}]")
            self.tasks = (np.arange(num_tasks) if tasks is None
                          else np.asarray(tasks, dtype=np.int64))
            if self.tasks.size and (self.tasks.min() < 0 or self.tasks.max() >= num_tasks):
                raise PolicyError(f"tasks {self.tasks.tolist()} out of range [0, {num_tasks})")
            self._p = self._select(net, tensors)
            self._layers = fold_layers(self.kind, self._p, self.depth, len(self.tasks))
            self._row = (None if self._layers is None or len(self.tasks) != 1 else
                         _OneRow(self._layers, self.act_dim, self.log_std_min, self.log_std_max))
            self._check()
        except PolicyError:
            raise
        except (ValueError, IndexError, KeyError, TypeError, OverflowError, RecursionError,
                MemoryError) as e:
            raise PolicyError(f"the network does not run: {type(e).__name__}: {e}") from e

    def _check(self) -> None:
        """Deterministic and sampled actions on zero and on unit inputs, so that a tensor of
        the wrong shape, or weights whose outputs overflow, are a :class:`PolicyError` at
        construction (params unusable) and not an exception in an actor's env loop (the
        generated and goal kinds compute nothing before it). What passes can still fail on
        some other input: the actor's loop checks each step's actions' shape, and its env
        refuses a non-finite one before it steps."""
        u = 1 if self.goal_conditioned else max(len(self.tasks), 1)  # goal kinds: any rows
        rng = np.random.default_rng(0)
        with np.errstate(over="ignore", invalid="ignore"):  # what overflows is reported below
            self._check_on(u, rng)

    def _check_on(self, u: int, rng: np.random.Generator) -> None:
        for value in (0.0, 1.0):
            obs = np.full((u, self.obs_dim), value, np.float32)
            goal = np.full((u, self.goal_dim), value, np.float32) if self.goal_conditioned else None
            mean, log_std = self.forward(obs, goal)
            if mean.shape != (u, self.act_dim) or log_std.shape != (u, self.act_dim):
                raise PolicyError(f"the network outputs {mean.shape}, not ({u}, {self.act_dim})")
            if not (np.isfinite(mean).all() and np.isfinite(log_std).all()):
                raise PolicyError(f"the network's output on inputs of {value} is not finite")
            for r in (None, rng):
                self.check_actions(self.act(obs, r, goal), u)
                if self._row is not None:
                    self.check_actions(self._row.act(obs[:1], r), 1)

    def check_actions(self, actions: np.ndarray, rows: int) -> None:
        """``actions`` are ``rows`` finite actions in [-1, 1], or a :class:`PolicyError`."""
        a = np.asarray(actions)
        if a.shape != (rows, self.act_dim):
            raise PolicyError(f"actions of shape {a.shape}, not ({rows}, {self.act_dim})")
        if not (np.isfinite(a).all() and (np.abs(a) <= 1.0).all()):
            raise PolicyError(f"actions not finite and in [-1, 1]: {a.tolist()}")

    def subset(self, tasks: Sequence[int]) -> NumpyPolicy:
        """The same network restricted to ``tasks`` (ids of the full task set)."""
        return NumpyPolicy(self._net, self._tensors, tasks=tasks)

    def act_one(self, obs: np.ndarray, goal: np.ndarray | None = None) -> np.ndarray:
        """Deterministic action for a single observation of a single-task policy."""
        g = None if goal is None else np.asarray(goal)[None]
        return self.act(np.asarray(obs)[None], goal=g)[0]

    def _select(self, net: Mapping[str, Any], tensors: Mapping[str, np.ndarray]
                ) -> dict[str, np.ndarray]:
        per_task = set(net.get("per_task", ()))
        p: dict[str, np.ndarray] = {}
        num_tasks = int(net["num_tasks"])
        for name, arr in tensors.items():
            a = np.asarray(arr, dtype=np.float32)
            if name in per_task and not self.goal_conditioned:
                if a.ndim == 0 or a.shape[0] != num_tasks:
                    raise PolicyError(f"{name}: shape {a.shape}, not one row per task of "
                                      f"{num_tasks}")
                a = a[self.tasks]
            p[name] = a
        if self.kind == "superposition":  # the rotations are built here: sized by the weights
            hidden = _size(net, "hidden", 1, MAX_DIM)
            if p["W1"].shape[0] != hidden:
                raise PolicyError(f"W1: shape {p['W1'].shape}, not {hidden} outputs (hidden)")
            size = rotation_bytes(self.obs_dim, hidden, self.depth, len(self.tasks))
            if size > MAX_ROTATION_BYTES:  # a message's few numbers can ask for terabytes
                raise PolicyError(f"superposition rotations of {size} bytes for "
                                  f"{len(self.tasks)} tasks > {MAX_ROTATION_BYTES}")
            for layer, dim in enumerate([self.obs_dim] + [hidden] * self.depth):
                p[f"R{layer}"] = functional.rotations(int(net["seed"]), layer, dim, self.tasks)
        return p

    def forward(self, obs: np.ndarray, goal: np.ndarray | None = None) -> tuple[np.ndarray, ...]:
        """``obs``: (U, obs_dim), row u for hosted task u (or (U, B, obs_dim)). Returns
        (mean, log_std), each (U, act_dim) (or (U, B, act_dim))."""
        x = np.asarray(obs, dtype=np.float32)
        squeeze = x.ndim == 2
        xg = x[:, None, :] if squeeze else x
        if xg.ndim != 3 or xg.shape[2] != self.obs_dim:
            raise ValueError(f"obs must be (U, {self.obs_dim}), got {x.shape}")
        if self.goal_conditioned:
            if goal is None:
                raise ValueError("a goal-conditioned policy needs goal (U, goal_dim)")
            cond: np.ndarray | None = np.asarray(goal, dtype=np.float32)
        else:
            if xg.shape[0] != len(self.tasks):
                raise ValueError(f"expected one group per hosted task ({len(self.tasks)}), "
                                 f"got {xg.shape[0]}")
            cond = None
        out = (self._forward(self._p, xg, cond, self.depth) if self._layers is None
               else _apply_layers(self._layers, xg))
        mean, log_std = functional.gaussian_head(out, self.log_std_min, self.log_std_max)
        return (mean[:, 0], log_std[:, 0]) if squeeze else (mean, log_std)

    def act(self, obs: np.ndarray, rng: np.random.Generator | NoiseBlocks | None = None,
            goal: np.ndarray | None = None) -> np.ndarray:
        """Deterministic action ``tanh(mean)`` when ``rng`` is None, else a sample (``rng``: a
        generator, or :class:`NoiseBlocks` of one, what an actor passes)."""
        if self._row is not None and np.shape(obs) == (1, self.obs_dim):
            return self._row.act(obs, rng)  # one hosted task, one env: an actor's every step
        mean, log_std = self.forward(obs, goal)
        if rng is None:
            return np.tanh(mean)
        eps = rng.standard_normal(mean.shape).astype(np.float32)
        return np.tanh(mean + np.exp(log_std) * eps)


class NoiseBlocks:
    """The standard normal draws of ``rng``, taken a block at a time: one ``standard_normal``
    call per ``block`` numbers instead of one per action. Right after an env step a numpy call's
    code is cold: the per-step draw made an actor's one-row call ~5 us slower in the loop (of
    ~70 us; an env step is ~700 us; BENCHMARKS.md, "Session 16"). The numbers are the
    generator's own, in order: ``take(2)`` then ``take(3)`` are ``rng.standard_normal(5)``'s
    five. For one thread (an actor's env loop), like the generator itself."""

    def __init__(self, rng: np.random.Generator, block: int = 4096) -> None:
        self.rng, self.block = rng, block
        self._buf: list[float] = []
        self._i = 0

    def take(self, n: int) -> list[float]:
        i = self._i
        if i + n > len(self._buf):
            self._buf = self._buf[i:] + self.rng.standard_normal(max(self.block, n)).tolist()
            i = 0
        self._i = i + n
        return self._buf[i:i + n]

    def standard_normal(self, size: int | tuple[int, ...]) -> np.ndarray:
        """As ``Generator.standard_normal(size)`` (float64), from the same stream."""
        shape = (size,) if isinstance(size, int) else tuple(size)
        return np.array(self.take(math.prod(shape)), np.float64).reshape(shape)


# ------------------------------------------------------------------------------ folded layers

Layer = tuple[np.ndarray, np.ndarray]
"""``(A, c)`` of one affine layer ``z = a @ A + c``: ``A`` (in, out) shared or (U, in, out) per
task group, ``c`` (out,) or (U, 1, out)."""


def _t(w: np.ndarray) -> np.ndarray:
    """``w`` transposed (last two axes), float64 and C-contiguous (BLAS products, not numpy's
    generic loop: 20-140 ms -> ~1 ms for the MT10 actor)."""
    return np.ascontiguousarray(np.swapaxes(w, -1, -2), dtype=np.float64)


def _transforms(kind: str, p: Mapping[str, np.ndarray], depth: int
                ) -> list[tuple[np.ndarray, np.ndarray | None]] | None:
    """Per layer 0..depth the task transform ``a = y @ P + q`` as (P (U, n, n), q (U, n) or None)."""
    if kind == "mint":
        return [(_t(p[f"M{layer}"]), p[f"beta{layer}"].astype(np.float64)) for layer in range(depth + 1)]
    if kind == "film":
        return [(p[f"gamma{layer}"].astype(np.float64)[:, :, None]
                 * np.eye(p[f"gamma{layer}"].shape[-1]), p[f"beta{layer}"].astype(np.float64))
                for layer in range(depth + 1)]
    if kind == "superposition":
        return [(_t(p[f"R{layer}"]), None) for layer in range(depth + 1)]
    return None


def _shared(p: Mapping[str, np.ndarray], layer: int, depth: int) -> tuple[np.ndarray, np.ndarray]:
    """The shared layer ``layer`` (1..depth+1, the last one is the output) as (W^T, b)."""
    w, b = (p[f"W{layer}"], p[f"b{layer}"]) if layer <= depth else (p["Wout"], p["bout"])
    return _t(w), b.astype(np.float64)


def _raw_layers(kind: str, p: Mapping[str, np.ndarray], depth: int) -> list[tuple] | None:
    """The network for the policy's task groups as ``depth + 1`` affine layers (float64)."""
    transforms = _transforms(kind, p, depth)
    if transforms is not None:
        out = []
        for layer in range(1, depth + 2):
            (pm, q), (wt, b) = transforms[layer - 1], _shared(p, layer, depth)
            out.append((pm @ wt, b if q is None else (q @ wt + b)[:, None, :]))
        return out
    if kind in ("concat", "concat_all"):
        biased = (1,) if kind == "concat" else tuple(range(1, depth + 2))
        out = []
        for layer in range(1, depth + 2):
            wt, b = _shared(p, layer, depth)
            e = f"e{layer}" if layer <= depth else "eout"
            out.append((wt, (b + p[e].astype(np.float64))[:, None, :] if layer in biased else b))
        return out
    if kind in ("multihead", "independent"):
        per_task = range(1, depth + 2) if kind == "independent" else (depth + 1,)
        out = []
        for layer in range(1, depth + 2):
            wt, b = _shared(p, layer, depth)
            out.append((wt, b[:, None, :]) if layer in per_task else (wt, b))
        return out
    return None


def fold_layers(kind: str, p: Mapping[str, np.ndarray], depth: int, groups: int
                ) -> list[Layer] | None:
    """The actor network of ``kind`` for ``groups`` fixed task groups as ``depth + 1`` affine
    layers with ReLU between them (folded in float64, stored float32); None for kinds whose task
    parts are generated (``mint_hyper``) or depend on a goal (``goal_mint``). With one group
    every layer is a plain 2-d ``(in, out)`` matrix."""
    raw = _raw_layers(kind, p, depth)
    if raw is None:
        return None
    layers = []
    for a, c in raw:
        if groups == 1:
            a, c = (a[0] if a.ndim == 3 else a), (c.reshape(-1) if c.ndim == 3 else c)
        layers.append((np.ascontiguousarray(a, dtype=np.float32), np.asarray(c, dtype=np.float32)))
    return layers


class _OneRow:
    """One observation of one task through the folded layers with the fewest numpy calls
    (each costs about a microsecond; the whole act about 10 us instead of 20), the Gaussian
    head's few elements in plain Python. Each layer's bias is appended to its matrix as one
    more input row and every input buffer ends in a constant 1, so a layer is one BLAS product
    into a preallocated buffer plus an in-place ReLU (which keeps the 1). The same math as
    :meth:`NumpyPolicy.act` (and the same draws from ``rng``), up to float32 rounding; buffers
    are per thread, so one policy may serve several threads."""

    def __init__(self, layers: Sequence[Layer], act_dim: int, log_std_min: float,
                 log_std_max: float) -> None:
        self.mats = [np.ascontiguousarray(np.vstack([w, c.reshape(1, -1)]), dtype=np.float32)
                     for w, c in layers]
        self.act_dim = act_dim
        self.half = 0.5 * (log_std_max - log_std_min)  # log_std = min + half * (tanh(s) + 1)
        self.base = log_std_min + self.half
        self._local = threading.local()

    def _buffers(self) -> tuple[np.ndarray, list[tuple[np.ndarray, ...]], tuple[np.ndarray, ...]]:
        """This thread's ``(input, hidden layers, output layer)``: the input row's view, each
        hidden layer's ``(matrix, input, output view, zeros)`` and the output layer's ``(matrix,
        input, output)``. The views are made once (a slice costs ~0.4 us a call, as much as a
        layer's ReLU) and the ReLU compares with zeros of its width (a Python ``0.0``: ~0.6 us
        more a call)."""
        got = getattr(self._local, "bufs", None)
        if got is None:  # the input, then each layer's output; all but the last end in a 1
            dims = [m.shape[0] for m in self.mats] + [self.mats[-1].shape[1]]
            bufs = [np.ones((1, d), np.float32) for d in dims[:-1]]
            bufs.append(np.empty((1, dims[-1]), np.float32))
            hidden = [(m, bufs[i], bufs[i + 1][:, :-1], np.zeros((1, m.shape[1]), np.float32))
                      for i, m in enumerate(self.mats[:-1])]  # outputs: contiguous row views
            got = (bufs[0][:, :-1], hidden, (self.mats[-1], bufs[-2], bufs[-1]))
            self._local.bufs = got
        return got

    def act(self, obs: np.ndarray, rng: np.random.Generator | NoiseBlocks | None) -> np.ndarray:
        x, hidden, (m, a_in, z) = self._buffers()
        x[...] = obs
        for w, h_in, out, zeros in hidden:
            np.dot(h_in, w, out=out)
            np.maximum(out, zeros, out=out)
        np.dot(a_in, m, out=z)
        a = self.act_dim
        if rng is None:
            return np.tanh(z[:, :a])
        # the squashed sample on a few floats in Python: a numpy call per operation on
        # act_dim elements would cost about a microsecond each, half the act's products
        zl = z[0].tolist()
        eps = rng.take(a) if type(rng) is NoiseBlocks else rng.standard_normal(a).tolist()
        half, base, tanh, exp = self.half, self.base, math.tanh, math.exp
        return np.array([[tanh(m + exp(base + half * tanh(s)) * e)
                          for m, s, e in zip(zl[:a], zl[a:], eps, strict=True)]], np.float32)


def _product(a: np.ndarray, w: np.ndarray) -> np.ndarray:
    """``a @ w``; a shared ``w`` times grouped ``a`` as one 2-d product (numpy's stacked matmul
    costs microseconds more per call)."""
    if a.ndim == 2 or w.ndim == 3:
        return a @ w
    return (a.reshape(-1, w.shape[0]) @ w).reshape(*a.shape[:-1], w.shape[1])


def _apply_layers(layers: Sequence[Layer], x: np.ndarray) -> np.ndarray:
    """``x`` (U, B, in) through the folded layers: (U, B, out)."""
    u, b = x.shape[0], x.shape[1]
    a = x[0] if u == 1 else x
    last = len(layers) - 1
    for i, (w, c) in enumerate(layers):
        z = _product(a, w)
        z += c
        a = z if i == last else np.maximum(z, 0.0, out=z)
    return a.reshape(u, b, -1)
