"""Every network kind against its equations, written here a second time, row by row.

``mintrl.nn.functional`` is the one forward code of the torch modules and of the actors' numpy
policy, so comparing the two (``test_policy``, ``test_nn``, ``test_fast_update``) cannot find a
mistake in it. Here each kind is computed one row at a time from its paper's equations, in
float64, with the network's own randomised parameters (off Mint's identity start), and compared
with the torch module and with the numpy functional path. The one-hot and goal concatenations
are computed as concatenations, not as the per-task bias the library turns them into.
"""

import numpy as np
import pytest
import torch

from mintrl.nn import functional
from tests.conftest import ALL_KINDS
from tests.helpers import GOAL_DIM, build, randomize

NUM_TASKS, IN, OUT, HIDDEN, DEPTH = 4, 7, 5, 16, 2


def relu(v: np.ndarray) -> np.ndarray:
    return np.maximum(v, 0.0)


def generated(p: dict, h: np.ndarray, layer: int, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Paper eq. 5: M(h) and beta(h), each from a 2-layer ReLU net of the conditioning input."""
    hm = relu(p[f"gM{layer}_W1"] @ h + p[f"gM{layer}_b1"])
    m = (p[f"gM{layer}_W2"] @ hm + p[f"gM{layer}_b2"]).reshape(n, n)  # row i: M's row i
    hb = relu(p[f"gB{layer}_W1"] @ h + p[f"gB{layer}_b1"])
    return m, p[f"gB{layer}_W2"] @ hb + p[f"gB{layer}_b2"]


def transform(kind: str, p: dict, y: np.ndarray, c, layer: int) -> np.ndarray:
    """The task transform before shared layer ``layer + 1`` (or the output layer)."""
    if kind == "mint":  # eq. 1-3: a = M_k y + beta_k
        return p[f"M{layer}"][c] @ y + p[f"beta{layer}"][c]
    if kind == "film":  # Perez et al.: a = gamma_k * y + beta_k, element-wise
        return p[f"gamma{layer}"][c] * y + p[f"beta{layer}"][c]
    if kind == "superposition":  # Cheung et al.: a fixed rotation per task
        return p[f"R{layer}"][c] @ y
    if kind == "goal_film":  # FiLM's linear generator of the goal
        gamma = p[f"Wgamma{layer}"] @ c + p[f"bgamma{layer}"]
        return gamma * y + p[f"Wbeta{layer}"] @ c + p[f"bbeta{layer}"]
    h = c if kind == "goal_mint" else p["emb"][c]  # mint_hyper: the task's embedding
    m, beta = generated(p, h, layer, len(y))
    return m @ y + beta


def concatenated(kind: str, p: dict, y: np.ndarray, c, name: str) -> np.ndarray:
    """``W [y; z] + b`` with ``z`` the task one-hot (the concat kinds) or the goal (goal_*)."""
    if kind.startswith("goal_"):
        z, extra = np.asarray(c, dtype=np.float64), p[f"G{name}"]  # (out, goal_dim)
    else:
        z, extra = np.eye(NUM_TASKS)[c], p[f"e{name}"].T  # e: (K, out), one column per task
    return np.concatenate([p[f"W{name}"], extra], axis=1) @ np.concatenate([y, z]) + p[f"b{name}"]


def by_row(kind: str, p: dict, x: np.ndarray, c) -> np.ndarray:
    """One row of ``kind`` with condition ``c`` (a task id, or a goal vector)."""
    y = x
    if kind in ("mint", "film", "superposition", "goal_film", "goal_mint", "mint_hyper"):
        for layer in range(DEPTH):
            y = relu(p[f"W{layer + 1}"] @ transform(kind, p, y, c, layer) + p[f"b{layer + 1}"])
        return p["Wout"] @ transform(kind, p, y, c, DEPTH) + p["bout"]
    if kind == "independent":  # one MLP per task
        for layer in range(1, DEPTH + 1):
            y = relu(p[f"W{layer}"][c] @ y + p[f"b{layer}"][c])
        return p["Wout"][c] @ y + p["bout"][c]
    if kind == "multihead":  # shared trunk, the task's own head
        for layer in range(1, DEPTH + 1):
            y = relu(p[f"W{layer}"] @ y + p[f"b{layer}"])
        return p["Wout"][c] @ y + p["bout"][c]
    every = kind in ("concat_all", "goal_concat_all")  # else only the first layer's input
    for layer in range(1, DEPTH + 1):
        name = str(layer)
        y = relu(concatenated(kind, p, y, c, name) if layer == 1 or every
                 else p[f"W{name}"] @ y + p[f"b{name}"])
    return concatenated(kind, p, y, c, "out") if every else p["Wout"] @ y + p["bout"]


@pytest.mark.parametrize("kind", ALL_KINDS)
def test_every_kind_computes_its_equations(kind):
    torch.manual_seed(7)
    net = randomize(build(kind, IN, OUT, NUM_TASKS, HIDDEN, DEPTH), scale=0.4)
    p = {k: v.detach().double().numpy() for k, v in net.tensors().items()}
    rng = np.random.default_rng(3)
    n = 24
    x = rng.standard_normal((n, IN))
    if kind in functional.GOAL_KINDS:
        goals = rng.standard_normal((3, GOAL_DIM))
        conds = goals[rng.integers(0, 3, n)]
        cond_t = torch.as_tensor(conds, dtype=torch.float32)
    else:
        conds = rng.integers(0, NUM_TASKS, n)
        cond_t = torch.as_tensor(conds)
    want = np.stack([by_row(kind, p, x[i], conds[i]) for i in range(n)])
    with torch.no_grad():
        got = net(torch.as_tensor(x, dtype=torch.float32), cond_t).double().numpy()
    np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-4)
    # the numpy path the actors take: each row its own group
    p32 = {k: v.astype(np.float32) for k, v in p.items()}
    fn = getattr(functional, kind)
    numpy_out = fn(p32, x[:, None, :].astype(np.float32), np.asarray(conds), DEPTH)[:, 0]
    np.testing.assert_allclose(numpy_out, want, rtol=1e-4, atol=1e-4)
    assert np.abs(want).max() > 0.1  # not a network that outputs ~0 whatever it computes


@pytest.mark.parametrize("kind", ["mint", "mint_hyper", "goal_mint"])
def test_a_transposed_map_would_be_seen(kind):
    """The check above is not blind to the mistake it is for: the same network with every
    generated or learned M transposed computes something else."""
    torch.manual_seed(7)
    net = randomize(build(kind, IN, OUT, NUM_TASKS, HIDDEN, DEPTH), scale=0.4)
    p = {k: v.detach().double().numpy() for k, v in net.tensors().items()}
    x = np.random.default_rng(3).standard_normal(IN)
    c = np.ones(GOAL_DIM) if kind == "goal_mint" else 1
    right = by_row(kind, p, x, c)
    flipped = dict(p)
    for layer in range(DEPTH + 1):
        if kind == "mint":
            flipped[f"M{layer}"] = p[f"M{layer}"].swapaxes(-1, -2)
        else:
            d = IN if layer == 0 else HIDDEN
            w = p[f"gM{layer}_W2"].reshape(d, d, -1).swapaxes(0, 1).reshape(d * d, -1)
            flipped[f"gM{layer}_W2"] = w
            flipped[f"gM{layer}_b2"] = p[f"gM{layer}_b2"].reshape(d, d).T.reshape(-1)
    assert np.abs(by_row(kind, flipped, x, c) - right).max() > 1e-2
