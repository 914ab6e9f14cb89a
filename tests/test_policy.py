import subprocess
import sys

import numpy as np
import pytest
import torch

from mintrl.nn.functional import GOAL_KINDS
from mintrl.policy import NumpyPolicy, PolicyError
from mintrl.sac.config import SACConfig
from mintrl.sac.networks import SACNetworks
from tests.conftest import ALL_KINDS
from tests.helpers import GOAL_DIM, randomize

OBS, ACT, K = 9, 3, 5


def _nets(kind):
    cfg = SACConfig(method=kind, hidden=16, depth=2, gen_hidden=8, task_embed=6)
    nets = SACNetworks(cfg, obs_dim=OBS, act_dim=ACT, num_tasks=K,
                       goal_dim=GOAL_DIM if kind in GOAL_KINDS else 0)
    randomize(nets.actor, scale=0.1)
    return nets


def _torch_mean_logstd(nets, obs, cond):
    from mintrl.nn.functional import gaussian_head

    out = nets.actor.forward_grouped(torch.from_numpy(obs)[:, None, :], cond)
    mean, log_std = gaussian_head(out[:, 0], nets.cfg.log_std_min, nets.cfg.log_std_max)
    return mean.detach().numpy(), log_std.detach().numpy()


@pytest.mark.parametrize("kind", ALL_KINDS)
def test_numpy_policy_matches_torch_actor(kind):
    nets = _nets(kind)
    hosted = [4, 1, 2]
    obs = np.random.default_rng(0).standard_normal((3, OBS)).astype(np.float32)
    if kind in GOAL_KINDS:
        goal = np.random.default_rng(1).standard_normal((3, GOAL_DIM)).astype(np.float32)
        cond, policy_tasks = torch.from_numpy(goal), None
    else:
        goal, cond, policy_tasks = None, torch.tensor(hosted), hosted
    policy = NumpyPolicy(nets.actor_message_spec(), nets.actor.export(), tasks=policy_tasks)
    mean, log_std = policy.forward(obs, goal)
    t_mean, t_log_std = _torch_mean_logstd(nets, obs, cond)
    assert np.max(np.abs(mean - t_mean)) < 1e-5
    assert np.max(np.abs(log_std - t_log_std)) < 1e-5
    det = policy.act(obs, goal=goal)
    np.testing.assert_allclose(det, np.tanh(t_mean), atol=1e-5)
    sampled = policy.act(obs, rng=np.random.default_rng(0), goal=goal)
    assert sampled.shape == (3, ACT) and np.all(np.abs(sampled) <= 1.0)
    assert not np.allclose(sampled, det)


def test_policy_rejects_bad_spec_and_inputs():
    nets = _nets("mint")
    spec, tensors = nets.actor_message_spec(), nets.actor.export()
    with pytest.raises(PolicyError, match="unknown network kind"):
        NumpyPolicy({**spec, "kind": "bogus"}, tensors)
    with pytest.raises(PolicyError, match="out of range"):
        NumpyPolicy(spec, tensors, tasks=[0, K])
    nested: list = []
    for _ in range(100_000):  # its str() or repr() would raise RecursionError
        nested = [nested]
    with pytest.raises(PolicyError, match="not a kind name"):
        NumpyPolicy({**spec, "kind": nested}, tensors)
    with pytest.raises(PolicyError, match="net depth <list of length 1> is not an integer"):
        NumpyPolicy({**spec, "depth": nested}, tensors)
    policy = NumpyPolicy(spec, tensors, tasks=[0, 1])
    with pytest.raises(ValueError, match="one group per hosted task"):
        policy.act(np.zeros((3, OBS), np.float32))
    with pytest.raises(ValueError, match="obs must be"):
        policy.act(np.zeros((2, OBS + 1), np.float32))


@pytest.mark.parametrize("kind", ALL_KINDS)
def test_a_tensor_of_the_wrong_shape_is_a_policy_error_at_construction(kind):
    """The generated and goal kinds compute nothing when built: a bad tensor used to surface
    only in ``act``, inside an actor's env loop, and end the process."""
    nets = _nets(kind)
    spec, tensors = nets.actor_message_spec(), dict(nets.actor.export())
    hosted = None if kind in GOAL_KINDS else [1]
    NumpyPolicy(spec, tensors, tasks=hosted)  # as published: fine
    for name in (k for k in tensors if tensors[k].ndim >= 2):
        shape = tensors[name].shape
        for bad in [(2, *shape[1:]), (*shape[:-1], shape[-1] + 1)]:
            with pytest.raises(PolicyError):
                NumpyPolicy(spec, {**tensors, name: np.zeros(bad, np.float32)}, tasks=hosted)


def test_policy_module_imports_no_torch():
    code = "import sys, mintrl.policy, mintrl.nn.functional; assert 'torch' not in sys.modules"
    subprocess.run([sys.executable, "-c", code], check=True)


@pytest.mark.parametrize("kind", ALL_KINDS)
@pytest.mark.parametrize("hosted", [[3], [4, 1, 2]])
def test_folded_layers_compute_the_functional_forward(kind, hosted):
    """The policy folds each task transform into the next shared layer (``depth + 1`` affine
    layers; plain 2-d matrices for one hosted task): the same outputs as the generic forward of
    mintrl.nn.functional, up to float32 rounding. Generated and goal kinds are not folded."""
    from mintrl.policy import _apply_layers, fold_layers

    nets = _nets(kind)
    goal_kind = kind in GOAL_KINDS
    policy = NumpyPolicy(nets.actor_message_spec(), nets.actor.export(),
                         tasks=None if goal_kind else hosted)
    if goal_kind or kind == "mint_hyper":  # nothing fixed to fold
        assert policy._layers is None
        return
    layers = policy._layers
    assert layers is not None and len(layers) == nets.cfg.depth + 1
    assert all(w.dtype == np.float32 for w, _ in layers)
    if len(hosted) == 1:
        assert all(w.ndim == 2 and c.ndim == 1 for w, c in layers)
    x = np.random.default_rng(2).standard_normal((len(hosted), 4, OBS)).astype(np.float32)
    generic = policy._forward(policy._p, x, None, policy.depth)
    folded = _apply_layers(layers, x)
    assert folded.shape == generic.shape
    assert np.max(np.abs(folded - generic)) < 1e-5
    assert fold_layers(kind, policy._p, policy.depth, len(hosted)) is not None
    # one row per task, as the actor calls it
    mean, _ = policy.forward(x[:, 0])
    gmean = generic[:, 0, :ACT]
    assert np.max(np.abs(mean - gmean)) < 1e-5


def test_noise_blocks_are_the_generators_draws_in_order():
    from mintrl.policy import NoiseBlocks

    blocks = NoiseBlocks(np.random.default_rng(9), block=5)
    got = blocks.take(2) + blocks.take(4) + list(blocks.standard_normal((2, 3)).ravel())
    got += blocks.take(7)  # more than a block at once
    assert got == np.random.default_rng(9).standard_normal(19).tolist()
    assert blocks.standard_normal(3).shape == (3,) and blocks.standard_normal(3).dtype == np.float64


@pytest.mark.parametrize("kind", ["mint", "film"])
def test_actions_from_noise_blocks_equal_those_from_the_generator(kind):
    """The actor passes :class:`NoiseBlocks`: the one-row and the batched path sample with
    the same numbers as from the generator itself."""
    from mintrl.policy import NoiseBlocks

    nets = _nets(kind)
    x = np.random.default_rng(4).standard_normal((3, OBS)).astype(np.float32)
    for tasks, obs in (([3], x[:1]), ([0, 2, 4], x)):
        policy = NumpyPolicy(nets.actor_message_spec(), nets.actor.export(), tasks=tasks)
        direct = policy.act(obs, np.random.default_rng(5))
        blocked = policy.act(obs, NoiseBlocks(np.random.default_rng(5)))
        assert np.max(np.abs(direct - blocked)) < 1e-6


@pytest.mark.parametrize("kind", [k for k in ALL_KINDS if k not in GOAL_KINDS | {"mint_hyper"}])
def test_one_row_act_equals_the_batched_act(kind):
    """An actor hosting one task calls ``act`` with one row every step: that path (bias rows
    appended to the folded matrices, preallocated per-thread buffers) gives the batched path's
    actions, sampled with the same draws and deterministic, also from another thread."""
    import threading

    nets = _nets(kind)
    policy = NumpyPolicy(nets.actor_message_spec(), nets.actor.export(), tasks=[3])
    assert policy._row is not None
    x = np.random.default_rng(4).standard_normal((1, OBS)).astype(np.float32)
    mean, log_std = policy.forward(x)
    eps = np.random.default_rng(5).standard_normal((1, ACT)).astype(np.float32)
    expected = np.tanh(mean + np.exp(log_std) * eps)
    got = policy.act(x, np.random.default_rng(5))
    assert got.shape == (1, ACT) and got.dtype == np.float32
    assert np.max(np.abs(got - expected)) < 1e-5
    assert np.max(np.abs(policy.act(x) - np.tanh(mean))) < 1e-5
    kept = got.copy()
    again = policy.act(x + 1.0, np.random.default_rng(5))  # buffers reused: no stale state
    mean1, log_std1 = policy.forward(x + 1.0)
    assert np.max(np.abs(again - np.tanh(mean1 + np.exp(log_std1) * eps))) < 1e-5
    assert np.array_equal(got, kept)  # an earlier result is never a view of a reused buffer
    wide = policy.act(x.astype(np.float64), np.random.default_rng(5))  # env obs may be float64
    assert wide.dtype == np.float32 and np.max(np.abs(wide - expected)) < 1e-5
    out = []
    t = threading.Thread(target=lambda: out.append(policy.act(x, np.random.default_rng(5))))
    t.start()
    t.join()
    assert np.max(np.abs(out[0] - expected)) < 1e-5


def test_superposition_rotations_too_large_to_build_are_refused_first():
    """A params message's few numbers (tasks, width, input size) must not make the policy
    allocate the rotations they imply (here 4 TiB) before it finds them unusable."""
    nets = _nets("superposition")
    spec, tensors = nets.actor_message_spec(), dict(nets.actor.export())
    huge = {**spec, "num_tasks": 65536, "hidden": 4096, "in_dim": 4096}
    tensors = {k: (np.zeros((65536, *v.shape[1:]), np.float32) if v.shape[:1] == (K,) else v)
               for k, v in tensors.items()}
    tensors["W1"] = np.zeros((4096, 1), np.float32)
    with pytest.raises(PolicyError, match="rotations of"):
        NumpyPolicy(huge, tensors)
