"""The paper's Theorem 1 as an experiment.

Shared weights are frozen at random (invertible) values; only the task parameters are trained to
fit a different random MLP per task. Mint can represent every per-task MLP of its shape (Lemma 1);
FiLM and a one-hot task indicator concatenated to each layer's input (``concat_all``, Lemma 2(b))
cannot represent every one: under the same budget Mint fits far better than both. ``concat`` (the
one-hot on the input only) is weaker still. Independent networks, which have only task
parameters, fit too.
"""

import pytest
import torch

from mintrl.nn import make_net

DIM, OUT, K, DEPTH, N = 8, 4, 4, 2, 512


def _targets(gen):
    xs = torch.randn(K, N, DIM, generator=gen)
    ys = []
    for k in range(K):
        h = xs[k]
        for _ in range(DEPTH):
            w = torch.randn(DIM, DIM, generator=gen) / DIM**0.5
            b = 0.5 * torch.randn(DIM, generator=gen)
            h = torch.relu(h @ w.T + b)
        w = torch.randn(OUT, DIM, generator=gen) / DIM**0.5
        ys.append(h @ w.T + torch.randn(OUT, generator=gen))
    return xs, torch.stack(ys)


def _fit(kind, xs, ys, steps=1500):
    torch.manual_seed(1)
    net = make_net(kind, DIM, OUT, K, DIM, DEPTH)
    with torch.no_grad():  # random, well-conditioned (hence invertible) shared weights
        for p in net.shared_parameters():
            p.copy_(torch.randn_like(p) / p.shape[-1] ** 0.5 if p.ndim > 1 else 0.1 * torch.randn_like(p))
    shared = list(net.shared_parameters())
    for p in shared:
        p.requires_grad_(False)
    before = [p.detach().clone() for p in shared]
    opt = torch.optim.Adam(net.task_parameters(), lr=1e-2)
    for _ in range(steps):
        loss = (net.forward_grouped(xs) - ys).pow(2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    # only the task parameters were trained: the shared weights are bit for bit as drawn
    frozen_ok = all(torch.equal(p, b) for p, b in zip(shared, before, strict=True))
    with torch.no_grad():
        rel = ((net.forward_grouped(xs) - ys).pow(2).mean() / ys.var()).item()
    return rel, frozen_ok


@pytest.mark.slow
def test_mint_fits_per_task_mlps_with_frozen_shared_weights():
    xs, ys = _targets(torch.Generator().manual_seed(0))
    results = {k: _fit(k, xs, ys) for k in ("mint", "film", "concat_all", "concat", "independent")}
    rel = {k: v[0] for k, v in results.items()}
    assert all(v[1] for v in results.values())
    assert rel["mint"] < 0.05, rel
    assert rel["independent"] < 0.05, rel
    assert rel["mint"] * 4 < rel["film"], rel
    assert rel["mint"] * 10 < rel["concat_all"], rel  # Lemma 2(b): the indicator at every layer
    assert rel["mint"] * 20 < rel["concat"], rel
