"""The update's optimiser steps from gradient tensors (``mintrl.sac.optim``) equal torch's
``Adam.step`` from ``param.grad``, whatever layout the gradients come in."""

import copy

import pytest
import torch
from torch import nn

from mintrl.sac import optim


def _params():
    g = torch.Generator().manual_seed(0)
    return [nn.Parameter(torch.randn(3, 5, 4, generator=g)), nn.Parameter(torch.randn(7, generator=g))]


def _grads(seed):
    g = torch.Generator().manual_seed(seed)
    # the first as a transposed view (what the gradient of a per-task matrix comes back as)
    return [torch.randn(3, 4, 5, generator=g).transpose(1, 2), torch.randn(7, generator=g)]


SETTINGS = [{}, {"weight_decay": 0.1}, {"maximize": True}, {"lr": torch.tensor(1e-2)},
            {"betas": (0.5, 0.9), "eps": 1e-3}]


@pytest.mark.parametrize("settings", SETTINGS, ids=["default", "weight_decay", "maximize",
                                                      "tensor_lr", "betas_eps"])
def test_fused_step_from_gradients_equals_adam_step(settings):
    _same_as_adam_step({"fused": True, "lr": 1e-2, **settings})


def test_other_optimisers_step_through_their_own_step():
    _same_as_adam_step({"foreach": True, "lr": 1e-2})  # no fused kernel: opt.step() with p.grad


def test_a_torch_without_the_fused_kernel_steps_through_adam_step(monkeypatch):
    monkeypatch.setattr(optim, "_FUSED_ADAM", None)
    monkeypatch.setattr(torch.optim.Adam, "step", _counted(torch.optim.Adam.step))
    _same_as_adam_step({"fused": True, "lr": 1e-2})
    assert _counted.calls == 2 * 4  # every step of both optimisers: no kernel called directly


def test_the_fused_kernel_is_called_directly_once_the_state_exists(monkeypatch):
    monkeypatch.setattr(torch.optim.Adam, "step", _counted(torch.optim.Adam.step))
    _same_as_adam_step({"fused": True, "lr": 1e-2})
    assert _counted.calls == 4 + 1  # torch's optimiser each step, mine only the first


def _counted(fn):
    _counted.calls = 0

    def wrapper(*args, **kwargs):
        _counted.calls += 1
        return fn(*args, **kwargs)
    return wrapper


def _same_as_adam_step(kw):
    mine, theirs = _params(), _params()
    opt_mine = torch.optim.Adam(mine, **kw)
    opt_theirs = torch.optim.Adam(theirs, **kw)
    for seed in range(4):  # the first step creates the state, the others use the kernel
        grads = _grads(seed)
        assert not grads[0].is_contiguous()
        optim.step(opt_mine, optim.like_params(grads, mine))
        for p, g in zip(theirs, grads, strict=True):
            p.grad = g.contiguous()  # as autograd lays out param.grad
        opt_theirs.step()
        for a, b in zip(mine, theirs, strict=True):
            torch.testing.assert_close(a, b, rtol=0, atol=0)
        assert all(p.grad is None for p in mine)
    state_mine, state_theirs = opt_mine.state_dict(), opt_theirs.state_dict()
    for i in range(2):
        for k in ("step", "exp_avg", "exp_avg_sq"):
            torch.testing.assert_close(state_mine["state"][i][k], state_theirs["state"][i][k])
    assert float(state_mine["state"][0]["step"]) == 4


def test_gradients_in_another_layout_are_laid_out_as_their_parameters():
    """The fused CPU kernel reads a gradient as laid out like its parameter: a transposed
    gradient passed as is would be applied to the wrong elements."""
    params = _params()
    grads = optim.like_params(_grads(0), params)
    assert [g.stride() for g in grads] == [p.stride() for p in params]
    torch.testing.assert_close(grads[0], _grads(0)[0])
    same = torch.randn(7)
    assert optim.like_params([same], [params[1]])[0] is same  # no copy when it fits


def test_step_checks_the_gradient_count():
    params = _params()
    opt = optim.adam(params, 1e-3)
    with pytest.raises(ValueError, match="1 gradients for 2 parameters"):
        optim.step(opt, [torch.zeros(7)])


def test_clipped_equals_clip_grad_norm():
    params = _params()
    grads = [g.contiguous() * 10 for g in _grads(1)]
    for p, g in zip(params, grads, strict=True):
        p.grad = g.clone()
    nn.utils.clip_grad_norm_(params, 1.0)
    out = optim.clipped(copy.deepcopy(grads), 1.0)
    for p, g in zip(params, out, strict=True):
        torch.testing.assert_close(g, p.grad)
    assert optim.clipped(grads, 0.0) is grads  # 0: no clipping
    small = [g / 1e4 for g in grads]
    torch.testing.assert_close(optim.clipped([g.clone() for g in small], 1.0), small)


def test_lazy_rows_are_bias_corrected_by_their_own_step_counts():
    """200 rows, 9 stepped per update with a constant unit gradient: plain Adam on a row moves
    it by the learning rate at every one of its steps. Bias-corrected by the parameter's step
    count instead, a row stepped in 1 of 22 updates moved by up to 3.8x the rate."""
    torch.manual_seed(0)
    lr, rows = 1e-2, 200
    param = nn.Parameter(torch.zeros(rows))
    opt = optim.adam([param], lr)
    g = torch.Generator().manual_seed(1)
    moves = []
    for _ in range(600):
        picked = torch.randperm(rows, generator=g)[:9]
        grad = torch.zeros(rows).index_fill_(0, picked, 1.0)
        before = param.detach().clone()
        with optim.only_rows(opt, picked):
            optim.step(opt, [grad])
        moved = before - param.detach()
        others = torch.ones(rows, dtype=torch.bool).index_fill_(0, picked, False)
        assert torch.equal(moved[others], torch.zeros(int(others.sum())))  # the rest stay
        moves.append(moved[picked] / lr)
    moves = torch.cat(moves)
    assert torch.allclose(moves, torch.ones_like(moves), rtol=1e-4), (moves.min(), moves.max())
    counts = opt.state[param]["row_step"]
    assert counts.sum() == 600 * 9 and opt.state[param]["step"] == 600
    again = optim.adam([nn.Parameter(param.detach().clone())], lr)  # a checkpoint keeps them
    again.load_state_dict(copy.deepcopy(opt.state_dict()))
    assert torch.equal(again.state[again.param_groups[0]["params"][0]]["row_step"], counts)
