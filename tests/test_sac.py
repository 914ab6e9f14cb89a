import dataclasses

import numpy as np
import pytest
import torch

from mintrl import checkpoint
from mintrl.nn.functional import GOAL_KINDS
from mintrl.replay import ReplaySpec, TaskReplay
from mintrl.sac.config import PAPER_DEPTH, SACConfig
from mintrl.sac.learning import Batch, init_state, update
from mintrl.sac.presets import DOMAINS, parameter_table, preset, total_parameters
from tests.conftest import ALL_KINDS

OBS, ACT, K = 6, 2, 3


def _replay(goal_dim=0, seed=0):
    rb = TaskReplay(ReplaySpec(num_tasks=K, capacity=64, obs_dim=OBS, act_dim=ACT,
                               goal_dim=goal_dim), seed=seed)
    rng = np.random.default_rng(seed)
    for k in range(K):
        n = 40
        chunk = {"obs": rng.standard_normal((n, OBS)).astype(np.float32),
                 "action": rng.uniform(-1, 1, (n, ACT)).astype(np.float32),
                 "reward": rng.standard_normal(n).astype(np.float32),
                 "next_obs": rng.standard_normal((n, OBS)).astype(np.float32),
                 "terminated": rng.random(n) < 0.1}
        if goal_dim:
            chunk["goal"] = np.tile(rng.standard_normal(goal_dim).astype(np.float32), (n, 1))
        rb.insert(k, chunk)
    return rb


def _cfg(kind, **kw):
    return SACConfig(method=kind, hidden=16, depth=2, gen_hidden=8, task_embed=4,
                     batch_per_task=8, **kw)


@pytest.mark.parametrize("kind", ALL_KINDS)
def test_update_runs_and_changes_every_network(kind):
    goal_dim = 2 if kind in GOAL_KINDS else 0
    state = init_state(_cfg(kind), obs_dim=OBS, act_dim=ACT, num_tasks=K, goal_dim=goal_dim)
    rb = _replay(goal_dim)
    before = {n: p.detach().clone() for n, p in state.nets.named_parameters()}
    tasks = np.arange(K) if goal_dim else None
    state, metrics = update(state, Batch.from_replay(rb.sample(8, tasks), tasks))
    assert state.updates == 1
    assert set(metrics) >= {"critic", "actor", "alpha", "entropy"}
    assert all(np.isfinite(v) for v in metrics.values())
    changed = {n for n, p in state.nets.named_parameters() if not torch.equal(p, before[n])}
    for prefix in ("actor.", "q1.", "q2.", "q1_target.", "q2_target.", "log_alpha"):
        assert any(n.startswith(prefix) for n in changed), prefix


def test_per_task_temperature_moves_independently():
    state = init_state(_cfg("mint"), obs_dim=OBS, act_dim=ACT, num_tasks=K)
    rb = _replay()
    for _ in range(3):
        state, _ = update(state, Batch.from_replay(rb.sample(8, [0, 2]), np.array([0, 2])))
    alpha = state.nets.log_alpha.detach()
    assert alpha[1] == 0.0 and alpha[0] != 0.0 and alpha[2] != 0.0


def test_checkpoint_round_trip_gives_bit_identical_next_update(tmp_path):
    cfg = _cfg("mint")
    state = init_state(cfg, obs_dim=OBS, act_dim=ACT, num_tasks=K)
    rb = _replay()
    for _ in range(2):
        state, _ = update(state, Batch.from_replay(rb.sample(8)))
    path = checkpoint.save(tmp_path, state.updates,
                           {"sac": state.state_dict(), "replay": rb.state_dict(),
                            "counters": {"env_steps": 123}})
    assert path.name == "ckpt-000000000002.pt"
    assert not list(tmp_path.glob("*.tmp")) and not list(tmp_path.glob(".*.tmp"))
    state, m1 = update(state, Batch.from_replay(rb.sample(8)))
    after = {n: p.detach().clone() for n, p in state.nets.named_parameters()}

    torch.manual_seed(999)  # disturb the global RNG: restore must undo it
    np.random.seed(5)
    payload = checkpoint.load(checkpoint.latest(tmp_path))
    restored = init_state(dataclasses.replace(cfg, seed=77), obs_dim=OBS, act_dim=ACT, num_tasks=K)
    restored.load_state_dict(payload["sac"])
    rb2 = TaskReplay(rb.spec, seed=1234)
    rb2.load_state_dict(payload["replay"])
    assert restored.updates == 2 and payload["counters"]["env_steps"] == 123
    restored, m2 = update(restored, Batch.from_replay(rb2.sample(8)))
    assert m1 == m2
    for n, p in restored.nets.named_parameters():
        assert torch.equal(p, after[n]), n


def test_checkpoint_keep_and_torn_write(tmp_path):
    for u in range(5):
        checkpoint.save(tmp_path, u, {"x": u}, keep=2)
    assert [p.name for p in checkpoint.list_checkpoints(tmp_path)] == [
        "ckpt-000000000003.pt", "ckpt-000000000004.pt"]
    (tmp_path / ".ckpt-000000000009.pt.1.tmp").write_bytes(b"torn")
    assert checkpoint.latest(tmp_path).name == "ckpt-000000000004.pt"
    assert checkpoint.load(checkpoint.latest(tmp_path))["x"] == 4
    assert checkpoint.clean_temporaries(tmp_path) == 1
    (tmp_path / "ckpt-000000000010.pt").write_bytes(b"garbage")
    with pytest.raises(checkpoint.UnreadableCheckpoint, match="cannot be read"):
        checkpoint.load(tmp_path / "ckpt-000000000010.pt")
    torch.save({"x": 1}, tmp_path / "ckpt-000000000011.pt")  # a torch file, not ours
    with pytest.raises(checkpoint.UnreadableCheckpoint, match="not a mintrl checkpoint"):
        checkpoint.load(tmp_path / "ckpt-000000000011.pt")


@pytest.mark.parametrize(
    ("field", "value"),
    [("method", "nope"), ("depth", 0), ("hidden", -1), ("gamma", 1.5), ("batch_per_task", 0),
     ("tau", 0.0), ("compile_mode", "fast")])
def test_bad_sac_config(field, value):
    with pytest.raises(ValueError, match=field if field != "method" else "nope"):
        SACConfig(**{field: value})


def test_presets_follow_appendix_b():
    assert preset("mint", "MT10").hidden == 160 and preset("mint", "MT10").depth == 3
    assert preset("concat", "MT10").depth == 6 and preset("film", "MT50").hidden == 150
    assert preset("concat", "MT10", "same_depth").depth == 3
    with pytest.raises(ValueError, match="bogus"):
        preset("mint", "MT10", "bogus")


@pytest.mark.slow
def test_matched_preset_within_ten_percent():
    rows = parameter_table("MT10")
    matched = [r for r in rows if r["preset"] == "matched"]
    assert {r["method"] for r in matched} >= {"mint", "film", "concat", "concat_all", "multihead",
                                              "superposition", "independent"}
    for r in matched:
        if r["method"] in PAPER_DEPTH:  # the Mint kinds keep the paper's size
            assert (r["hidden"], r["depth"]) == (160, 3), r
        else:
            assert abs(r["ratio_to_mint"] - 1.0) <= 0.10, r
    ref = total_parameters(preset("mint", "MT10"), DOMAINS["MT10"])
    assert ref == next(r["parameters"] for r in rows if r["method"] == "mint")


@pytest.mark.slow
def test_matched_preset_keeps_the_mint_kinds_and_matches_pushing_to_goal_mint(monkeypatch):
    """``matched`` resizes the baselines only: the Mint kinds keep the paper's size (it used to
    shrink ``mint_hyper`` to width 87 and grow ``goal_mint`` to 492); on pushing the baselines
    are matched to goal-conditioned Mint, the network the paper compares them with."""
    from mintrl.sac import presets

    assert preset("mint_hyper", "MT10", "matched").hidden == 160
    push = presets.domain_for("push", 200)
    assert preset("goal_mint", push, "matched").hidden == 200
    push10 = presets.domain_for("push10", 10)
    ref_method, ref_dom = presets.reference(push10)
    assert ref_method == "goal_mint" and ref_dom.goal_dim == 4
    target = total_parameters(preset("goal_mint", ref_dom), ref_dom)
    independent = preset("independent", push10, "matched")
    assert abs(total_parameters(independent, push10) / target - 1) <= presets.TOLERANCE
    monkeypatch.setattr(presets, "TOLERANCE", 0.0)
    with pytest.raises(ValueError, match="more than 0% from mint's"):
        preset("film", "MT10", "matched")
