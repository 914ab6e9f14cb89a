"""Figures from evaluation logs and analyses (matplotlib, imported lazily; headless Agg backend).

Every function takes plain data (dicts and arrays), draws one figure and writes it to each path
asked for (``.png`` and ``.svg`` by default: :func:`save`); nothing here reads runs or computes
statistics (:mod:`mintrl.report` and :mod:`mintrl.analysis` do).
"""

from __future__ import annotations

import json
import sys
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

_STYLES = ("--", ":", "-.", (0, (5, 1)))
FORMATS = ("png", "svg")


def read_jsonl(path: str | Path) -> list[dict[str, Any]]:
    """The JSON objects of a ``.jsonl`` file; a line that is not one (torn by a full disk or a
    crash mid-write) is skipped with a warning, so one bad line never costs a whole report."""
    out = []
    for n, line in enumerate(Path(path).read_text().splitlines(), 1):
        if not line.strip():
            continue
        try:
            obj = json.loads(line)
        except json.JSONDecodeError as e:
            obj = e
        if isinstance(obj, dict):
            out.append(obj)
        else:
            print(f"warning: {path}:{n}: not a JSON object, skipped", file=sys.stderr)
    return out


def _pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save(fig: Any, stem: str | Path, formats: Sequence[str] = FORMATS) -> list[Path]:
    """Write ``fig`` as ``stem.<fmt>`` for each format and close it; returns the paths."""
    plt = _pyplot()
    base = Path(stem)
    base.parent.mkdir(parents=True, exist_ok=True)
    out = []
    for fmt in formats:
        path = base if base.suffix == f".{fmt}" else base.parent / f"{base.name}.{fmt}"
        fig.savefig(path)
        out.append(path)
    plt.close(fig)
    return out


def learning_curves(series: Mapping[str, Iterable[Mapping[str, Any]]], path: str | Path,
                    title: str = "", per_task: bool = True) -> Path:
    """Success rate against env steps: the mean over tasks (bold) and, if asked, each task."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(7, 4), dpi=110)
    for label, points in series.items():
        pts = list(points)
        steps = [p["env_steps"] for p in pts]
        line, = ax.plot(steps, [p["mean_success"] for p in pts], lw=2.2, label=f"{label} (mean)")
        if per_task and pts:
            for i, task in enumerate(pts[0]["success"]):
                ax.plot(steps, [p["success"][task] for p in pts], lw=0.9, ls=_STYLES[i % 4],
                        color=line.get_color(), alpha=0.6, label=f"{label}: {task}")
    _success_axes(ax, title)
    ax.legend(fontsize=7, loc="upper left")
    fig.tight_layout()
    out = Path(path)
    if not out.suffix:
        out = out.with_suffix(".png")
    return save(fig, out, (out.suffix.lstrip("."),))[0]


def _success_axes(ax: Any, title: str, ylabel: str = "success rate", rate: bool = True) -> None:
    ax.set_xlabel("env steps (all tasks)")
    ax.set_ylabel(ylabel)
    if rate:
        ax.set_ylim(-0.02, 1.02)
    ax.grid(alpha=0.3)
    ax.set_title(title)


def band_curves(panels: Mapping[str, Mapping[str, Mapping[str, Sequence[float]]]],
                stem: str | Path, title: str = "", formats: Sequence[str] = FORMATS) -> list[Path]:
    """One panel per statistic, one line with a shaded band per method.

    ``panels``: panel title -> method -> ``{"steps", "value", "low", "high"}`` (equal lengths;
    ``low``/``high`` may be empty for no band).
    """
    plt = _pyplot()
    fig, axes = plt.subplots(1, len(panels), figsize=(5.2 * len(panels), 3.9), dpi=110,
                             squeeze=False)
    for ax, (name, methods) in zip(axes[0], panels.items(), strict=True):
        for method, c in methods.items():
            line, = ax.plot(c["steps"], c["value"], lw=2.0, label=method)
            if len(c.get("low", ())) and len(c.get("high", ())):
                ax.fill_between(c["steps"], c["low"], c["high"], color=line.get_color(),
                                alpha=0.2, lw=0)
        distance = "distance" in name  # a distance panel (goal-conditioned runs), not a rate
        _success_axes(ax, name, "distance (m)" if distance else "success rate", rate=not distance)
        ax.legend(fontsize=8, loc="upper left")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return save(fig, stem, formats)


def bar_chart(groups: Mapping[str, Mapping[str, float]], stem: str | Path, *, title: str = "",
              ylabel: str = "", formats: Sequence[str] = FORMATS) -> list[Path]:
    """Grouped bars: ``groups`` maps a series (one colour) to category -> value (x axis)."""
    import numpy as np

    plt = _pyplot()
    series = list(groups)
    cats = list(dict.fromkeys(c for g in groups.values() for c in g))
    fig, ax = plt.subplots(figsize=(max(6.0, 0.7 * len(cats) * max(1, len(series)) ** 0.5), 4.2),
                           dpi=110)
    width = 0.8 / max(1, len(series))
    x = np.arange(len(cats))
    for i, s in enumerate(series):
        vals = [groups[s].get(c, np.nan) for c in cats]
        ax.bar(x + (i - (len(series) - 1) / 2) * width, vals, width, label=s)
    ax.axhline(0.0, color="black", lw=0.8)
    ax.set_xticks(x, cats, rotation=35, ha="right", fontsize=8)
    ax.set_ylabel(ylabel)
    ax.set_title(title, fontsize=9)
    ax.grid(axis="y", alpha=0.3)
    if len(series) > 1:
        ax.legend(fontsize=8)
    fig.tight_layout()
    return save(fig, stem, formats)


def lines(panels: Mapping[str, Mapping[str, tuple[Sequence[float], Sequence[float]]]],
          stem: str | Path, *, title: str = "", xlabel: str = "env steps (all tasks)",
          formats: Sequence[str] = FORMATS) -> list[Path]:
    """Plain lines, one panel per entry: ``panels`` maps a panel's y label to label -> (x, y)."""
    plt = _pyplot()
    fig, axes = plt.subplots(1, len(panels), figsize=(5.2 * len(panels), 3.9), dpi=110,
                             squeeze=False)
    for ax, (ylabel, series) in zip(axes[0], panels.items(), strict=True):
        for label, (x, y) in series.items():
            ax.plot(x, y, lw=1.8, marker="o", ms=3, label=label)
        ax.set_xlabel(xlabel)
        ax.set_ylabel(ylabel, fontsize=9)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return save(fig, stem, formats)
