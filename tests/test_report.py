"""``mintrl report`` on synthetic eval logs and snapshots; the statistics it uses."""

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from mintrl import analysis, report, stats, wire
from mintrl.nn import make_net

TASKS = ["reach-v3", "push-v3", "button-press-topdown-v3#2", "button-press-topdown-v3"]


def test_trim_mean_and_iqm_match_definitions():
    x = np.array([0.0, 1, 2, 3, 4, 5, 6, 100])  # drop int(0.25 * 8) = 2 from each end
    assert stats.trim_mean(x) == pytest.approx(np.mean([2, 3, 4, 5]))
    scores = np.array([[0.0, 0.2, 1.0], [0.4, 0.6, 0.8]])  # 6 values: drop 1 each side
    assert stats.iqm(scores) == pytest.approx(np.mean([0.2, 0.4, 0.6, 0.8]))
    assert stats.mean_score(scores) == pytest.approx(0.5)


def test_bootstrap_ci_brackets_and_degenerates():
    rng = np.random.default_rng(1)
    s = rng.random((5, 7, 4))  # seeds, steps, tasks
    for fn, strat in ((stats.mean_score, False), (stats.iqm, True)):
        low, high = stats.bootstrap_ci(s, fn, stratified=strat, reps=500)
        point = fn(np.moveaxis(s, 0, -2))
        assert low.shape == high.shape == (7,)
        assert np.all(low <= point + 1e-12) and np.all(point <= high + 1e-12)
        assert np.all(high - low > 0)
    same = np.repeat(s[:1], 4, axis=0)  # every seed identical: no uncertainty over seeds
    low, high = stats.bootstrap_ci(same, stats.iqm, stratified=True, reps=200)
    np.testing.assert_allclose(low, high)


def test_align_interpolates_on_the_common_range():
    a = {"steps": [0, 100, 200], "success": [[0.0], [1.0], [1.0]]}
    b = {"steps": [50, 150, 250], "success": [[0.0], [0.5], [1.0]]}
    grid, s = stats.align([a, b], ["t"])
    np.testing.assert_array_equal(grid, [50, 100, 150, 200])
    np.testing.assert_allclose(s[0, :, 0], [0.5, 1.0, 1.0, 1.0])
    np.testing.assert_allclose(s[1, :, 0], [0.0, 0.25, 0.5, 0.75])


def test_align_takes_nearly_equal_steps_of_two_seeds_as_one():
    a = {"steps": [0, 1000, 2000, 3000], "success": [[0.0], [0.2], [0.4], [0.6]]}
    b = {"steps": [0, 1010, 1995, 3000], "success": [[0.0], [0.1], [0.3], [0.5]]}
    grid, s = stats.align([a, b], ["t"])
    np.testing.assert_array_equal(grid, [0, 1010, 2000, 3000])
    np.testing.assert_allclose(s[0, :, 0], [0.0, 0.202, 0.4, 0.6])
    np.testing.assert_allclose(s[1, :, 0], [0.0, 0.1, 0.3 + 0.2 * 5 / 1005, 0.5])


def _curve(method, seed, i, n):
    """A rising success curve per task; mint learns faster than concat."""
    rate = (1.0 if method == "mint" else 0.5) * (i + 1) / n
    return {t: float(np.clip(rate * (1 - 0.1 * k) + 0.05 * seed, 0, 1)) for k, t in
            enumerate(TASKS)}


def _snapshot(run_dir, version, env_steps, seed):
    torch.manual_seed(seed + version)
    net = make_net("mint", 39, 8, len(TASKS), 8, 1, seed=seed)
    tensors = net.export()
    for name in ("M0", "M1"):  # tasks move away from I; the duplicates nearly together
        d = tensors[name].shape[1]
        shift = np.random.default_rng(version).normal(0, 0.01, (len(TASKS), d, d))
        shift[2] = shift[3] + 0.001
        tensors[name] = (tensors[name] + shift * version / 100).astype(np.float32)
    msg = wire.Params(run="r", version=version, net=net.net_spec() | {"act_dim": 4},
                      tensors=tensors, env_steps=env_steps,
                      run_info={"suite": "custom", "tasks": TASKS, "seed": seed})
    path = run_dir / "snapshots" / f"{version:012d}.msgpack"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(msg.encode())


def synthetic_experiment(root, n=8):
    for method in ("mint", "concat"):
        for seed in (0, 1):
            run = root / f"{method}-s{seed}"
            run.mkdir(parents=True)
            lines = []
            for i in range(n):
                steps = (i + 1) * 1000 + 37 * seed  # seeds evaluate at different steps
                succ = _curve(method, seed, i, n)
                lines.append(json.dumps({
                    "v": 1, "kind": "eval", "run": run.name, "version": (i + 1) * 500,
                    "env_steps": steps, "episodes_per_task": 50, "success": succ,
                    "returns": {t: 10.0 * v for t, v in succ.items()},
                    "mean_success": float(np.mean(list(succ.values()))), "time": 1e9 + i,
                    "max_steps": 500, "reward_function_version": "v2"}))
                if method == "mint" and i % 3 == 0:
                    _snapshot(run, (i + 1) * 500, steps, seed)
            (run / "eval.jsonl").write_text("\n".join(lines) + "\n")
            if method == "mint":  # concat runs are identified from their names
                (run / "run.json").write_text(json.dumps(
                    {"method": "mint", "seed": seed, "preset": "paper", "suite": "custom"}))


def assert_png(path, min_size=(600, 250)):
    from PIL import Image

    img = Image.open(path)
    assert img.size[0] >= min_size[0] and img.size[1] >= min_size[1], img.size
    px = np.asarray(img.convert("RGB"), dtype=np.int16)
    ink = (np.abs(px - 255).sum(axis=-1) > 60).mean()  # fraction of pixels that are not white
    assert 0.02 < ink < 0.9, ink
    assert len(np.unique(px.reshape(-1, 3), axis=0)) > 20  # lines, bands, text: many colours


def test_report_on_synthetic_experiment(tmp_path, capsys):
    synthetic_experiment(tmp_path / "exp")
    out = tmp_path / "out"
    assert report.main([str(tmp_path / "exp"), "--out", str(out)]) == 0
    assert "summary.md" in capsys.readouterr().out
    assert_png(out / "curves.png")
    assert (out / "curves.svg").read_text().lstrip().startswith("<?xml")
    md = (out / "summary.md").read_text()
    rep = json.loads((out / "summary.json").read_text())
    # protocol from the eval lines
    assert "50 episodes per task" in md and "at most 500 steps" in md and "Reward function: v2" in md
    # grouping: method and seed from run.json (mint) and from the run name (concat)
    assert set(rep["methods"]) == {"mint", "concat"}
    assert rep["methods"]["concat"]["seeds"] == [0, 1] and rep["methods"]["mint"]["seeds"] == [0, 1]
    mint, concat = rep["methods"]["mint"], rep["methods"]["concat"]
    # common grid: from the later first eval (1037) to the earlier last one (8000)
    assert mint["steps"][0] == 1037 and mint["steps"][-1] == 8000
    assert mint["final_mean"] > concat["final_mean"]
    final = np.mean([[_curve("mint", s, 7, 8)[t] for t in TASKS] for s in (0, 1)], axis=0)
    assert mint["final_success"] == pytest.approx(dict(zip(TASKS, final, strict=True)))
    assert mint["final_iqm"] == pytest.approx(stats.iqm(np.array(
        [[_curve("mint", s, 7, 8)[t] for t in TASKS] for s in (0, 1)])))
    band = mint["curve"]["iqm"]
    assert all(lo <= v + 1e-9 <= hi + 2e-9 for lo, v, hi in zip(band["low"], band["value"],
                                                              band["high"], strict=True))
    assert "| reach-v3 |" in md and "| **IQM** |" in md and "mean success [95% CI]" in md
    # parameter counts: exact actor size from the snapshot, actor + critics from the presets
    p = mint["parameters"]
    assert p["hidden"] == 8 and p["depth"] == 1 and p["actor"] > 0 and p["actor_critics"] > p["actor"]
    assert concat["parameters"] == {}  # no snapshot: unknown, shown as n/a
    # Mint analyses: layer sharing over snapshots, the duplicate analysis (tasks hold a copy)
    assert_png(out / "sharing_mint.png", (500, 250))
    assert_png(out / "duplicate_l1_mint.png", (500, 250))
    dup = mint["mint"]["duplicate"]
    assert dup["seeds"] == 2 and all(v > 0 for v in dup["percent"]["overall"].values())
    per_seed = []  # every figure is the mean of the seeds' own
    for r in rep["runs"]:
        if r["method"] == "mint":
            snap = analysis.load_snapshot(analysis.snapshot_paths(Path(r["path"]))[-1])
            per_seed.append(analysis.duplicate_analysis(analysis.mint_layers(snap.tensors),
                                                        snap.tasks))
    assert len(per_seed) == 2
    for field in ("percent", "distance", "cosine"):
        for la, row in dup[field].items():
            for t, v in row.items():
                assert v == pytest.approx(np.mean([getattr(a, field)[la][t] for a in per_seed]))
    assert dup["baseline"] == pytest.approx({la: np.mean([a.baseline[la] for a in per_seed])
                                             for la in dup["baseline"]})
    assert dup["baseline_cosine"] == pytest.approx(
        {la: np.mean([a.baseline_cosine[la] for a in per_seed]) for la in dup["baseline_cosine"]})
    assert "## Duplicate-task analysis" in md and "## Mint layer sharing" in md
    assert dup["cosine_table"] in md and "unrelated moves: within" in dup["cosine_table"]


def test_single_run_without_metadata(tmp_path):
    run = tmp_path / "somerun"
    run.mkdir()
    evals = [{"run": "somerun", "version": v, "env_steps": v * 10, "episodes_per_task": 10,
              "success": {"reach-v3": v / 4}, "returns": {"reach-v3": 1.0},
              "mean_success": v / 4, "time": 0.0} for v in (1, 2, 3, 4)]
    (run / "eval.jsonl").write_text("".join(json.dumps(e) + "\n" for e in evals))
    md = report.write([run], tmp_path / "r").read_text()
    assert "Reward function: not recorded" in md and "| somerun | ? | 0 |" in md
    assert_png(tmp_path / "r" / "curves.png")


def test_a_resumed_run_drops_the_evaluations_of_its_abandoned_versions(tmp_path):
    """The learner crashed after evaluations 5000 and 6000 and resumed from its checkpoint of
    update 4500: the curve follows the run that went on, not the parameters it discarded."""
    run = tmp_path / "resumed"
    run.mkdir()

    def line(version, steps, s):
        return json.dumps({"run": "resumed", "version": version, "env_steps": steps,
                           "episodes_per_task": 1, "success": {"reach-v3": s},
                           "returns": {"reach-v3": 1.0}, "mean_success": s, "time": 0.0})

    log = [line(4000, 40_000, 0.2), line(5000, 50_000, 0.5), line(6000, 70_000, 0.9),
           line(5000, 50_400, 0.1), line(6000, 70_400, 0.3), line(7000, 80_000, 0.4)]
    (run / "eval.jsonl").write_text("\n".join(log) + "\n")
    got = report.load_run(run).evals
    assert [(e["version"], e["mean_success"]) for e in got] == [(4000, 0.2), (5000, 0.1),
                                                                 (6000, 0.3), (7000, 0.4)]
    # resumed from 4500 again, and past 7000 (evaluated at 7500) before anything of it was:
    # fewer env steps than the abandoned lines say
    (run / "eval.jsonl").write_text("\n".join([*log, line(7500, 76_000, 0.6)]) + "\n")
    got = report.load_run(run).evals
    assert [(e["version"], e["mean_success"]) for e in got] == [(4000, 0.2), (5000, 0.1),
                                                                 (6000, 0.3), (7500, 0.6)]


def test_grouping_labels_presets_and_suites_only_where_they_differ(tmp_path):
    def run(name, **meta):
        return report.Run(path=tmp_path / name, method=meta.get("method", "mint"), seed=0,
                          meta=meta, evals=[], net=None)

    same = report.group([run("a", method="mint", preset="paper"), run("b", method="concat")])
    assert set(same) == {"mint", "concat"}
    mixed = report.group([run("a", method="mint", preset="paper", suite="MT10"),
                          run("b", method="mint", preset="matched", suite="MT10")])
    assert set(mixed) == {"mint/paper", "mint/matched"}


def test_discover_skips_hidden_attempts(tmp_path):
    for d in ("exp/a", "exp/.attempts/a-old", "exp/b/deeper"):
        (tmp_path / d).mkdir(parents=True)
        (tmp_path / d / "eval.jsonl").write_text("")
    found = report.discover([tmp_path / "exp"])
    assert found == [tmp_path / "exp/a", tmp_path / "exp/b/deeper"]
    assert report.discover([tmp_path / "exp/a"]) == [tmp_path / "exp/a"]


def test_summary_table_rows_are_spread_over_env_steps():
    from mintrl.report_md import _table_points

    # unevenly spaced grid steps: evenly spaced indices would pick neighbours
    steps = np.array([0, 10, 3000, 3010, 6000, 6020, 9000, 9005, 12000, 12010, 15000.0])
    rows = steps[_table_points(steps)]
    assert rows.tolist() == [0, 3000, 6000, 9000, 12000, 15000]
    assert _table_points(np.array([5.0])) == [0]


def test_a_torn_jsonl_line_is_skipped_not_fatal(tmp_path, capsys):
    from mintrl.plots import read_jsonl

    path = tmp_path / "eval.jsonl"
    path.write_text('{"version": 1}\n{"version": 2, "succ\n\n[1, 2]\n{"version": 3}\n')
    assert read_jsonl(path) == [{"version": 1}, {"version": 3}]
    err = capsys.readouterr().err
    assert "eval.jsonl:2: not a JSON object" in err and "eval.jsonl:4:" in err


@pytest.mark.parametrize("damage", ["manifest not JSON", "manifest a list", "seed not a number",
                                    "eval.jsonl binary", "snapshot garbage", "snapshot not mint"])
def test_a_damaged_run_is_skipped_with_its_file_named_and_the_others_reported(tmp_path, capsys,
                                                                                damage):
    """A run.json that was not JSON, a binary eval.jsonl or a snapshot of random bytes ended
    the whole report with a traceback."""
    synthetic_experiment(tmp_path / "exp")
    bad = tmp_path / "exp" / "mint-s1"
    if damage == "manifest not JSON":
        (bad / "run.json").write_text("{torn")
    elif damage == "manifest a list":
        (bad / "run.json").write_text("[1, 2]")
    elif damage == "seed not a number":
        (bad / "run.json").write_text(json.dumps({"method": "mint", "seed": "abc"}))
    elif damage == "eval.jsonl binary":
        (bad / "eval.jsonl").write_bytes(bytes(range(256)) * 10)
    else:
        newest = analysis.snapshot_paths(bad)[-1]
        if damage == "snapshot garbage":
            newest.write_bytes(np.random.default_rng(0).bytes(4096))
        else:  # a concat network's snapshot where Mint's was
            net = make_net("concat", 39, 8, len(TASKS), 8, 1)
            newest.write_bytes(wire.Params(
                run="r", version=1, net=net.net_spec() | {"act_dim": 4}, tensors=net.export(),
                run_info={"suite": "custom", "tasks": TASKS, "seed": 1}).encode())
    md = report.write([tmp_path / "exp"], tmp_path / "out").read_text()
    err = capsys.readouterr().err
    assert "mintrl report: warning: " in err and "skipped" in err and "Traceback" not in err
    assert "| concat-s0 |" in md and "| mint-s0 |" in md


def test_evaluation_lines_without_usable_figures_are_dropped(tmp_path, capsys):
    run = tmp_path / "r1"
    run.mkdir()
    good = {"version": 1, "env_steps": 10, "success": {"reach-v3": 0.5}, "mean_success": 0.5}
    lines = [good, {**good, "version": 2, "success": {"reach-v3": float("nan")}},
             {**good, "version": 3, "success": {"reach-v3": 7.5}},
             {**good, "version": "x"}, {**good, "version": 5, "env_steps": "10"},
             {**good, "version": 6, "success": [0.5]}, {**good, "version": 7, "env_steps": 20}]
    (run / "eval.jsonl").write_text("".join(json.dumps(e) + "\n" for e in lines))
    loaded = report.load_run(run)
    assert [e["version"] for e in loaded.evals] == [1, 7]
    assert "5 lines without integer version" in capsys.readouterr().err


def test_report_cli_refuses_a_missing_target_or_a_file_as_out(tmp_path, capsys):
    synthetic_experiment(tmp_path / "exp")
    (tmp_path / "file").write_text("x")
    for argv, needle in (([str(tmp_path / "nope")], "not a directory"), ([""], "not a directory"),
                         ([str(tmp_path / "exp"), "--out", str(tmp_path / "file")],
                          "is not a directory")):
        with pytest.raises(SystemExit) as info:
            report.main(argv)
        assert info.value.code == 2 and needle in capsys.readouterr().err
    assert not (tmp_path / "nope").exists()
