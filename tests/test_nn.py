import numpy as np
import pytest
import torch

from mintrl.nn import make_net
from mintrl.nn.functional import GOAL_KINDS, KINDS
from tests.conftest import ALL_KINDS, TASK_KINDS
from tests.helpers import GOAL_DIM, build, conditions, randomize


@pytest.mark.parametrize("kind", ALL_KINDS)
def test_shapes_and_parameter_split(kind):
    net = build(kind)
    x = torch.randn(11, 7)
    y = net(x, conditions(kind, 11))
    assert y.shape == (11, 5)
    shared = {id(p) for p in net.shared_parameters()}
    task = {id(p) for p in net.task_parameters()}
    assert not shared & task
    assert shared | task == {id(p) for p in net.parameters()}
    if kind == "independent":
        assert not shared
    if kind in ("mint", "film", "multihead", "independent", "concat", "concat_all"):
        assert task


def test_kinds_registry_complete():
    assert set(KINDS) == set(ALL_KINDS)


@pytest.mark.parametrize("kind", ["mint", "mint_hyper", "goal_mint"])
def test_mint_identity_init_equals_plain_mlp(kind):
    """M = I, beta = 0 at init: the network is the plain shared MLP on x."""
    net = build(kind)
    plain = build("concat")
    with torch.no_grad():
        for name in ["W1", "b1", "W2", "b2", "Wout", "bout"]:
            plain.params[name].copy_(net.params[name])
        plain.params["e1"].zero_()
    x = torch.randn(9, 7)
    cond = conditions(kind, 9)
    expected = plain(x, torch.zeros(9, dtype=torch.int64))
    torch.testing.assert_close(net(x, cond), expected, rtol=1e-5, atol=1e-6)
    for m_name in [n for n in net.params if n.startswith("M")]:
        eye = torch.eye(net.params[m_name].shape[-1])
        assert torch.equal(net.params[m_name], eye.expand_as(net.params[m_name]))


@pytest.mark.parametrize("kind", ALL_KINDS)
def test_mixed_order_equals_grouped(kind):
    net = randomize(build(kind))
    k, b = 4, 6
    xg = torch.randn(k, b, 7)
    if kind in GOAL_KINDS:
        cond = torch.randn(k, GOAL_DIM)
        per_row = cond[:, None, :].expand(k, b, GOAL_DIM).reshape(-1, GOAL_DIM)
    else:
        cond = None
        per_row = torch.arange(k).repeat_interleave(b)
    grouped = net.forward_grouped(xg, cond).reshape(k * b, -1)
    perm = torch.randperm(k * b)
    mixed = net(xg.reshape(k * b, 7)[perm], per_row[perm])
    torch.testing.assert_close(mixed, grouped[perm], rtol=1e-5, atol=1e-5)
    # each task alone gives the same rows as the big batch
    rows = torch.nonzero(per_row[perm] == per_row[perm][0]).squeeze(1) if kind not in GOAL_KINDS \
        else torch.nonzero((per_row[perm] == per_row[perm][0]).all(1)).squeeze(1)
    alone = net(xg.reshape(k * b, 7)[perm][rows], per_row[perm][rows])
    torch.testing.assert_close(alone, grouped[perm][rows], rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("kind", TASK_KINDS)
def test_grouped_subset_of_tasks(kind):
    net = randomize(build(kind))
    xg = torch.randn(2, 3, 7)
    tasks = torch.tensor([3, 1])
    sub = net.forward_grouped(xg, tasks)
    full = net(xg.reshape(6, 7), tasks.repeat_interleave(3)).reshape(2, 3, -1)
    torch.testing.assert_close(sub, full, rtol=1e-5, atol=1e-5)


def test_tasks_are_distinct_after_training_signal():
    net = randomize(build("mint"))
    x = torch.randn(1, 7).expand(4, 7)
    y = net(x, torch.arange(4))
    assert not torch.allclose(y[0], y[1])


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (dict(kind="nope"), "nope"),
        (dict(depth=0), "depth"),
        (dict(hidden=-3), "hidden"),
        (dict(num_tasks=0), "num_tasks"),
        (dict(kind="goal_mint", goal_dim=0), "goal_dim"),
    ],
)
def test_bad_configuration_errors(args, needle):
    full = dict(kind="mint", in_dim=7, out_dim=5, num_tasks=4, hidden=16, depth=2)
    full.update(args)
    with pytest.raises(ValueError, match=needle):
        make_net(**full)


def test_bad_inputs_errors():
    net = build("mint")
    with pytest.raises(ValueError, match="out of range"):
        net(torch.randn(3, 7), torch.tensor([0, 4, 1]))
    with pytest.raises(ValueError, match="-1"):
        net(torch.randn(3, 7), torch.tensor([0, -1, 1]))
    with pytest.raises(ValueError, match="shape"):
        net(torch.randn(3, 6), torch.tensor([0, 1, 1]))
    with pytest.raises(ValueError, match="int64"):
        net(torch.randn(3, 7), torch.tensor([0.0, 1.0, 1.0]))
    with pytest.raises(ValueError, match="all 4 task groups"):
        net.forward_grouped(torch.randn(3, 2, 7))


def test_superposition_rotations_fixed_orthogonal():
    net = build("superposition")
    r = net.R1
    eye = torch.eye(r.shape[-1]).expand_as(r)
    torch.testing.assert_close(r @ r.transpose(-1, -2), eye, atol=1e-5, rtol=0)
    assert not any(p is r for p in net.parameters())
    assert not torch.allclose(r[0], r[1])


def test_independent_tasks_do_not_interact():
    net = build("independent")
    x = torch.randn(8, 7)
    t = torch.tensor([0, 1, 2, 3, 0, 1, 2, 3])
    before = net(x, t)
    with torch.no_grad():
        net.params["W1"][1].add_(1.0)
    after = net(x, t)
    same = t != 1
    torch.testing.assert_close(after[same], before[same])
    assert not torch.allclose(after[~same], before[~same])


def test_export_is_numpy_float32():
    net = build("mint")
    exported = net.export()
    assert all(isinstance(v, np.ndarray) and v.dtype == np.float32 for v in exported.values())
    assert set(exported) == set(net.params)
