"""``mintrl up``'s child environments (shared/mintrl/launch.py)."""

import os

from mintrl.launch import _learner_env


def test_learner_env_sets_a_short_openmp_spin_unless_the_user_set_one():
    env = _learner_env({"OMP_NUM_THREADS": "1", "PATH": "/bin"})
    assert env["GOMP_SPINCOUNT"] == "30000"
    assert env["OMP_NUM_THREADS"] == str(os.cpu_count() or 1)
    assert env["PATH"] == "/bin"
    assert _learner_env({"GOMP_SPINCOUNT": "1000"})["GOMP_SPINCOUNT"] == "1000"
