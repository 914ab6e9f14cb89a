"""The Markdown summary of a report (``summary.md``), rendered from :func:`mintrl.report.build`'s
dictionary; no computation here beyond formatting."""

from __future__ import annotations

from typing import Any

import numpy as np


def _ci(d: dict[str, np.ndarray], i: int) -> str:
    v = f"{d['value'][i]:.3f}"
    return f"{v} [{d['low'][i]:.3f}, {d['high'][i]:.3f}]" if "low" in d else v


METAWORLD_PLUS = {"episodes_per_task": [50], "max_steps": [500], "reward_function_version": ["v2"]}


def _protocol_md(proto: dict[str, list[Any]]) -> list[str]:
    def show(k: str) -> str:
        return ", ".join(map(str, proto[k]))

    if proto.get("goals"):  # goal-conditioned pushing (paper section 6.2)
        return ["## Evaluation protocol", "",
                f"Deterministic policy; one episode on each of {show('goals')} goal buckets (a "
                "fixed seeded subset of the 200 for `push`, the 10 fixed goals for `push10`), at "
                f"most {show('max_steps')} steps; an episode succeeds if `info['success']` is "
                "true at any step, and its final puck-to-goal distance is the one at its last "
                "step; a run's figures are the means over buckets. Reward function: "
                f"{show('reward_function_version')}. Meta-World+'s protocol (50 episodes per "
                "task) is for the multi-task suites and does not apply here.", ""]
    plain = {k: v for k, v in proto.items() if k != "goals"}
    same = "matches it" if plain == METAWORLD_PLUS else "**differs from it**"
    return ["## Evaluation protocol", "",
            f"Deterministic policy; {show('episodes_per_task')} episodes per task (episode i on "
            f"goal variation i), at most {show('max_steps')} steps each; an episode succeeds if "
            "`info['success']` is true at any step; the success rate of a run is the mean over "
            f"tasks. Reward function: {show('reward_function_version')}. Meta-World+ uses 50 "
            "episodes, 500 steps and the v2 rewards: this report " + same + ".", ""]


def _table_points(steps: np.ndarray, rows: int = 6) -> list[int]:
    """Indices of the grid steps nearest ``rows`` evenly spaced env steps: grid steps are not
    evenly spaced (evaluations follow the runs' own env step counts), so rows are picked by
    env step, not by index."""
    targets = np.linspace(steps[0], steps[-1], min(rows, len(steps)))
    return sorted({int(np.abs(steps - t).argmin()) for t in targets})


def _methods_md(rep: dict[str, Any]) -> list[str]:
    single = [label for label, m in rep["methods"].items() if len(m["seeds"]) < 2]
    two = [label for label, m in rep["methods"].items() if len(m["seeds"]) == 2]
    lines = ["## Learning curves", "", *[f"![curves]({f})" for f in rep["figures"][:1]], "",
             "Seeds are interpolated onto a common env-step grid; bands and brackets are 95% "
             "percentile-bootstrap intervals over seeds (stratified per task for the IQM)"
             + (f"; {', '.join(single)}: one seed, no interval" if single else "")
             + (f"; {', '.join(two)}: two seeds, so an interval of the mean is their range, "
                "which holds the true mean about half the time" if two else "") + ".", "",
             "| method | seeds | env steps | mean success [95% CI] | IQM [95% CI] |",
             "|---|---:|---:|---:|---:|"]
    for label, m in rep["methods"].items():
        steps = np.asarray(m["steps"], dtype=np.float64)
        for i in _table_points(steps):
            lines.append(f"| {label} | {len(m['seeds'])} | {int(steps[i]):,} | "
                         f"{_ci(m['curve']['mean'], i)} | {_ci(m['curve']['iqm'], i)} |")
    labels = list(rep["methods"])
    tasks = list(dict.fromkeys(t for m in rep["methods"].values() for t in m["tasks"]))
    lines += ["", "## Final evaluation per task (mean over seeds)", "",
              "| task | " + " | ".join(labels) + " |", "|---|" + "---:|" * len(labels)]
    for t in tasks:
        cells = [f"{m['final_success'][t]:.2f}" if t in m["final_success"] else "-"
                 for m in rep["methods"].values()]
        lines.append(f"| {t} | " + " | ".join(cells) + " |")
    for key, name in (("final_mean", "**mean**"), ("final_iqm", "**IQM**")):
        lines.append(f"| {name} | " + " | ".join(f"{m[key]:.3f}" for m in rep["methods"].values())
                     + " |")
    if any("final_distance" in m for m in rep["methods"].values()):
        lines.append("| **final distance (m)** | " + " | ".join(
            f"{m['final_distance']:.3f}" if "final_distance" in m else "-"
            for m in rep["methods"].values()) + " |")
    lines.append("| *env steps* | " + " | ".join(
        "/".join(f"{s:,}" for s in m["final_env_steps"]) for m in rep["methods"].values()) + " |")
    return lines


def _params_md(rep: dict[str, Any]) -> list[str]:
    lines = ["", "## Parameters", "", "| method | hidden | depth | actor | actor + twin critics |",
             "|---|---:|---:|---:|---:|"]
    for label, m in rep["methods"].items():
        p = m["parameters"]
        both = f"{p['actor_critics']:,}" if "actor_critics" in p else "n/a"
        actor = f"{p['actor']:,}" if "actor" in p else "n/a"
        lines.append(f"| {label} | {p.get('hidden', '?')} | {p.get('depth', '?')} | {actor} | "
                     f"{both} |")
    return lines


def _mint_md(rep: dict[str, Any]) -> list[str]:
    lines: list[str] = []
    for label, m in rep["methods"].items():
        mint = m["mint"]
        if not mint:
            continue
        lines += ["", f"## Mint layer sharing ({label}, run {mint['sharing_run']})", "",
                  f"![sharing]({mint['sharing_figure']})", "",
                  "Per layer: ||M - task-mean||_1 / d^2 / ||M - I||_1 / d^2 (task-specific share "
                  "= their ratio: 0 shared; independent changes of the "
                  f"{len(mint['sharing']['tasks'])} tasks would give "
                  f"{mint['sharing'].get('independent', 0.0):.2f}; above 1 for a task whose map "
                  "moved less than the others did), newest snapshot:", "",
                  mint["sharing_table"]]
        if "duplicate" in mint:
            d = mint["duplicate"]
            lines += ["", f"## Duplicate-task analysis ({label}, mean of {d['seeds']} seeds)", "",
                      f"![duplicate]({d['figure']})", "",
                      "Percent increase of the ℓ1 distance between the Mint layers of one "
                      "duplicate and each other task over the distance between the duplicates "
                      "(each cell the mean of the seeds' own values):",
                      "", d["table"], "",
                      "Cosine of each task's move from identity (`M - I`) with the first "
                      "duplicate's: 1 for maps that moved the same way, 0 for unrelated moves; "
                      "moves independent of each other (optimiser noise among them) stay within "
                      "the last row. A distance alone cannot tell learning from noise:", "",
                      d["cosine_table"]]
    return lines


def markdown(rep: dict[str, Any]) -> str:
    lines = ["# mintrl report", "", f"Generated {rep['generated']} from {len(rep['runs'])} runs.",
             "", *_protocol_md(rep["protocol"]), "## Runs", "",
             "| run | method | seed | preset | suite | status | evals | env steps | final success |",
             "|---|---|---:|---|---|---|---:|---:|---:|"]
    for r in rep["runs"]:
        lines.append(f"| {r['run']} | {r['label']} | {r['seed']} | {r['preset']} | {r['suite']} "
                     f"| {r['status']} | {r['evals']} | {r['env_steps']:,} | "
                     f"{r['mean_success']:.3f} |")
    lines += ["", *_methods_md(rep), *_params_md(rep), *_mint_md(rep)]
    return "\n".join(lines) + "\n"
