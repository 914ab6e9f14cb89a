"""The pieces learn together: the single-process trainer on reach-v3 (Mint actor and critics)."""

import pytest

from mintrl.sac.config import SACConfig
from mintrl.sac.trainer import TrainerConfig, train

pytestmark = pytest.mark.slow


def test_mint_sac_learns_reach():
    cfg = TrainerConfig(suite="custom", tasks=("reach-v3",), env_steps=8000, warmup_steps=1000,
                        eval_every=2000, eval_episodes=10, max_path_length=200, seed=0)
    sac = SACConfig(method="mint", hidden=64, depth=2, actor_lr=1e-3, critic_lr=1e-3,
                    alpha_lr=1e-3, seed=0)
    curve = train(cfg, sac)
    success = [p.mean_success for p in curve]
    print("success curve:", success)
    assert len(curve) == 4
    assert success[0] <= 0.2  # it starts unable to reach
    assert max(success[-2:]) >= 0.5 and success[-1] > success[0], success
