"""The pieces learn together: the single-process trainer on reach-v3 (Mint actor and critics)."""

import pytest
import torch

from mintrl.sac import learning, trainer
from mintrl.sac.config import SACConfig
from mintrl.sac.trainer import TrainerConfig, train

pytestmark = pytest.mark.slow


# eager, and compiled (the learner's default at paper sizes): both must learn
@pytest.mark.parametrize("compile_mode", ["off", "on"])
def test_mint_sac_learns_reach(compile_mode, monkeypatch):
    torch._dynamo.reset()
    states = []

    def init_state(*a, **kw):
        states.append(learning.init_state(*a, **kw))
        return states[-1]

    monkeypatch.setattr(trainer, "init_state", init_state)
    cfg = TrainerConfig(suite="custom", tasks=("reach-v3",), env_steps=8000, warmup_steps=1000,
                        eval_every=2000, eval_episodes=10, max_path_length=200, seed=0)
    sac = SACConfig(method="mint", hidden=64, depth=2, actor_lr=1e-3, critic_lr=1e-3,
                    alpha_lr=1e-3, seed=0, compile=compile_mode)
    curve = train(cfg, sac)
    success = [p.mean_success for p in curve]
    returns = [p.mean_return for p in curve]
    print("success curve:", success, "returns:", returns)
    assert len(curve) == 4
    assert states[0].phases.compiled == (compile_mode == "on"), states[0].phases.errors()
    assert success[0] <= 0.2  # it starts unable to reach
    # 10 binary episodes per point are noisy at this budget (final success 0.1-0.8 over seeds
    # and float rounding of the acting policy, 2026-12-13): the return is the steady signal,
    # 4.6-5.9x its first value at the end for seeds 0-2 (compiled, seed 0: 5.3x, success up to
    # 0.4; eager 6.5x, 0.7: the two round differently); success must show up too
    assert returns[-1] >= 3 * returns[0], returns
    assert max(success[1:]) >= 0.25, success
