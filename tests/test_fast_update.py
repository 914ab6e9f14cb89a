"""The fast SAC update (stacked twin critics, fused Adam, one backward for actor + temperatures,
optionally compiled) computes the same thing as the plain eager reference in bench/reference.py.
"""

import copy
import dataclasses
import os

import numpy as np
import pytest
import torch

from bench import reference
from mintrl.nn import make_net
from mintrl.nn.functional import GOAL_KINDS
from mintrl.sac import compiled
from mintrl.sac.config import SACConfig
from mintrl.sac.learning import Batch, init_state, update
from mintrl.sac.networks import SACNetworks
from tests.conftest import ALL_KINDS

OBS, ACT, K, B = 6, 2, 3, 16
NAMES = ("actor", "q1", "q2", "q1_target", "q2_target")


def _cfg(kind, **kw):
    kw.setdefault("compile", "off")
    kw.setdefault("hidden", 16)
    return SACConfig(method=kind, depth=2, gen_hidden=8, task_embed=4, batch_per_task=B, **kw)


def _batch(kind, seed=0, tasks=None):
    g = torch.Generator().manual_seed(seed)
    u = K if tasks is None else len(tasks)
    goal = kind in GOAL_KINDS
    return Batch(obs=torch.randn(u, B, OBS, generator=g),
                 action=torch.rand(u, B, ACT, generator=g) * 2 - 1,
                 reward=torch.randn(u, B, generator=g),
                 next_obs=torch.randn(u, B, OBS, generator=g),
                 terminated=(torch.rand(u, B, generator=g) < 0.2).float(),
                 cond=torch.randn(u, 2, generator=g) if goal else (
                     None if tasks is None else torch.tensor(tasks)),
                 task=torch.arange(u) if goal else (None if tasks is None else torch.tensor(tasks)))


def _state(kind, **kw):
    if kw.get("compile") == "on":  # a fresh Dynamo cache: past its size limit it runs eagerly
        torch._dynamo.reset()
    return init_state(_cfg(kind, **kw), obs_dim=OBS, act_dim=ACT, num_tasks=K,
                      goal_dim=2 if kind in GOAL_KINDS else 0)


def _assert_same(state, ref, m_fast, m_ref, atol=2e-5):
    for k in m_ref:
        assert m_fast[k] == pytest.approx(m_ref[k], rel=1e-4, abs=atol), k
    for name in NAMES:
        fast, slow = getattr(state.nets, name), getattr(ref, name)
        for n, p in slow.params.items():
            torch.testing.assert_close(fast.params[n], p, atol=atol, rtol=1e-4, msg=f"{name}.{n}")
    torch.testing.assert_close(state.nets.log_alpha, ref.log_alpha, atol=atol, rtol=1e-4)
    _assert_same_moments(state, ref)


def _assert_same_moments(state, ref):
    """Adam's moments equal too. The parameters alone cannot show a wrong gradient scale:
    Adam's step does not change when a tensor's gradient is multiplied by a positive constant,
    its first moments do (after the first step they are ``(1 - beta1) g``)."""
    from mintrl.sac.learning import _stack_critic_opt

    pairs = [(state.actor_opt.state_dict(), ref.actor_opt.state_dict()),
             (state.critic_opt.state_dict(), _stack_critic_opt(ref.critic_opt.state_dict(),
                                                                state.nets)),
             (state.alpha_opt.state_dict(), ref.alpha_opt.state_dict())]
    for which, (fast, slow) in zip(("actor", "critic", "alpha"), pairs, strict=True):
        assert fast["state"].keys() == slow["state"].keys(), which
        for i, moments in slow["state"].items():
            for k in ("exp_avg", "exp_avg_sq"):
                want = moments[k]
                tol = 1e-5 * float(want.abs().max()) + 1e-12
                torch.testing.assert_close(fast["state"][i][k], want, rtol=1e-3, atol=tol,
                                           msg=f"{which} optimiser, parameter {i}, {k}")


def _same_updates(kind, state, ref, n):
    """``n`` updates of both on the same batches and policy noise, equal after each."""
    for i in range(n):
        batch = _batch(kind, seed=i)
        torch.manual_seed(100 + i)
        _, m_fast = update(state, batch)
        torch.manual_seed(100 + i)
        _, m_ref = reference.update(ref, batch)
        _assert_same(state, ref, m_fast, m_ref)


@pytest.mark.parametrize("kind", ALL_KINDS)
def test_fast_update_equals_reference(kind):
    state = _state(kind)
    ref = reference.from_state(state)
    _same_updates(kind, state, ref, 3)
    assert state.updates == ref.updates == 3


@pytest.mark.parametrize("compiled_", [False, True])
def test_only_the_sampled_buckets_temperatures_move(compiled_):
    """A goal suite's update samples some buckets; the others' temperatures, and their Adam
    moments, stay as they were (they got a zero gradient, and Adam's momentum would move them
    still). The reference steps the same way."""
    kind = "goal_mint"
    state = _state(kind, compile="on" if compiled_ else "off")
    ref = reference.from_state(state)
    for i, tasks in enumerate([[0, 1, 2], [0, 2, 0], [2, 0, 2], [0, 2, 2]]):
        batch = dataclasses.replace(_batch(kind, seed=i), task=torch.tensor(tasks))
        before = state.nets.log_alpha.detach().clone()
        moments = {k: v.clone() for k, v in state.alpha_opt.state.get(
            state.nets.log_alpha, {}).items() if k != "step"}
        torch.manual_seed(100 + i)
        _, m_fast = update(state, batch)
        torch.manual_seed(100 + i)
        _, m_ref = reference.update(ref, batch)
        _assert_same(state, ref, m_fast, m_ref)
        if i:  # bucket 1 sampled only in the first update
            assert state.nets.log_alpha[1] == before[1]
            now = state.alpha_opt.state[state.nets.log_alpha]
            for k, v in moments.items():
                assert now[k][1] == v[1], k
            assert (state.nets.log_alpha[[0, 2]] != before[[0, 2]]).all()


def _perturb(state, scale=0.3):
    """Every network tensor moved off its initial value (Mint's M = I, beta = 0 hide errors in
    how the per-task maps are applied, e.g. the learner's folded maps)."""
    g = torch.Generator().manual_seed(7)
    with torch.no_grad():
        for p in state.nets.parameters():
            p.add_(scale * torch.randn(p.shape, generator=g))


@pytest.mark.parametrize(("kind", "compiled"), [*((k, False) for k in ALL_KINDS),
                                                 ("mint", True), ("goal_mint", True)])
def test_fast_update_equals_reference_away_from_the_initial_weights(kind, compiled):
    state = _state(kind, compile="on" if compiled else "off")
    _perturb(state)
    ref = reference.from_state(state)
    _same_updates(kind, state, ref, 2)


def test_fold_pays_where_it_saves_products():
    from mintrl.sac import twin

    assert twin.TORCH_OPS.fold_pays(128, 1) and twin.TORCH_OPS.fold_pays(128, 8)  # output layers
    assert not twin.TORCH_OPS.fold_pays(128, 160) and not twin.TWIN_OPS.fold_pays(128, 160)
    assert twin.TORCH_OPS.fold_pays(161, 160)
    assert twin.CONST_TWIN_OPS.fold_pays(128, 160) and not twin.CONST_TWIN_OPS.fold_pays(80, 160)
    assert not reference.PerSampleOps().fold_pays(128, 1)  # the reference never folds


def _count_folds(monkeypatch, state, batch):
    """How many per-task maps one (eager) update folds into the next layer."""
    from mintrl.nn import functional

    calls = []
    real = functional._folded_linear
    monkeypatch.setattr(functional, "_folded_linear", lambda *a: calls.append(1) or real(*a))
    update(copy.deepcopy(state), batch)
    monkeypatch.undo()
    return len(calls)


@pytest.mark.parametrize("kind", ["mint", "mint_hyper", "goal_mint"])
def test_which_maps_fold(kind, monkeypatch):
    """Depth 2: three maps per network; per update five network passes (the actor and both
    critics' targets on the next observation, both critics on the batch, the actor and both
    critics at its action). At width 16 with 16 rows the output layers fold (5) and the actor
    loss's critics fold all three maps (2 more); at width 8 every map folds (15)."""
    assert _count_folds(monkeypatch, _state(kind), _batch(kind)) == 7
    assert _count_folds(monkeypatch, _state(kind, hidden=8), _batch(kind)) == 15


@pytest.mark.parametrize(("kind", "compiled"), [("mint", False), ("mint_hyper", False),
                                                 ("goal_mint", False), ("mint", True)])
def test_fast_update_equals_reference_with_every_map_folded(kind, compiled):
    """More rows per task (16) than the layers are wide (8): every per-task map of every
    network folds into the shared layer after it, parameter gradients through the fold
    included (:func:`test_which_maps_fold`)."""
    state = _state(kind, hidden=8, compile="on" if compiled else "off")
    _perturb(state)
    ref = reference.from_state(state)
    _same_updates(kind, state, ref, 2)
    assert state.phases.compiled == compiled, state.phases.errors()


@pytest.mark.parametrize("kind", ["mint", "concat"])
def test_fast_update_equals_reference_on_a_task_subset_with_clipping(kind):
    state = _state(kind, grad_clip=0.5)
    _perturb(state)  # off the initial weights: the folded maps on a task subset
    unsampled = state.nets.log_alpha[1].item()
    ref = reference.from_state(state)
    for i in range(3):
        batch = _batch(kind, seed=i, tasks=[2, 0])
        torch.manual_seed(i)
        _, m_fast = update(state, batch)
        torch.manual_seed(i)
        _, m_ref = reference.update(ref, batch)
        _assert_same(state, ref, m_fast, m_ref)
    assert state.nets.log_alpha[1].item() == unsampled  # task 1 was never sampled


@pytest.mark.parametrize("kind", ALL_KINDS)
def test_twin_critic_equals_each_critic(kind):
    nets = SACNetworks(_cfg(kind), obs_dim=OBS, act_dim=ACT, num_tasks=K,
                       goal_dim=2 if kind in GOAL_KINDS else 0)
    with torch.no_grad():  # make the two critics differ everywhere
        for p in nets.critic.parameters():
            p.add_(0.1 * torch.randn_like(p))
    batch = _batch(kind, tasks=None if kind in GOAL_KINDS else [2, 1])
    x = torch.cat([batch.obs, batch.action], -1)
    q = nets.q_values(batch.obs, batch.action, batch.cond)
    for i, net in enumerate(nets.critics()):
        torch.testing.assert_close(q[i], net.forward_grouped(x, batch.cond).squeeze(-1))


def test_critic_views_share_storage_and_checkpoint_layout_is_unchanged():
    nets = SACNetworks(_cfg("mint"), obs_dim=OBS, act_dim=ACT, num_tasks=K)
    keys = set(nets.state_dict())
    assert {k.split(".")[0] for k in keys} == {*NAMES, "log_alpha"}
    fresh = make_net("mint", OBS + ACT, 1, K, 16, 2)
    assert {k.split(".", 2)[-1] for k in keys if k.startswith("q1.")} == set(fresh.params)
    with torch.no_grad():
        nets.critic.M1[1].fill_(3.0)  # storage of critic 2's M1 (kept transposed)
    assert torch.all(nets.q2.params["M1"] == 3.0)
    nets.to("cpu")  # moving re-points the views
    with torch.no_grad():
        nets.critic.W1.add_(1.0)
    torch.testing.assert_close(nets.q1.params["W1"], nets.critic.stacked()["W1"][0])
    other = SACNetworks(dataclasses.replace(_cfg("mint"), seed=9), obs_dim=OBS, act_dim=ACT,
                        num_tasks=K)
    other.load_state_dict(nets.state_dict())
    for n, p in nets.critic.named_parameters():
        assert torch.equal(p, dict(other.critic.named_parameters())[n]), n


def test_compile_failure_falls_back_to_eager(monkeypatch):
    def broken(fn, **_kw):
        def run(*_a, **_k):
            raise RuntimeError("no compiler here")

        return run

    monkeypatch.setattr(torch, "compile", broken)
    state = _state("mint", compile="on")
    ref = reference.from_state(state)
    assert state.phases is not None and state.phases.compiled
    batch = _batch("mint")
    torch.manual_seed(0)
    _, m_fast = update(state, batch)
    torch.manual_seed(0)
    _, m_ref = reference.update(ref, batch)
    _assert_same(state, ref, m_fast, m_ref)
    assert not state.phases.compiled
    assert "no compiler here" in state.phases.errors()["critic"]


def test_compile_modes(monkeypatch):
    cpu, cuda = torch.device("cpu"), torch.device("cuda")
    assert compiled.wanted("on", cpu)
    assert not compiled.wanted("off", cuda)
    monkeypatch.setattr(compiled, "has_c_compiler", lambda: True)
    assert compiled.wanted("auto", cuda)
    monkeypatch.setattr(compiled, "has_c_compiler", lambda: False)
    assert not compiled.wanted("auto", cuda)  # Triton could not build its launchers
    monkeypatch.setattr(compiled, "has_cpp_compiler", lambda: True)
    assert not compiled.wanted("auto", cpu, hidden=64)  # small networks start at once
    assert compiled.wanted("auto", cpu, hidden=compiled.CPU_AUTO_MIN_HIDDEN)
    monkeypatch.setattr(compiled, "has_cpp_compiler", lambda: False)
    assert not compiled.wanted("auto", cpu, hidden=400)  # no compiler: eager, no warning
    assert compiled.wanted("on", cpu, hidden=400)  # asked for: tried, falls back if it fails
    with pytest.raises(ValueError, match="compile"):
        SACConfig(compile="sometimes")


def test_compiler_probes_find_this_machines_compilers(monkeypatch):
    import shutil

    assert compiled.has_cpp_compiler() == bool(shutil.which(os.environ.get("CXX", "g++")))
    assert compiled.has_c_compiler() == any(shutil.which(n) for n in ("cc", "gcc", "clang"))
    monkeypatch.setenv("PATH", "/nonexistent")
    monkeypatch.delenv("CC", raising=False)
    assert not compiled.has_c_compiler()


@pytest.mark.slow
@pytest.mark.parametrize("kind", ALL_KINDS)
def test_compiled_update_equals_reference(kind):
    state = _state(kind, compile="on")
    ref = reference.from_state(state)
    for i in range(2):
        batch = _batch(kind, seed=i)
        torch.manual_seed(i)
        _, m_fast = update(state, batch)
        torch.manual_seed(i)
        _, m_ref = reference.update(ref, batch)
        _assert_same(state, ref, m_fast, m_ref, atol=1e-4)
    assert state.phases.compiled, state.phases.errors()
    assert np.isfinite(state.phases.compile_seconds) and state.phases.compile_seconds > 0


@pytest.mark.slow
def test_cuda_graph_mode_update_equals_reference_and_marks_each_step(monkeypatch):
    """``compile_mode=reduce-overhead`` (CUDA graphs on CUDA; a CPU compiles it as default):
    the same update, and every update tells torch's graph trees where a step begins."""
    from services.learner.config import LearnerConfig
    from services.learner.settings import sac_config

    learner = LearnerConfig(run="r", suite="MT10", compile="on", compile_mode="reduce-overhead")
    assert sac_config(learner, 10).compile_mode == "reduce-overhead"  # the learner's option
    marks = []
    monkeypatch.setattr(torch.compiler, "cudagraph_mark_step_begin", lambda: marks.append(1))
    state = _state("mint", compile="on", compile_mode="reduce-overhead")
    assert state.phases.critic.mode == state.phases.actor.mode == "reduce-overhead"
    _same_updates("mint", state, reference.from_state(state), 2)
    assert state.phases.compiled and state.phases.cudagraphs, state.phases.errors()
    assert len(marks) == 2
    assert compiled.cudagraph_skips() > 0  # a CPU compiles without CUDA graphs, and says so
    actor = state.phases.actor  # one phase fell back to eager: the other's steps still marked
    actor.fn, actor.compiled = actor.eager, False
    update(state, _batch("mint", seed=5))
    assert state.phases.cudagraphs and len(marks) == 3
    eager = _state("mint", compile_mode="reduce-overhead")  # not compiled: nothing to mark
    update(eager, _batch("mint"))
    assert len(marks) == 3
    with pytest.raises(ValueError, match="mode"):
        compiled.Phase("critic", lambda: (), compile=True, mode="fast")


@pytest.mark.slow
def test_compiled_update_compiles_once():
    """After the first update nothing makes torch.compile trace again (a global the first trace
    set once did, and cost a second compile); a recompile would raise, and the phase would fall
    back to eager."""
    state = _state("mint", compile="on")
    update(state, _batch("mint", seed=0))
    assert state.phases.compiles == 2 and state.phases.compile_seconds > 0  # one per phase
    first = state.phases.compile_seconds
    with torch._dynamo.config.patch(error_on_recompile=True):
        for i in range(1, 3):
            update(state, _batch("mint", seed=i))
    assert state.phases.compiled, state.phases.errors()
    assert state.phases.compiles == 2 and state.phases.compile_seconds == first
    threads = torch.get_num_threads()
    torch.set_num_threads(1 if threads > 1 else 2)
    try:  # a new thread count compiles again, and that time counts too
        update(state, _batch("mint", seed=3))
    finally:
        torch.set_num_threads(threads)
    assert state.phases.compiles == 4 and state.phases.compile_seconds > first


def test_compiled_phase_past_the_recompile_limit_says_it_runs_eagerly():
    """Past Dynamo's recompile limit a compiled function silently runs eagerly; a phase must
    then fall back and say so (``compiled`` false, the reason kept), not claim to compile."""
    def loss(layer, x):
        return (layer(x).relu().sum(),)

    torch._dynamo.reset()
    with torch._dynamo.config.patch(recompile_limit=1):
        first, second = (compiled.Phase("critic", loss, compile=True) for _ in range(2))
        # the second compiles its first version although the first has one: phases do not
        # share the limit; then a new shape must recompile it
        for phase, widths in ((first, (3,)), (second, (3, 4))):
            for width in widths:
                layer = torch.nn.Linear(2, width, bias=False)
                (grad,), _ = phase.run([layer.weight], layer, torch.randn(5, 2))
                assert grad.shape == layer.weight.shape  # the update still ran
    assert first.compiled and first.compiles == 1
    assert not second.compiled and "recompile" in second.error.lower(), second.error


def test_compiled_phase_follows_replaced_parameters_and_rejects_foreign_ones():
    def loss(layer, x):
        return ((layer(x) ** 2).sum(),)

    layer, x = torch.nn.Linear(2, 3, bias=False), torch.randn(5, 2)
    phase = compiled.Phase("actor", loss, compile=True)
    (first,), _ = phase.run([layer.weight], layer, x)
    layer.weight = torch.nn.Parameter(layer.weight.detach() * 2)  # a new tensor, same name
    (second,), _ = phase.run([layer.weight], layer, x)
    torch.testing.assert_close(second, 2 * first)  # the gradient at the new weights
    with pytest.raises(ValueError, match="not the networks'"):
        phase.run([torch.nn.Parameter(torch.zeros(3, 2))], layer, x)
    assert phase.compiled, phase.error


def test_compile_relu_gradient_equals_torch_relu():
    from mintrl.sac.twin import _SavedOutputReLU

    x = torch.tensor([-2.0, -0.0, 0.0, 1e-30, 3.0], requires_grad=True)
    g = torch.tensor([1.5, 2.0, -1.0, 4.0, -0.5])
    (mine,) = torch.autograd.grad(_SavedOutputReLU.apply(x), x, g)
    (theirs,) = torch.autograd.grad(torch.relu(x), x, g)
    assert torch.equal(mine, theirs) and torch.equal(_SavedOutputReLU.apply(x), torch.relu(x))


def test_thread_tuner_picks_the_faster_count_and_re_probes():
    from mintrl.sac.threads import ThreadTuner

    calls = []
    speed = {1: 0.10, 2: 0.30}  # two threads slower: a loaded machine
    tuner = ThreadTuner(candidates=(1, 2), period=10, probe=3, set_threads=calls.append)
    for _ in range(8):
        tuner.observe(speed[tuner.threads])
    assert tuner.threads == 1 and tuner.history[-1][0] == 1
    speed = {1: 0.10, 2: 0.06}  # the machine went quiet
    for _ in range(30):
        tuner.observe(speed[tuner.threads])
    assert tuner.threads == 2 and len(tuner.history) >= 2
    assert calls[0] == 2 and set(calls) == {1, 2}


def test_medium_matmul_precision_is_scoped_to_the_update_and_close():
    exact, fast = _state("mint"), _state("mint", matmul_precision="medium")
    before = torch.get_float32_matmul_precision()
    for i in range(2):
        batch = _batch("mint", seed=i)
        torch.manual_seed(i)
        _, m_exact = update(exact, batch)
        torch.manual_seed(i)
        _, m_fast = update(fast, batch)
        assert torch.get_float32_matmul_precision() == before
        for k in m_exact:
            assert m_fast[k] == pytest.approx(m_exact[k], rel=5e-2, abs=1e-3), k


def test_the_update_runs_its_products_at_the_configured_precision(monkeypatch):
    """On a CPU without AMX ``medium`` may compute what ``highest`` does, so equal results do
    not show the setting was applied: each product records the precision it ran under."""
    seen: list[str] = []
    real = torch.bmm

    def bmm(*args, **kwargs):
        seen.append(torch.get_float32_matmul_precision())
        return real(*args, **kwargs)

    monkeypatch.setattr(torch, "bmm", bmm)
    before = torch.get_float32_matmul_precision()
    for precision in ("medium", "highest"):
        seen.clear()
        update(_state("mint", matmul_precision=precision), _batch("mint", seed=0))
        assert seen and set(seen) == {precision}, (precision, set(seen))
        assert torch.get_float32_matmul_precision() == before


def test_checkpoint_from_before_the_stacked_critics_still_loads():
    """A checkpoint whose critic optimiser holds q1's and q2's parameters as two lists (the
    layout before the twin critics; the reference keeps it) resumes to the same next update."""
    state = _state("mint")
    ref = reference.from_state(state)
    for i in range(2):
        torch.manual_seed(i)
        reference.update(ref, _batch("mint", seed=i))
    nets = {f"{name}.{k}": v for name in NAMES for k, v in getattr(ref, name).state_dict().items()}
    old = copy.deepcopy({"nets": {**nets, "log_alpha": ref.log_alpha.detach()},
                         "actor_opt": ref.actor_opt.state_dict(),
                         "critic_opt": ref.critic_opt.state_dict(),
                         "alpha_opt": ref.alpha_opt.state_dict(), "updates": ref.updates})
    resumed = _state("mint", seed=5)
    resumed.load_state_dict(old)
    batch = _batch("mint", seed=9)
    torch.manual_seed(9)
    _, m_fast = update(resumed, batch)
    torch.manual_seed(9)
    _, m_ref = reference.update(ref, batch)
    _assert_same(resumed, ref, m_fast, m_ref)


@pytest.mark.parametrize("kind", ["mint", "mint_hyper", "superposition", "goal_mint"])
def test_per_sample_reference_equals_the_fast_update(kind, monkeypatch):
    """The plainest reference (per-task matrices gathered per row) computes the same update."""
    gathered = []
    per_row = reference.PerSampleOps.task_affine

    def counting(self, x, m, c):
        gathered.append(m.shape)
        return per_row(self, x, m, c)

    monkeypatch.setattr(reference.PerSampleOps, "task_affine", counting)
    state = _state(kind)
    ref = reference.from_state(state, per_sample=True)
    _same_updates(kind, state, ref, 2)
    assert gathered  # the task transforms went through the per-row gather (not the grouped ops)


def test_per_sample_ops_gather_one_matrix_per_row():
    x = torch.randn(3, 4, 5)
    m, c = torch.randn(3, 2, 5), torch.randn(3, 2)
    want = torch.einsum("und,ubd->ubn", m, x) + c[:, None]
    torch.testing.assert_close(reference.PerSampleOps().task_affine(x, m, c), want)
    torch.testing.assert_close(reference.PerSampleOps().task_affine(x, m, None), want - c[:, None])
