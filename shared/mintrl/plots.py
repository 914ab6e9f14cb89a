"""Figures from evaluation logs (matplotlib, imported lazily; headless Agg backend)."""

from __future__ import annotations

import json
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any


_STYLES = ("--", ":", "-.", (0, (5, 1)))


def read_jsonl(path: str | Path) -> list[dict[str, Any]]:
    return [json.loads(line) for line in Path(path).read_text().splitlines() if line.strip()]


def learning_curves(series: Mapping[str, Iterable[Mapping[str, Any]]], path: str | Path,
                    title: str = "", per_task: bool = True) -> Path:
    """Success rate against env steps: the mean over tasks (bold) and, if asked, each task."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4), dpi=110)
    for label, points in series.items():
        pts = list(points)
        steps = [p["env_steps"] for p in pts]
        line, = ax.plot(steps, [p["mean_success"] for p in pts], lw=2.2, label=f"{label} (mean)")
        if per_task and pts:
            for i, task in enumerate(pts[0]["success"]):
                ax.plot(steps, [p["success"][task] for p in pts], lw=0.9, ls=_STYLES[i % 4],
                        color=line.get_color(), alpha=0.6, label=f"{label}: {task}")
    ax.set_xlabel("env steps (all tasks)")
    ax.set_ylabel("success rate")
    ax.set_ylim(-0.02, 1.02)
    ax.grid(alpha=0.3)
    ax.set_title(title)
    ax.legend(fontsize=7, loc="upper left")
    fig.tight_layout()
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out)
    plt.close(fig)
    return out
