"""``mintrl report RUN_DIR [RUN_DIR...] --out DIR``: learning curves, tables and a summary.

Each RUN_DIR is a run (a directory with ``eval.jsonl``) or any directory above runs (an
experiment of ``mintrl experiment``): every ``eval.jsonl`` below it is one run. A run's method and
seed come from its manifest ``run.json`` (written by ``mintrl experiment``), else from its newest
parameter snapshot (network kind, run seed), else from its name (``<method>-s<seed>``).

Runs are grouped by method (labelled ``method/preset/suite`` where the runs differ in those).
Written to ``--out``:

- ``curves.png``/``.svg``: success rate against env steps per method: the mean over tasks,
  averaged over seeds, with a 95% bootstrap confidence band over seeds; and the interquartile
  mean (IQM) over seeds x tasks with a 95% stratified bootstrap band (rliable; Meta-World+ reports
  IQM). Seeds are interpolated onto a common env-step grid (no extrapolation).
- ``summary.md``: the evaluation protocol actually used (from the eval lines), the runs, success
  at points along the curves, per-task success of each run's final evaluation (mean over seeds),
  parameter counts per method, and for Mint runs the layer-sharing measures and, on a suite with a
  duplicated task, the duplicate-task analysis (:mod:`mintrl.analysis`) with their figures.
- ``summary.json``: the same numbers.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import re
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from mintrl import analysis, plots, stats
from mintrl.envs.suites import DUP_SEPARATOR
from mintrl.report_md import markdown
from mintrl.rundir import EVAL_LOG, MANIFEST

_NAME = re.compile(r"(?P<method>[a-z_]+)-s(?P<seed>\d+)$")
MEAN_PANEL = "mean success over tasks (95% bootstrap CI over seeds)"
IQM_PANEL = "IQM over seeds x tasks (95% stratified bootstrap CI)"
DIST_PANEL = "final puck-to-goal distance, m (mean over goals and seeds)"


@dataclasses.dataclass
class Run:
    path: Path
    method: str
    seed: int
    meta: dict[str, Any]
    evals: list[dict[str, Any]]
    net: dict[str, Any] | None
    label: str = ""

    @property
    def name(self) -> str:
        return self.path.name

    @property
    def tasks(self) -> list[str]:
        return list(self.evals[-1]["success"]) if self.evals else []


# ---------------------------------------------------------------------------------------------
# Loading


def discover(targets: Sequence[str | Path]) -> list[Path]:
    """Run directories: each target with an ``eval.jsonl``, or every one found below it (not
    in hidden directories, such as an experiment's ``.attempts/``)."""
    found: list[Path] = []
    for t in map(Path, targets):
        if (t / EVAL_LOG).is_file():
            found.append(t)
        else:
            found += sorted(p.parent for p in t.rglob(EVAL_LOG)
                            if not any(part.startswith(".") for part in p.relative_to(t).parts))
    return list(dict.fromkeys(found))


def _newest_net(path: Path) -> tuple[dict[str, Any] | None, dict[str, Any]]:
    """The newest snapshot's ``net`` (plus ``actor_parameters``) and ``run_info``."""
    snaps = analysis.snapshot_paths(path)
    if not snaps:
        return None, {}
    snap = analysis.load_snapshot(snaps[-1])
    size = int(sum(v.size for v in snap.tensors.values()))
    return {**snap.net, "actor_parameters": size}, {"seed": snap.seed, "tasks": snap.tasks}


def kept_evals(evals: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """A run's evaluations in log order, without those of versions its learner abandoned: a
    learner resumed from an older checkpoint (after a crash, or ``mintrl experiment`` resuming a
    run) publishes versions from that checkpoint's update on, and the evaluator's lines for the
    higher versions of the first life stay in ``eval.jsonl`` (their snapshots are moved aside).
    A line whose version is not above the one before it drops every kept line of a version at
    or above its own; one whose env steps are below the line before it (the resumed learner
    passed the abandoned versions before they were evaluated again) drops every kept line of
    more env steps."""
    kept: list[dict[str, Any]] = []
    for e in evals:
        while kept and (kept[-1]["version"] >= e["version"]
                        or kept[-1]["env_steps"] > e["env_steps"]):
            kept.pop()
        kept.append(e)
    return kept


UNREADABLE = (OSError, UnicodeDecodeError, ValueError, TypeError, KeyError, AttributeError)
"""What reading a run's files may raise when one is damaged or not a run's (a WireError is a
ValueError): the run, or the analysis, is skipped with the file named, not the report."""


def _warn(what: str, e: BaseException) -> None:
    print(f"mintrl report: warning: {what}: {type(e).__name__}: {str(e)[:200]}; skipped",
          file=sys.stderr, flush=True)


def _number(v: Any, lo: float = -math.inf, hi: float = math.inf) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and lo <= v <= hi


def usable_eval(e: dict[str, Any]) -> bool:
    """An evaluation line with what the report reads: integer version and env steps, and
    success rates in [0, 1] (NaN is not one) for a map of tasks."""
    success = e.get("success")
    return (type(e.get("version")) is int and type(e.get("env_steps")) is int
            and isinstance(success, dict) and bool(success)
            and all(isinstance(k, str) and _number(v, 0.0, 1.0) for k, v in success.items())
            and _number(e.get("mean_success"), 0.0, 1.0))


def load_run(path: str | Path) -> Run:
    p = Path(path)
    lines = plots.read_jsonl(p / EVAL_LOG)
    usable = [e for e in lines if usable_eval(e)]
    if len(usable) < len(lines):
        print(f"mintrl report: warning: {p / EVAL_LOG}: {len(lines) - len(usable)} lines without "
              "integer version and env steps or success rates in [0, 1], skipped", file=sys.stderr)
    evals = sorted(kept_evals(usable), key=lambda e: (e["env_steps"], e["version"]))
    manifest = p / MANIFEST
    meta = json.loads(manifest.read_text()) if manifest.is_file() else {}
    if not isinstance(meta, dict):
        raise ValueError(f"{manifest} is not a JSON object")
    try:
        net, run_info = _newest_net(p)
    except UNREADABLE as e:  # the curves do not need it: parameter counts shown as n/a
        _warn(f"{p}: its newest snapshot", e)
        net, run_info = None, {}
    named = _NAME.search(p.name)
    method = meta.get("method") or (net or {}).get("kind") or (named and named["method"]) or "?"
    seed = meta.get("seed", run_info.get("seed", int(named["seed"]) if named else 0))
    return Run(path=p, method=str(method), seed=int(seed), meta=meta, evals=evals, net=net)


def group(runs: Sequence[Run]) -> dict[str, list[Run]]:
    """Runs by label: the method, plus the preset and the suite where runs differ in them."""
    known = {k: {str(r.meta[k]) for r in runs if k in r.meta} for k in ("preset", "suite")}
    out: dict[str, list[Run]] = {}
    for r in runs:
        parts = [r.method, *(str(r.meta.get(k, "?")) for k, v in known.items() if len(v) > 1)]
        r.label = "/".join(parts)
        out.setdefault(r.label, []).append(r)
    for rs in out.values():
        rs.sort(key=lambda r: r.seed)
    return out


# ---------------------------------------------------------------------------------------------
# Numbers


def scores(runs: Sequence[Run]) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """``(steps (S,), scores (seeds, S, tasks), tasks)`` of one method's runs on a common grid."""
    tasks = [t for t in runs[0].tasks if all(t in r.tasks for r in runs)]
    curves = [{"steps": [e["env_steps"] for e in r.evals],
               "success": [[e["success"][t] for t in tasks] for e in r.evals]} for r in runs]
    steps, s = stats.align(curves, tasks)
    return steps, s, tasks


def distance_curve(runs: Sequence[Run]) -> dict[str, np.ndarray] | None:
    """Goal-conditioned runs: the mean final puck-to-goal distance along a common grid (a band
    over seeds when there are several); None when the evals carry no distance."""
    if not all(r.evals and all("final_distance" in e for e in r.evals) for r in runs):
        return None
    curves = [{"steps": [e["env_steps"] for e in r.evals],
               "success": [[e["final_distance"]] for e in r.evals]} for r in runs]
    steps, d = stats.align(curves, ["distance"])
    return {"steps": steps, **curve_stats(d)["mean"]}


def curve_stats(s: np.ndarray) -> dict[str, dict[str, np.ndarray]]:
    """Mean and IQM along the grid, with bootstrap bands when there are several seeds."""
    by_step = np.moveaxis(s, 0, -2)  # (S, seeds, tasks)
    out = {"mean": {"value": stats.mean_score(by_step)}, "iqm": {"value": stats.iqm(by_step)}}
    if s.shape[0] > 1:
        for key, fn, strat in (("mean", stats.mean_score, False), ("iqm", stats.iqm, True)):
            low, high = stats.bootstrap_ci(s, fn, stratified=strat)
            out[key].update(low=low, high=high)
    return out


def protocol(runs: Sequence[Run]) -> dict[str, list[Any]]:
    """The distinct evaluation settings recorded in the eval lines; ``goals``: the numbers of
    goal buckets evaluated, for runs that record final puck-to-goal distances (push, push10)."""
    keys = ("episodes_per_task", "max_steps", "reward_function_version")
    seen: dict[str, list[Any]] = {k: [] for k in (*keys, "goals")}
    for r in runs:
        for e in r.evals:
            for k in keys:
                v = e.get(k, "not recorded")
                if v not in seen[k]:
                    seen[k].append(v)
            if "final_distance" in e and len(e["success"]) not in seen["goals"]:
                seen["goals"].append(len(e["success"]))
    return seen


def parameter_counts(run: Run) -> dict[str, Any]:
    """Actor parameters (exact, from the newest snapshot) and actor + twin critics (from
    ``presets.total_parameters`` on the snapshot's network, or on the manifest's preset)."""
    net = run.net
    try:
        from mintrl.sac.config import SACConfig
        from mintrl.sac.presets import Domain, domain_for, preset, total_parameters
    except ImportError:  # no torch here: the snapshot count only
        return {"hidden": net["hidden"], "depth": net["depth"],
                "actor": net["actor_parameters"]} if net else {}
    if net:
        cfg = SACConfig(method=net["kind"], hidden=net["hidden"], depth=net["depth"],
                        gen_hidden=net.get("gen_hidden", 32), task_embed=net.get("task_embed", 32))
        dom = Domain(name=str(run.meta.get("suite", "?")), num_tasks=net["num_tasks"],
                     obs_dim=net["in_dim"], act_dim=net.get("act_dim", net["out_dim"] // 2),
                     goal_dim=net.get("goal_dim", 0))
        return {"hidden": cfg.hidden, "depth": cfg.depth, "actor": net["actor_parameters"],
                "actor_critics": total_parameters(cfg, dom)}
    if "preset" not in run.meta or not run.tasks:
        return {}
    dom = domain_for(str(run.meta.get("suite", "MT10")), len(run.tasks))
    cfg = preset(run.method, dom, str(run.meta["preset"]))
    over = {k: int(run.meta[k]) for k in ("hidden", "depth") if run.meta.get(k)}
    cfg = dataclasses.replace(cfg, **over)
    return {"hidden": cfg.hidden, "depth": cfg.depth, "actor_critics": total_parameters(cfg, dom)}


def _mint_or_nothing(runs: Sequence[Run], out: Path) -> dict[str, Any]:
    """:func:`mint_analyses`, or none when a snapshot does not read or is not a Mint one."""
    try:
        return mint_analyses(runs, out)
    except UNREADABLE as e:
        _warn(f"the Mint analyses of {runs[0].path}", e)
        return {}


def mint_analyses(runs: Sequence[Run], out: Path) -> dict[str, Any]:
    """Layer sharing along the first seed's snapshots, and the duplicate analysis if any."""
    snaps = analysis.snapshot_paths(runs[0].path)
    if not snaps:
        return {}
    pick = sorted({snaps[int(i)] for i in np.linspace(0, len(snaps) - 1, min(12, len(snaps)))})
    moved, specific = "mean over tasks of ||M - I||_1 / d^2", "task-specific share of the change"
    track: dict[str, dict[str, tuple[list[float], list[float]]]] = {moved: {}, specific: {}}
    final = None
    for path in pick:
        snap = analysis.load_snapshot(path)
        final = analysis.layer_sharing(analysis.mint_layers(snap.tensors), snap.tasks)
        for la, s in final.summary().items():
            for panel, key in ((moved, "from_identity"), (specific, "specific")):
                xs, ys = track[panel].setdefault(la, ([], []))
                xs.append(snap.env_steps)
                ys.append(s[key])
    assert final is not None
    stem = out / f"sharing_{runs[0].label.replace('/', '_')}"
    res: dict[str, Any] = {
        "sharing": final.to_dict(), "sharing_table": final.table(), "sharing_run": runs[0].name,
        "sharing_figure": plots.lines(track, stem, title=f"Mint layers of {runs[0].name}")[0].name}
    if any(DUP_SEPARATOR in t for t in runs[0].tasks):
        res["duplicate"] = duplicate_over_seeds(runs, out)
    return res


def duplicate_over_seeds(runs: Sequence[Run], out: Path) -> dict[str, Any]:
    """The duplicate-task analysis of each seed's newest snapshot, averaged over seeds: every
    figure (percent, distance, baseline) is the mean of the seeds' own, so a percent shown is
    not recomputed from the mean distances."""
    per_seed = []
    for r in runs:
        snaps = analysis.snapshot_paths(r.path)
        if snaps:
            snap = analysis.load_snapshot(snaps[-1])
            per_seed.append(analysis.duplicate_analysis(analysis.mint_layers(snap.tensors),
                                                        snap.tasks))
    first = per_seed[0]

    def per_task_mean(field: str) -> dict[str, dict[str, float]]:
        return {la: {t: float(np.mean([getattr(a, field)[la][t] for a in per_seed]))
                     for t in first.tasks} for la in first.layers}

    def per_layer_mean(field: str) -> dict[str, float]:
        return {la: float(np.mean([getattr(a, field)[la] for a in per_seed])) for la in first.layers}

    percent, distance = per_task_mean("percent"), per_task_mean("distance")
    baseline = per_layer_mean("baseline")
    cos, base_cos = per_task_mean("cosine"), per_layer_mean("baseline_cosine")
    mean = dataclasses.replace(first, percent=percent, distance=distance, baseline=baseline,
                               cosine=cos, baseline_cosine=base_cos)
    stem = out / f"duplicate_l1_{runs[0].label.replace('/', '_')}"
    return {"seeds": len(per_seed), "table": mean.table(), "figure": mean.plot(stem)[0].name,
            "percent": percent, "distance": distance, "baseline": baseline,
            "cosine_table": mean.cosine_table(), "cosine": cos, "baseline_cosine": base_cos,
            "null_cosine": first.null_cosine}


# ---------------------------------------------------------------------------------------------
# Writing


def build(runs: Sequence[Run], out: Path) -> dict[str, Any]:
    """Every number and figure of the report (figures written to ``out``)."""
    groups = group(runs)
    panels: dict[str, dict[str, Any]] = {MEAN_PANEL: {}, IQM_PANEL: {}}
    methods: dict[str, Any] = {}
    for label, rs in groups.items():
        steps, s, tasks = scores(rs)
        cs = curve_stats(s)
        for panel, key in ((MEAN_PANEL, "mean"), (IQM_PANEL, "iqm")):
            panels[panel][label] = {"steps": steps, **cs[key]}
        final = np.array([[r.evals[-1]["success"][t] for t in tasks] for r in rs])
        methods[label] = {
            "runs": [r.name for r in rs], "seeds": [r.seed for r in rs], "tasks": tasks,
            "steps": steps.tolist(), "curve": {k: {kk: vv.tolist() for kk, vv in v.items()}
                                               for k, v in cs.items()},
            "final_env_steps": [r.evals[-1]["env_steps"] for r in rs],
            "final_success": dict(zip(tasks, final.mean(axis=0).tolist(), strict=True)),
            "final_mean": float(final.mean()), "final_iqm": float(stats.iqm(final)),
            "parameters": parameter_counts(rs[0]),
            "mint": _mint_or_nothing(rs, out) if rs[0].method == "mint" else {}}
        dist = distance_curve(rs)
        if dist is not None:
            panels.setdefault(DIST_PANEL, {})[label] = dist
            methods[label]["final_distance"] = float(np.mean([r.evals[-1]["final_distance"]
                                                              for r in rs]))
    figures = [p.name for p in plots.band_curves(panels, out / "curves")]
    return {"generated": time.strftime("%Y-%m-%d %H:%M:%S"), "protocol": protocol(runs),
            "runs": [{"run": r.name, "path": str(r.path), "method": r.method, "label": r.label,
                      "seed": r.seed, "preset": r.meta.get("preset", "?"),
                      "suite": r.meta.get("suite", "?"), "evals": len(r.evals),
                      "env_steps": r.evals[-1]["env_steps"],
                      "mean_success": r.evals[-1]["mean_success"],
                      "status": r.meta.get("status", "?")} for r in runs],
            "methods": methods, "figures": figures}


def _loaded(paths: Sequence[Path]) -> list[Run]:
    runs = []
    for path in paths:
        try:
            run = load_run(path)
        except UNREADABLE as e:
            _warn(f"run {path}", e)
            continue
        if run.evals:
            runs.append(run)
    return runs


def write(targets: Sequence[str | Path], out: str | Path) -> Path:
    """Discover, load, compute and write; returns the path of ``summary.md``."""
    out = Path(out)
    runs = _loaded(discover(targets))
    if not runs:
        raise SystemExit(f"no evaluations found under {', '.join(map(str, targets))}")
    out.mkdir(parents=True, exist_ok=True)
    rep = build(runs, out)
    (out / "summary.json").write_text(json.dumps(rep, indent=1, default=float))
    md = out / "summary.md"
    md.write_text(markdown(rep))
    return md


def main(argv: Sequence[str]) -> int:
    p = argparse.ArgumentParser(prog="mintrl report", description=__doc__.split("\n\n")[0])
    p.add_argument("runs", nargs="+", help="run directories, or directories holding runs")
    p.add_argument("--out", default="", help="output directory (default: <first>/report)")
    args = p.parse_args(list(argv))
    for t in args.runs:  # "" would be the working directory, a missing one a new report dir
        if not t or not Path(t).is_dir():
            p.error(f"not a directory: {t!r}")
    out = Path(args.out) if args.out else Path(args.runs[0]) / "report"
    if out.exists() and not out.is_dir():
        p.error(f"--out {out} is not a directory")
    md = write(args.runs, out)
    print(f"wrote {md} and its figures")
    return 0
