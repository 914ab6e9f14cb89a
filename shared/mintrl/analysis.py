"""What the learned Mint layers say about the tasks (paper section 6.1, figure 4 left).

Two measures on the per-task Mint matrices ``M0..M{depth}`` (each ``(tasks, d_l, d_l)``) of a
parameter snapshot (``runs/<run>/snapshots/<version>.msgpack``: the actor network) or of raw
tensors:

- **Duplicate-task analysis** (:func:`duplicate_analysis`), on the ``MT10-dup`` suite where
  ``drawer-close-v3`` is replaced by a second ``button-press-topdown-v3``: with ``d`` the
  ℓ1 distance, ``R`` one duplicate (the *reference*, ``T_1,1``), ``D`` the other (``T_1,2``) and
  ``T_i`` every other task, the percent increase
  ``100 * (d(M_R, M_Ti) - d(M_R, M_D)) / d(M_R, M_D)``, per layer and overall (overall: the
  distance over all layers together, i.e. the sum of the per-layer distances). Positive means
  ``T_i``'s layer is farther from the reference than its duplicate's is. A distance alone cannot
  tell learning from optimiser noise: early in training the maps' moves are about the size of
  Adam's own random walk (about ``lr * sqrt(updates)`` per entry), and two unrelated moves are
  about sqrt(2) times one move apart whatever caused them. So the analysis also gives the
  **cosine of the moves** from the common initialisation (``M = I``),
  ``cos(M_R - I, M_T - I)``: 1 for maps that moved the same way, 0 for unrelated moves, with an
  approximate null: moves independent of each other (noise among them) give a cosine within
  ``2 / sqrt(n)`` of 0 for ``n`` entries (two standard deviations for independent entries of
  equal spread, ``null_cosine``; entries of unequal spread, such as a diagonal that moves more,
  widen it). A duplicate pair whose cosine stands well above that and above the other pairs'
  moved together.
- **Layer sharing** (:func:`layer_sharing`): per layer ``l`` and task ``t``,
  ``from_mean = ||M_l[t] - mean_t M_l[t]||_1 / d_l^2`` (how far the task is from the layer's
  task-mean) and ``from_identity = ||M_l[t] - I||_1 / d_l^2`` (how far it moved from its
  initialisation), both as a mean absolute entry so that layers of different width compare;
  and their ratio ``specific = from_mean / from_identity``: 0 when every task changed the layer
  the same way (the change is shared); ``sqrt((K - 1) / K)`` for K tasks whose changes are
  independent of each other (0.82 for 3 tasks, 0.95 for 10: :attr:`LayerSharing.independent`,
  the value to compare with); 1 for two tasks that moved in opposite ways; above 1 for a task
  that moved less than the others did.

``mintrl analyze duplicate RUN_DIR|SNAPSHOT`` and ``mintrl analyze sharing RUN_DIR|SNAPSHOT
[--follow S]`` print the tables (the latter re-printed whenever a newer snapshot appears).
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import re
import sys
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from mintrl.envs.suites import DUP_SEPARATOR, env_name_of

OVERALL = "overall"
_MINT = re.compile(r"^M(\d+)$")


def mint_layers(tensors: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The Mint matrices ``{"M0": (K, d, d), ...}`` of a network's tensors, in layer order."""
    found = sorted((int(m.group(1)), name) for name in tensors if (m := _MINT.match(name)))
    if not found:
        raise ValueError("no Mint matrices (M0, M1, ...) in these tensors: not a 'mint' network")
    out = {}
    for _, name in found:
        m = np.asarray(tensors[name], dtype=np.float64)
        if m.ndim != 3 or m.shape[1] != m.shape[2]:
            raise ValueError(f"{name} must be (tasks, d, d), got {m.shape}")
        out[name] = m
    if len({m.shape[0] for m in out.values()}) != 1:
        raise ValueError("Mint matrices disagree on the number of tasks")
    return out


def l1(a: np.ndarray, b: np.ndarray) -> float:
    """ℓ1 distance of two arrays: the sum of absolute entry differences."""
    return float(np.abs(np.asarray(a, np.float64) - np.asarray(b, np.float64)).sum())


def _moves(layers: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Each task's move from the initialisation, flattened: ``(tasks, d*d)`` per layer."""
    return {la: (m - np.eye(m.shape[1])).reshape(m.shape[0], -1) for la, m in layers.items()}


def cosine(a: np.ndarray, b: np.ndarray) -> float:
    """Cosine of two flat vectors (nan when either is 0: a map that never moved)."""
    na, nb = float(np.linalg.norm(a)), float(np.linalg.norm(b))
    return float(np.dot(a, b)) / (na * nb) if na > 0 and nb > 0 else float("nan")


# ---------------------------------------------------------------------------------------------
# Duplicate tasks (figure 4 left)


@dataclasses.dataclass(frozen=True)
class DuplicateAnalysis:
    reference: str
    """The duplicate whose distances are measured (``T_1,1``)."""
    duplicate: str
    """Its copy (``T_1,2``)."""
    tasks: tuple[str, ...]
    """Every other task (``T_i``, i != 1), in suite order."""
    layers: tuple[str, ...]
    """``M0..M{depth}`` then ``"overall"``."""
    baseline: dict[str, float]
    """Per layer: ``d(M_R, M_D)``."""
    distance: dict[str, dict[str, float]]
    """Per layer, per other task: ``d(M_R, M_Ti)``."""
    percent: dict[str, dict[str, float]]
    """Per layer, per other task: the percent increase over the baseline (nan if it is 0)."""
    cosine: dict[str, dict[str, float]] = dataclasses.field(default_factory=dict)
    """Per layer, per other task: ``cos(M_R - I, M_Ti - I)`` (overall: of all layers' moves)."""
    baseline_cosine: dict[str, float] = dataclasses.field(default_factory=dict)
    """Per layer: ``cos(M_R - I, M_D - I)``, the duplicates' moves."""
    null_cosine: dict[str, float] = dataclasses.field(default_factory=dict)
    """Per layer: ``2 / sqrt(entries)``, what unrelated moves stay within (two std)."""

    def table(self) -> str:
        """Markdown: one row per other task, one column per layer."""
        head = "| task | " + " | ".join(self.layers) + " |"
        rule = "|---|" + "---:|" * len(self.layers)
        rows = [f"| {t} | " + " | ".join(f"{round(self.percent[la][t], 1) + 0.0:+.1f}%"
                                         for la in self.layers)
                + " |" for t in self.tasks]
        base = (f"| *d({self.reference}, {self.duplicate})* | "
                + " | ".join(f"{self.baseline[la]:.4g}" for la in self.layers) + " |")
        return "\n".join([head, rule, *rows, base])

    def cosine_table(self) -> str:
        """Markdown: the cosine of each task's move with the reference's, per layer; the
        duplicate's row first, the unrelated-moves bound last."""
        head = "| task | " + " | ".join(self.layers) + " |"
        rule = "|---|" + "---:|" * len(self.layers)

        def row(name: str, values: Mapping[str, float]) -> str:
            return f"| {name} | " + " | ".join(f"{values[la]:+.3f}" for la in self.layers) + " |"

        rows = [row(t, {la: self.cosine[la][t] for la in self.layers}) for t in self.tasks]
        return "\n".join([head, rule, row(f"**{self.duplicate}**", self.baseline_cosine), *rows,
                          row("*unrelated moves: within ±*", self.null_cosine)])

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def plot(self, stem: str | Path) -> list[Path]:
        """The paper's bar chart: percent increase per other task, one bar per layer + overall."""
        from mintrl import plots

        return plots.bar_chart(
            {la: self.percent[la] for la in self.layers}, stem,
            title=f"ℓ1 distance of Mint layers to {self.reference}\n"
                  f"% increase over the distance to its duplicate {self.duplicate}",
            ylabel="% increase of ℓ1 distance")


def find_duplicates(names: Sequence[str]) -> tuple[str, str]:
    """``(reference, duplicate)``: the first task with a ``#k`` copy suffix and its original."""
    for n in names:
        if DUP_SEPARATOR in n:
            orig = env_name_of(n)
            if orig in names:
                return orig, n
    raise ValueError("no duplicated task in this suite (expected a 'name#2' copy, e.g. MT10-dup)")


def _percent(d: float, base: float) -> float:
    return 100.0 * (d - base) / base if base > 0 else float("nan")


def duplicate_analysis(layers: Mapping[str, np.ndarray], names: Sequence[str],
                       reference: str | None = None, duplicate: str | None = None
                       ) -> DuplicateAnalysis:
    """The percent increase of ℓ1 distances (module docstring) from Mint matrices ``layers``
    (as :func:`mint_layers` returns) of the tasks ``names`` (task order)."""
    names = list(names)
    if reference is None or duplicate is None:
        reference, duplicate = find_duplicates(names)
    k = len(names)
    for name, m in layers.items():
        if m.shape[0] != k:
            raise ValueError(f"{name} has {m.shape[0]} tasks, names list {k}")
    for name in (reference, duplicate):
        if name not in names:
            raise ValueError(f"task {name!r} is not one of the snapshot's: {', '.join(names)}")
    r, dup = names.index(reference), names.index(duplicate)
    others = [t for t in names if t not in (reference, duplicate)]
    baseline: dict[str, float] = {}
    distance: dict[str, dict[str, float]] = {}
    for la, m in layers.items():
        baseline[la] = l1(m[r], m[dup])
        distance[la] = {t: l1(m[r], m[names.index(t)]) for t in others}
    baseline[OVERALL] = sum(baseline[la] for la in layers)
    distance[OVERALL] = {t: sum(distance[la][t] for la in layers) for t in others}
    percent = {la: {t: _percent(d, baseline[la]) for t, d in row.items()}
               for la, row in distance.items()}
    moves = _moves(layers)
    moves[OVERALL] = np.concatenate(list(moves.values()), axis=1)
    cos = {la: {t: cosine(mv[r], mv[names.index(t)]) for t in others} for la, mv in moves.items()}
    return DuplicateAnalysis(reference=reference, duplicate=duplicate, tasks=tuple(others),
                             layers=(*layers, OVERALL), baseline=baseline, distance=distance,
                             percent=percent, cosine=cos,
                             baseline_cosine={la: cosine(mv[r], mv[dup]) for la, mv in moves.items()},
                             null_cosine={la: 2.0 / np.sqrt(mv.shape[1]) for la, mv in moves.items()})


# ---------------------------------------------------------------------------------------------
# Layer sharing


@dataclasses.dataclass(frozen=True)
class LayerSharing:
    tasks: tuple[str, ...]
    layers: tuple[str, ...]
    from_mean: np.ndarray
    """(layers, tasks): ``||M_l[t] - mean_t M_l||_1 / d_l^2``."""
    from_identity: np.ndarray
    """(layers, tasks): ``||M_l[t] - I||_1 / d_l^2``."""

    @property
    def specific(self) -> np.ndarray:
        """(layers, tasks): ``from_mean / from_identity`` (0 where the layer never moved)."""
        with np.errstate(divide="ignore", invalid="ignore"):
            r = self.from_mean / self.from_identity
        return np.where(self.from_identity > 0, r, 0.0)

    @property
    def independent(self) -> float:
        """The ``specific`` share that independent changes of every task would give (in
        expectation, for independent Gaussian changes of equal size): ``sqrt((K - 1) / K)``."""
        k = len(self.tasks)
        return float(np.sqrt((k - 1) / k)) if k else 0.0

    def summary(self) -> dict[str, dict[str, float]]:
        """Per layer, the task-averages of both distances and, as ``specific``, their ratio
        (the share of the tasks' total change that is task-specific). Not the mean of the
        tasks' own shares: a task whose map barely moved has a share far above 1 (the
        others' changes make its distance from the mean), and would pull that mean up."""
        out = {}
        for i, la in enumerate(self.layers):
            fm, fi = float(self.from_mean[i].mean()), float(self.from_identity[i].mean())
            out[la] = {"from_mean": fm, "from_identity": fi, "specific": fm / fi if fi > 0 else 0.0}
        return out

    def table(self) -> str:
        """Markdown: one row per task, per layer ``from_mean / from_identity (specific)``."""
        head = "| task | " + " | ".join(self.layers) + " |"
        rule = "|---|" + "---:|" * len(self.layers)
        spec = self.specific

        def cell(i: int, j: int) -> str:
            return f"{self.from_mean[i, j]:.4f} / {self.from_identity[i, j]:.4f} ({spec[i, j]:.2f})"

        rows = [f"| {t} | " + " | ".join(cell(i, j) for i in range(len(self.layers))) + " |"
                for j, t in enumerate(self.tasks)]
        mean = "| *mean* | " + " | ".join(
            f"{s['from_mean']:.4f} / {s['from_identity']:.4f} ({s['specific']:.2f})"
            for s in self.summary().values()) + " |"
        return "\n".join([head, rule, *rows, mean])

    def to_dict(self) -> dict[str, Any]:
        return {"tasks": list(self.tasks), "layers": list(self.layers),
                "from_mean": self.from_mean.tolist(), "from_identity": self.from_identity.tolist(),
                "specific": self.specific.tolist(), "independent": self.independent}


def layer_sharing(layers: Mapping[str, np.ndarray], names: Sequence[str]) -> LayerSharing:
    """Per layer and task, distance of ``M_l[t]`` from the task-mean and from identity."""
    fm, fi = [], []
    for name, m in layers.items():
        if m.shape[0] != len(names):
            raise ValueError(f"{name} has {m.shape[0]} tasks, names list {len(names)}")
        d2 = m.shape[1] * m.shape[2]
        fm.append(np.abs(m - m.mean(axis=0, keepdims=True)).sum(axis=(1, 2)) / d2)
        fi.append(np.abs(m - np.eye(m.shape[1])).sum(axis=(1, 2)) / d2)
    return LayerSharing(tasks=tuple(names), layers=tuple(layers), from_mean=np.array(fm),
                        from_identity=np.array(fi))


# ---------------------------------------------------------------------------------------------
# Snapshots


@dataclasses.dataclass(frozen=True)
class Snapshot:
    path: Path
    version: int
    env_steps: int
    net: dict[str, Any]
    tensors: dict[str, np.ndarray]
    tasks: list[str]
    seed: int = 0


def snapshot_paths(run_dir: str | Path) -> list[Path]:
    """A run's snapshot files, oldest version first."""
    d = Path(run_dir) / "snapshots"
    return sorted(d.glob("[0-9]" * 12 + ".msgpack")) if d.is_dir() else []


def load_snapshot(path: str | Path) -> Snapshot:
    """Decode one snapshot file (a ``params`` message)."""
    from mintrl import wire

    p = Path(path)
    msg = wire.decode_params(p.read_bytes())
    tasks = list(msg.run_info.get("tasks") or [f"task{i}" for i in range(msg.net["num_tasks"])])
    return Snapshot(path=p, version=msg.version, env_steps=msg.env_steps, net=dict(msg.net),
                    tensors=dict(msg.tensors), tasks=tasks, seed=int(msg.run_info.get("seed", 0)))


def resolve_snapshot(target: str | Path) -> Path:
    """A snapshot file itself, or the newest snapshot of a run directory."""
    p = Path(target)
    if p.is_file():
        return p
    found = snapshot_paths(p)
    if not found:
        raise FileNotFoundError(f"no snapshots in {p / 'snapshots'}")
    return found[-1]


# ---------------------------------------------------------------------------------------------
# mintrl analyze


def _duplicate(args: argparse.Namespace) -> int:
    snap = load_snapshot(resolve_snapshot(args.target))
    res = duplicate_analysis(mint_layers(snap.tensors), snap.tasks, args.reference or None,
                             args.duplicate or None)
    print(f"{snap.path} (version {snap.version}, {snap.env_steps} env steps): "
          f"% increase of ℓ1 distance to {res.reference} over d({res.reference}, {res.duplicate})")
    print(res.table())
    print(f"\ncosine of each task's move from identity with {res.reference}'s (1: the same way; "
          "unrelated moves, noise among them, stay within the last row):")
    print(res.cosine_table())
    if args.out:
        for p in res.plot(Path(args.out) / "duplicate_l1"):
            print(f"wrote {p}")
    return 0


def _sharing(args: argparse.Namespace) -> int:
    shown: Path | None = None
    try:
        while True:
            path = resolve_snapshot(args.target)
            if path != shown:
                snap = load_snapshot(path)
                res = layer_sharing(mint_layers(snap.tensors), snap.tasks)
                print(f"{path} (version {snap.version}, {snap.env_steps} env steps): per layer "
                      "||M-mean||_1/d^2 / ||M-I||_1/d^2 (task-specific share; independent changes "
                      f"of {len(snap.tasks)} tasks would give {res.independent:.2f})", flush=True)
                print(res.table(), flush=True)
                shown = path
            if not args.follow:
                return 0
            time.sleep(args.follow)
    except KeyboardInterrupt:
        return 0


def main(argv: Sequence[str]) -> int:
    p = argparse.ArgumentParser(prog="mintrl analyze", description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="what", required=True)
    d = sub.add_parser("duplicate", help="figure 4 left: ℓ1 distances of duplicate tasks")
    d.add_argument("target", help="a run directory (newest snapshot) or a snapshot file")
    d.add_argument("--reference", default="", help="task measured from (default: the original)")
    d.add_argument("--duplicate", default="", help="its copy (default: the first 'name#k')")
    d.add_argument("--out", default="", help="write the bar chart (PNG, SVG) here")
    s = sub.add_parser("sharing", help="per layer and task: distance from task-mean, identity")
    s.add_argument("target", help="a run directory (newest snapshot) or a snapshot file")
    s.add_argument("--follow", type=float, default=0.0,
                   help="re-check every this many seconds and print each newer snapshot")
    args = p.parse_args(list(argv))
    if not args.target or not Path(args.target).exists():  # "" would be the working directory
        p.error(f"no such run directory or snapshot: {args.target!r}")
    if args.what == "duplicate":
        if bool(args.reference) != bool(args.duplicate):  # one alone was ignored
            p.error("--reference and --duplicate go together")
        if args.reference and args.reference == args.duplicate:
            p.error("--reference and --duplicate must be two tasks")
        if args.out and Path(args.out).exists() and not Path(args.out).is_dir():
            p.error(f"--out {args.out} is not a directory")
    elif not (math.isfinite(args.follow) and args.follow >= 0):
        p.error(f"--follow must be >= 0 and finite (0: once), got {args.follow}")
    try:
        return _duplicate(args) if args.what == "duplicate" else _sharing(args)
    except (ValueError, OSError) as e:  # a snapshot that does not read (a WireError too)
        print(f"mintrl analyze: error: {args.target}: {e}", file=sys.stderr)
        return 2
