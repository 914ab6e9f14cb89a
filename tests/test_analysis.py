"""The Mint-layer analyses on constructed matrices with known answers (paper figure 4 left)."""

import numpy as np
import pytest

from mintrl import analysis, wire

REF, DUP = "button-press-topdown-v3", "button-press-topdown-v3#2"
NAMES = ["reach-v3", "push-v3", DUP, REF]


def bump(d, entry, value):
    m = np.eye(d)
    m[entry] += value
    return m


def constructed(d=3):
    """M0/M1 for reach, push, the copy and the original, with known ℓ1 distances to REF = I."""
    eye = np.eye(d)
    m0 = np.stack([bump(d, (0, 0), 0.2), bump(d, (1, 2), -0.1), bump(d, (0, 0), 0.1), eye])
    m1 = np.stack([bump(d, (2, 2), 0.3), bump(d, (0, 1), 0.6), bump(d, (1, 1), -0.2), eye])
    return {"M0": m0, "M1": m1}


def test_duplicate_analysis_known_answer():
    res = analysis.duplicate_analysis(constructed(), NAMES)
    assert (res.reference, res.duplicate) == (REF, DUP)
    assert res.tasks == ("reach-v3", "push-v3")
    assert res.layers == ("M0", "M1", "overall")
    assert res.baseline == pytest.approx({"M0": 0.1, "M1": 0.2, "overall": 0.3})
    assert res.distance["M0"] == pytest.approx({"reach-v3": 0.2, "push-v3": 0.1})
    # 100 (d(R, Ti) - d(R, D)) / d(R, D), per layer and over all layers together
    assert res.percent["M0"] == pytest.approx({"reach-v3": 100.0, "push-v3": 0.0})
    assert res.percent["M1"] == pytest.approx({"reach-v3": 50.0, "push-v3": 200.0})
    assert res.percent["overall"] == pytest.approx({"reach-v3": 200 / 3, "push-v3": 400 / 3})
    table = res.table()
    assert "| reach-v3 | +100.0% | +50.0% | +66.7% |" in table
    assert "| push-v3 | +0.0% | +200.0% | +133.3% |" in table


def test_duplicate_cosine_of_moves_known_answer():
    # moves from I with known cosines to the reference's: the copy 45 degrees, reach unrelated,
    # push opposite; in M1 every move is the M0 move's pattern doubled (cosines the same)
    def moved(*entries):
        m = np.eye(2)
        for (i, j), v in entries:
            m[i, j] += v
        return m
    ref, dup = moved(((0, 0), 1.0)), moved(((0, 0), 1.0), ((0, 1), 1.0))
    reach, push = moved(((1, 1), 1.0)), moved(((0, 0), -1.0))
    m0 = np.stack([reach, push, dup, ref])
    m1 = np.eye(2) + 2.0 * (m0 - np.eye(2))
    res = analysis.duplicate_analysis({"M0": m0, "M1": m1}, NAMES)
    for la in ("M0", "M1", "overall"):
        assert res.baseline_cosine[la] == pytest.approx(2 ** -0.5)
        assert res.cosine[la] == pytest.approx({"reach-v3": 0.0, "push-v3": -1.0})
    assert res.null_cosine == pytest.approx({"M0": 1.0, "M1": 1.0, "overall": 2 / 8 ** 0.5})
    table = res.cosine_table()
    assert f"| **{DUP}** | +0.707 | +0.707 | +0.707 |" in table
    assert "| push-v3 | -1.000 | -1.000 | -1.000 |" in table
    assert "| *unrelated moves: within ±* | +1.000 | +1.000 | +0.707 |" in table
    # a map that never moved has no direction: nan, not a number that looks like a finding
    assert np.isnan(analysis.duplicate_analysis(constructed(), NAMES).baseline_cosine["M0"])


def test_unrelated_moves_stay_inside_the_null_bound():
    # what the bound is for: independent random moves of paper-size maps (noise among them)
    rng = np.random.default_rng(0)
    m = np.eye(160) + 0.03 * rng.standard_normal((4, 160, 160))
    res = analysis.duplicate_analysis({"M1": m}, NAMES)
    assert abs(res.baseline_cosine["M1"]) < res.null_cosine["M1"] == pytest.approx(2 / 160)
    assert all(abs(c) < res.null_cosine["M1"] for c in res.cosine["M1"].values())
    # a shared component of a third of the move stands far above it
    shared = 0.03 * rng.standard_normal((160, 160))
    m[2:] = np.eye(160) + shared + 0.03 * rng.standard_normal((2, 160, 160)) * 2 ** 0.5
    assert analysis.duplicate_analysis({"M1": m}, NAMES).baseline_cosine["M1"] > 0.3


def test_duplicate_analysis_explicit_pair_and_errors():
    res = analysis.duplicate_analysis(constructed(), NAMES, reference=DUP, duplicate=REF)
    # from the copy (bump 0.1 at (0, 0)): reach (bump 0.2 there) is 0.1 away, as far as the original
    assert res.reference == DUP and res.percent["M0"]["reach-v3"] == pytest.approx(0.0)
    assert res.percent["M0"]["push-v3"] == pytest.approx(100.0)
    with pytest.raises(ValueError, match="no duplicated task"):
        analysis.duplicate_analysis(constructed(), ["reach-v3", "push-v3", "pick-place-v3", REF])
    with pytest.raises(ValueError, match="tasks"):
        analysis.duplicate_analysis(constructed(), NAMES[:3], REF, DUP)
    same = {"M0": np.stack([np.eye(2)] * 4)}
    assert np.isnan(analysis.duplicate_analysis(same, NAMES).percent["M0"]["push-v3"])


def test_mint_layers_order_and_checks():
    t = {"M10": np.zeros((2, 3, 3)), "M2": np.zeros((2, 4, 4)), "beta0": np.zeros((2, 3)),
         "W1": np.zeros((4, 3))}
    assert list(analysis.mint_layers(t)) == ["M2", "M10"]
    with pytest.raises(ValueError, match="not a 'mint' network"):
        analysis.mint_layers({"W1": np.zeros((3, 3))})
    with pytest.raises(ValueError, match="tasks, d, d"):
        analysis.mint_layers({"M0": np.zeros((2, 3, 4))})


def test_layer_sharing_known_answer():
    e = np.array([[0.4, 0.0], [0.0, -0.4]])  # ||E||_1 = 0.8, per entry 0.2
    layers = {
        "M0": np.stack([np.eye(2) + e, np.eye(2) + e]),   # both tasks moved the same way
        "M1": np.stack([np.eye(2) + e, np.eye(2) - e]),   # opposite ways: mean is I
        "M2": np.stack([np.eye(2), np.eye(2)]),           # never moved
    }
    res = analysis.layer_sharing(layers, ["a", "b"])
    np.testing.assert_allclose(res.from_mean, [[0, 0], [0.2, 0.2], [0, 0]])
    np.testing.assert_allclose(res.from_identity, [[0.2, 0.2], [0.2, 0.2], [0, 0]])
    np.testing.assert_allclose(res.specific, [[0, 0], [1, 1], [0, 0]])
    assert res.summary()["M1"] == pytest.approx({"from_mean": 0.2, "from_identity": 0.2,
                                                 "specific": 1.0})
    assert "| a | 0.0000 / 0.2000 (0.00) | 0.2000 / 0.2000 (1.00) |" in res.table()


def test_layer_sharing_of_independent_changes_is_sqrt_of_k_minus_1_over_k():
    """The reference value of the task-specific share: independent changes of K tasks."""
    rng = np.random.default_rng(0)
    for k in (3, 10):
        m = np.eye(32) + 0.01 * rng.standard_normal((k, 32, 32))
        res = analysis.layer_sharing({"M0": m}, [f"t{i}" for i in range(k)])
        assert res.independent == pytest.approx(np.sqrt((k - 1) / k))
        assert res.summary()["M0"]["specific"] == pytest.approx(res.independent, rel=0.03)


def test_the_layer_summary_is_the_share_of_the_total_change():
    """Two tasks moved alike, a third barely: its own share is far above 1 (the others'
    changes make its distance from the mean), and the mean of the tasks' shares read 22 for a
    layer mostly shared. The summary is the ratio of the task-means: 2/3."""
    e = np.zeros((3, 3))
    e[0, 0] = 0.9
    m = np.stack([np.eye(3) + e, np.eye(3) + e, np.eye(3) + 0.01 * e])
    res = analysis.layer_sharing({"M0": m}, ["a", "b", "still"])
    assert res.specific[0, 2] > 10 and res.specific[0].mean() > 20
    s = res.summary()["M0"]
    assert s["specific"] == pytest.approx(s["from_mean"] / s["from_identity"])
    assert s["specific"] == pytest.approx(2 / 3, rel=0.02)


def test_layer_sharing_normalises_by_width():
    """A d x d layer whose every entry moved by c reads c, whatever d."""
    for d in (3, 7):
        m = np.stack([np.eye(d) + 0.05, np.eye(d) - 0.05])
        res = analysis.layer_sharing({"M0": m}, ["a", "b"])
        np.testing.assert_allclose(res.from_identity, [[0.05, 0.05]])
        np.testing.assert_allclose(res.from_mean, [[0.05, 0.05]])


def write_snapshot(run_dir, version, tensors, names, env_steps=0):
    net = {"kind": "mint", "in_dim": 3, "out_dim": 2, "num_tasks": len(names), "hidden": 3,
           "depth": 1}
    msg = wire.Params(run="r", version=version, net=net,
                      tensors={k: v.astype(np.float32) for k, v in tensors.items()},
                      env_steps=env_steps, run_info={"suite": "custom", "tasks": names, "seed": 0})
    path = run_dir / "snapshots" / f"{version:012d}.msgpack"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(msg.encode())
    return path


def test_cli_on_snapshots(tmp_path, capsys):
    from PIL import Image

    write_snapshot(tmp_path, 5, {"M0": np.stack([np.eye(3)] * 4), "M1": np.stack([np.eye(3)] * 4)},
                   NAMES)
    write_snapshot(tmp_path, 10, constructed(), NAMES, env_steps=1234)
    assert analysis.main(["duplicate", str(tmp_path), "--out", str(tmp_path / "fig")]) == 0
    out = capsys.readouterr().out
    assert "version 10, 1234 env steps" in out and "| push-v3 | +0.0% | +200.0% | +133.3% |" in out
    png = Image.open(tmp_path / "fig" / "duplicate_l1.png")
    assert png.size[0] > 300 and png.size[1] > 200
    assert (tmp_path / "fig" / "duplicate_l1.svg").stat().st_size > 1000
    assert analysis.main(["sharing", str(tmp_path / "snapshots" / "000000000005.msgpack")]) == 0
    assert "| reach-v3 | 0.0000 / 0.0000 (0.00) |" in capsys.readouterr().out


@pytest.mark.parametrize(("argv", "needle"), [
    (["duplicate", "{d}", "--reference", "reach-v3"], "--reference and --duplicate go together"),
    (["duplicate", "{d}", "--reference", "nope", "--duplicate", "push-v3"],
     "task 'nope' is not one of the snapshot's"),
    (["duplicate", "{d}", "--reference", "push-v3", "--duplicate", "push-v3"], "must be two tasks"),
    (["duplicate", "{d}/missing"], "no such run directory or snapshot"),
    (["duplicate", ""], "no such run directory or snapshot"),
    (["sharing", "{d}", "--follow", "inf"], "--follow must be >= 0 and finite"),
    (["sharing", "{d}/snapshots/000000000007.msgpack"], "{d}/snapshots/000000000007.msgpack: "),
])
def test_cli_refuses_bad_arguments_and_unreadable_snapshots(tmp_path, capsys, argv, needle):
    """Before: --reference alone was ignored, two unknown names said "'nope' is not in list",
    --follow inf was an OverflowError traceback, a garbage snapshot a bare decode error."""
    write_snapshot(tmp_path, 10, constructed(), NAMES)
    (tmp_path / "snapshots" / "000000000007.msgpack").write_bytes(b"\x93garbage")
    args = [a.format(d=tmp_path) for a in argv]
    try:
        code = analysis.main(args)
    except SystemExit as e:
        code = e.code
    assert code == 2
    assert needle.format(d=tmp_path) in capsys.readouterr().err
