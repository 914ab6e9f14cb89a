"""Aggregate statistics over seeds and tasks, as rliable (Agarwal et al. 2021) and Meta-World+ do.

- :func:`iqm`: the interquartile mean, the mean of the middle 50% of all (seed, task) scores
  (``scipy.stats.trim_mean(x, 0.25)`` on the flattened scores, which rliable uses).
- :func:`bootstrap_ci`: a percentile bootstrap confidence interval of a statistic over seeds;
  ``stratified=True`` resamples seeds independently for each task (rliable's stratified bootstrap).
- :func:`align`: several runs' evaluation curves interpolated onto one env-step grid.

Numpy only.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np

Stat = Callable[[np.ndarray], np.ndarray]


def trim_mean(x: np.ndarray, cut: float = 0.25, axis: int = -1) -> np.ndarray:
    """Mean of ``x`` along ``axis`` without the ``int(cut * n)`` smallest and largest values."""
    x = np.sort(np.asarray(x, dtype=np.float64), axis=axis)
    n = x.shape[axis]
    lo = int(cut * n)
    return np.take(x, np.arange(lo, n - lo), axis=axis).mean(axis=axis)


def iqm(scores: np.ndarray) -> np.ndarray:
    """Interquartile mean over the last two axes ``(..., seeds, tasks)``."""
    s = np.asarray(scores, dtype=np.float64)
    return trim_mean(s.reshape(*s.shape[:-2], -1), 0.25)


def mean_score(scores: np.ndarray) -> np.ndarray:
    """Mean over the last two axes ``(..., seeds, tasks)``: the mean over seeds of the
    Meta-World success (the mean over tasks)."""
    return np.asarray(scores, dtype=np.float64).mean(axis=(-2, -1))


def bootstrap_ci(scores: np.ndarray, stat: Stat, *, reps: int = 2000, level: float = 0.95,
                 stratified: bool = False, seed: int = 0, chunk: int = 100
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Percentile bootstrap CI of ``stat`` over the seed axis of ``scores`` ``(seeds, ..., tasks)``.

    ``stat`` maps ``(..., seeds, tasks)`` to ``(...)``; the seed axis is moved there before it is
    called. Returns ``(low, high)`` of the shape of ``stat``'s result. Resamples are drawn
    ``chunk`` at a time, so memory stays ``chunk`` times the scores' size.
    """
    s = np.moveaxis(np.asarray(scores, dtype=np.float64), 0, -2)  # (..., seeds, tasks)
    n, t = s.shape[-2], s.shape[-1]
    rng = np.random.default_rng(seed)
    values = []
    for start in range(0, reps, chunk):
        k = min(chunk, reps - start)
        if stratified:
            idx = rng.integers(0, n, size=(k, n, t))
            sample = np.take_along_axis(s[None], _expand(idx, s.ndim - 2), axis=-2)
        else:
            idx = rng.integers(0, n, size=(k, n))
            sample = np.moveaxis(s[..., idx, :], -3, 0)  # (k, ..., seeds, tasks)
        values.append(stat(sample))
    alpha = (1.0 - level) / 2
    v = np.concatenate(values, axis=0)  # (reps, ...)
    return np.quantile(v, alpha, axis=0), np.quantile(v, 1 - alpha, axis=0)


def _expand(idx: np.ndarray, lead: int) -> np.ndarray:
    """``(reps, n, t)`` indices broadcast over ``lead`` axes between reps and seeds."""
    return idx.reshape(idx.shape[0], *([1] * lead), *idx.shape[1:])


def align(curves: Sequence[Mapping[str, Any]], tasks: Sequence[str], max_points: int = 200,
          merge: float = 0.02) -> tuple[np.ndarray, np.ndarray]:
    """Interpolate runs onto one grid: ``(steps (S,), scores (runs, S, tasks))``.

    ``curves[i]`` has ``"steps"`` (increasing env steps of run i's evaluations) and ``"success"``
    (``(evals, tasks)`` in ``tasks`` order). The grid is the union of the runs' evaluation steps
    between the latest first and the earliest last evaluation (no extrapolation), steps closer
    than ``merge`` (a fraction of the runs' evaluation spacing) taken as one, the last of them
    (seeds evaluate at nearly, not exactly, the same env steps), thinned to at most
    ``max_points``; a single run keeps its own steps.
    """
    if not curves:
        raise ValueError("align needs at least one run")
    steps = [np.asarray(c["steps"], dtype=np.float64) for c in curves]
    lo, hi = max(s[0] for s in steps), min(s[-1] for s in steps)
    grid = np.unique(np.concatenate(steps))
    grid = grid[(grid >= lo) & (grid <= hi)]
    spacing = [float(np.median(np.diff(s))) for s in steps if len(s) > 1]
    if len(curves) > 1 and len(grid) > 1 and spacing:
        keep = np.append(np.diff(grid) > merge * min(spacing), True)  # the last of each cluster
        grid = grid[keep]
    if len(grid) == 0:  # runs whose evaluations do not overlap: compare at the earliest end
        grid = np.array([hi])
    if len(grid) > max_points:
        grid = grid[np.unique(np.linspace(0, len(grid) - 1, max_points).round().astype(int))]
    out = np.empty((len(curves), len(grid), len(tasks)))
    for i, (s, c) in enumerate(zip(steps, curves, strict=True)):
        succ = np.asarray(c["success"], dtype=np.float64)
        for j in range(len(tasks)):
            out[i, :, j] = np.interp(grid, s, succ[:, j])
    return grid, out
