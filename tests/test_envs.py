"""Tests for mintrl.envs: suites, single-task envs, the evaluation protocol."""

from __future__ import annotations

import subprocess
import sys

import metaworld
import numpy as np
import pytest
from metaworld import env_dict

from mintrl.envs import (
    ENV_NAMES,
    EpisodeEndedError,
    TaskEnv,
    benchmark_goal_tasks,
    env_name_of,
    evaluate,
    evaluate_many,
    goal_vectors,
    make_suite,
    make_task_env,
    suite_task_names,
    task_seed,
)

ZERO = np.zeros(4, dtype=np.float32)


def zero_policy(obs: np.ndarray) -> np.ndarray:
    return ZERO


@pytest.fixture(scope="module")
def reach() -> TaskEnv:
    env = make_task_env("reach-v3", seed=7)
    yield env
    env.close()


@pytest.fixture(scope="module")
def mt10_seed3() -> metaworld.Benchmark:
    return metaworld.MT10(seed=3)


def _benchmark_goals(bench: metaworld.Benchmark, name: str) -> np.ndarray:
    return goal_vectors([t for t in bench.train_tasks if t.env_name == name])


# --- suites ---------------------------------------------------------------------------------


def test_named_suites_follow_metaworld_order():
    assert suite_task_names("MT10") == list(env_dict.MT10_V3)
    assert suite_task_names("MT50") == list(env_dict.MT50_V3)
    assert suite_task_names("MT25") == list(env_dict.MT25_V3)
    assert len(suite_task_names("MT10")) == 10
    assert len(suite_task_names("MT50")) == 50
    assert suite_task_names("MT10")[:3] == ["reach-v3", "push-v3", "pick-place-v3"]
    assert suite_task_names("MT50")[0] == "assembly-v3"
    assert suite_task_names("mt10") == suite_task_names("MT10")
    assert tuple(suite_task_names("MT50")) == ENV_NAMES


def test_dup_suite():
    names = suite_task_names("MT10-dup")
    assert len(names) == 10 and len(set(names)) == 10
    assert "drawer-close-v3" not in names
    assert [env_name_of(n) for n in names].count("button-press-topdown-v3") == 2
    mt10 = suite_task_names("MT10")
    assert names[5] == "button-press-topdown-v3#2"  # replaces drawer-close-v3 in place
    assert [n for i, n in enumerate(names) if i != 5] == [n for i, n in enumerate(mt10) if i != 5]


def test_make_suite_infos():
    suite = make_suite("MT10-dup")
    assert [t.index for t in suite.tasks] == list(range(10))
    assert suite.tasks[5].env_name == "button-press-topdown-v3"
    assert suite.index_of("button-press-topdown-v3#2") == 5
    assert len(suite) == 10 and suite.names == suite_task_names("MT10-dup")
    with pytest.raises(ValueError, match="drawer-close-v3"):
        suite.index_of("drawer-close-v3")


def test_custom_suite():
    assert suite_task_names("custom", ["push-v3", "reach-v3"]) == ["push-v3", "reach-v3"]
    assert suite_task_names("custom", ("push-v3", "reach-v3", "push-v3")) == [
        "push-v3",
        "reach-v3",
        "push-v3#2",
    ]
    with pytest.raises(ValueError, match="'puhs-v3'.*push-v3"):
        suite_task_names("custom", ["reach-v3", "puhs-v3"])
    with pytest.raises(ValueError, match="reach-v2"):
        suite_task_names("custom", ["reach-v2"])
    for bad in (None, [], "reach-v3"):
        with pytest.raises(ValueError, match="custom"):
            suite_task_names("custom", bad)
    with pytest.raises(ValueError, match="push-v3#2"):
        suite_task_names("custom", ["push-v3#2"])


def test_suite_errors():
    with pytest.raises(ValueError, match="MT11"):
        suite_task_names("MT11")
    with pytest.raises(ValueError, match="MT10"):
        suite_task_names("MT10", ["reach-v3"])


def test_env_name_of():
    assert env_name_of("push-v3") == "push-v3"
    assert env_name_of("push-v3#2") == "push-v3"
    for bad in ("push-v3#1", "push-v3#x", "push-v3#02", "nope-v3", "nope-v3#2"):
        with pytest.raises(ValueError, match="#|nope"):
            env_name_of(bad)


def test_task_seed():
    assert [task_seed(10, i) for i in range(3)] == [10, 11, 12]
    with pytest.raises(ValueError):
        task_seed(0, -1)


def test_import_does_not_pull_torch():
    code = "import sys, mintrl.envs; assert 'torch' not in sys.modules, 'torch imported'"
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)


# --- building one task ----------------------------------------------------------------------


def test_single_env_build_builds_one_env(monkeypatch):
    def forbidden(*args, **kwargs):
        raise AssertionError("a full benchmark was constructed")

    for bench in ("MT1", "MT10", "MT25", "MT50", "ML1"):
        monkeypatch.setattr(metaworld, bench, forbidden)
    calls = []
    real = metaworld._make_tasks

    def spy(classes, *args, **kwargs):
        calls.append(list(classes))
        return real(classes, *args, **kwargs)

    monkeypatch.setattr(metaworld, "_make_tasks", spy)
    env = make_task_env("push-v3#2", seed=1, max_path_length=20)
    assert calls == [["push-v3"]]
    assert (env.name, env.env_name, env.num_goals) == ("push-v3#2", "push-v3", 50)
    assert (env.obs_dim, env.act_dim, env.max_path_length) == (39, 4, 20)
    assert env.reward_function_version == "v2"
    env.close()


def test_goals_match_benchmark_for_first_task(mt10_seed3, reach):
    env = make_task_env("reach-v3", seed=3)
    np.testing.assert_array_equal(
        goal_vectors(env._tasks), _benchmark_goals(mt10_seed3, "reach-v3")
    )
    assert len(np.unique(goal_vectors(env._tasks), axis=0)) == 50
    env.close()
    # Other seeds give other goals.
    assert not np.array_equal(goal_vectors(reach._tasks), goal_vectors(env._tasks))


def test_benchmark_goals_replay(mt10_seed3):
    # push-v3 is MT10's second env: its goals depend on what reach-v3 drew before it.
    tasks = benchmark_goal_tasks("MT10", "push-v3", seed=3)
    np.testing.assert_array_equal(goal_vectors(tasks), _benchmark_goals(mt10_seed3, "push-v3"))
    with pytest.raises(ValueError, match="assembly-v3"):
        benchmark_goal_tasks("MT10", "assembly-v3", seed=3)


def test_make_task_env_validation():
    with pytest.raises(ValueError, match="nope-v3"):
        make_task_env("nope-v3", seed=0)
    with pytest.raises(ValueError, match="v3"):
        make_task_env("reach-v3", seed=0, reward_function_version="v3")
    with pytest.raises(ValueError, match="max_path_length"):
        make_task_env("reach-v3", seed=0, max_path_length=501)
    with pytest.raises(ValueError, match="seed"):
        make_task_env("reach-v3", seed=-1)


def test_global_numpy_rng_untouched():
    np.random.seed(123)
    expected = np.random.random()
    np.random.seed(123)
    make_task_env("reach-v3", seed=5, max_path_length=5).close()
    assert np.random.random() == expected


# --- stepping -------------------------------------------------------------------------------


def _rollout(env: TaskEnv, steps: int, seed: int) -> tuple[list[int], np.ndarray]:
    rng = np.random.default_rng(seed)
    goals, obs = [], []
    for _ in range(2):
        obs.append(env.reset())
        goals.append(env.goal)
        for _ in range(steps):
            obs.append(env.step(rng.uniform(-1, 1, 4)).obs)
    return goals, np.stack(obs)


def test_determinism_same_seed_same_actions():
    a = make_task_env("push-v3", seed=11)
    b = make_task_env("push-v3", seed=11)
    goals_a, obs_a = _rollout(a, 40, seed=0)
    goals_b, obs_b = _rollout(b, 40, seed=0)
    assert goals_a == goals_b
    assert obs_a.dtype == np.float32 and obs_a.shape == (82, 39)
    assert obs_a.tobytes() == obs_b.tobytes()
    c = make_task_env("push-v3", seed=12)
    _, obs_c = _rollout(c, 1, seed=0)
    assert not np.array_equal(obs_a[0], obs_c[0])  # other goals (push goals are observed)
    for e in (a, b, c):
        e.close()


def test_goal_draws_cover_variations(reach):
    drawn = set()
    for _ in range(60):
        reach.reset()
        drawn.add(reach.goal)
    assert len(drawn) > 25 and drawn <= set(range(50))
    obs = reach.reset(goal=4)
    assert reach.goal == 4
    np.testing.assert_allclose(obs[36:39], reach.goal_position(), atol=1e-6)
    with pytest.raises(ValueError, match="goal"):
        reach.reset(goal=50)


def test_truncation_at_500_and_step_after_done(reach):
    reach.reset(goal=0)
    results = [reach.step(ZERO) for _ in range(500)]
    assert [r.truncated for r in results] == [False] * 499 + [True]
    assert not any(r.terminated for r in results)
    assert all(isinstance(r.reward, float) and isinstance(r.success, bool) for r in results)
    assert reach.episode_step == 500 and not reach.episode_running
    with pytest.raises(EpisodeEndedError, match="reset"):
        reach.step(ZERO)
    reach.reset()
    reach.step(ZERO)  # fine again after reset


def test_step_before_reset():
    env = make_task_env("reach-v3", seed=0, max_path_length=3)
    with pytest.raises(EpisodeEndedError):
        env.step(ZERO)
    env.reset()
    assert [env.step(ZERO).truncated for _ in range(3)] == [False, False, True]
    env.close()


def test_bad_actions(reach):
    reach.reset(goal=1)
    with pytest.raises(ValueError, match="finite"):
        reach.step(np.array([0.0, np.nan, 0.0, 0.0]))
    with pytest.raises(ValueError, match="finite"):
        reach.step(np.array([0.0, 0.0, np.inf, 0.0]))
    with pytest.raises(ValueError, match="shape"):
        reach.step(np.zeros(3))
    assert reach.episode_step == 0  # rejected actions did not step


def test_actions_are_clipped():
    a = make_task_env("reach-v3", seed=2, max_path_length=10)
    b = make_task_env("reach-v3", seed=2, max_path_length=10)
    a.reset(goal=0)
    b.reset(goal=0)
    for _ in range(5):
        assert a.step(np.array([5.0, -7.0, 2.0, 3.0])).obs.tobytes() == (
            b.step(np.array([1.0, -1.0, 1.0, 1.0])).obs.tobytes()
        )
    a.close()
    b.close()


def test_reward_function_version_v1_differs():
    v1 = make_task_env("reach-v3", seed=4, reward_function_version="v1", max_path_length=5)
    v2 = make_task_env("reach-v3", seed=4, max_path_length=5)
    assert v1.reward_function_version == "v1"
    v1.reset(goal=0)
    v2.reset(goal=0)
    r1, r2 = v1.step(ZERO), v2.step(ZERO)
    assert r1.obs.tobytes() == r2.obs.tobytes() and r1.reward != r2.reward
    assert 0.0 <= r2.reward <= 10.0  # v2 rewards are in [0, 10]
    v1.close()
    v2.close()


# --- evaluation -----------------------------------------------------------------------------


def test_evaluate_zero_policy(reach):
    res = evaluate(reach, zero_policy, episodes=3)
    assert res.episodes == 3 and len(res.episode_returns) == 3
    assert 0.0 <= res.success_rate <= 1.0
    assert res.mean_return == pytest.approx(np.mean(res.episode_returns))
    # Deterministic: goal i = i % num_goals, same policy => same returns.
    again = evaluate(reach, zero_policy, episodes=3)
    assert again.episode_returns == pytest.approx(res.episode_returns)


def test_evaluate_counts_success_at_any_step(reach):
    def to_goal(obs: np.ndarray) -> np.ndarray:
        # Move the hand (obs[0:3]) towards the goal (obs[36:39]), then away: success is early.
        a = np.zeros(4, dtype=np.float32)
        if to_goal.steps < 150:
            a[:3] = np.clip((obs[36:39] - obs[0:3]) * 50, -1, 1)
        else:
            a[:3] = np.clip((obs[0:3] - obs[36:39]) * 50, -1, 1)
        to_goal.steps += 1
        return a

    to_goal.steps = 0
    res = evaluate(reach, to_goal, episodes=1, max_steps=300)
    assert res.episode_successes == (True,) and res.success_rate == 1.0
    to_goal.steps = 0
    early = evaluate(reach, to_goal, episodes=1, max_steps=300, stop_on_success=True)
    assert early.success_rate == 1.0 and early.mean_return < res.mean_return


def test_evaluate_defaults_and_validation(reach):
    env = make_task_env("reach-v3", seed=1, max_path_length=2)
    res = evaluate(env, zero_policy)
    assert res.episodes == env.num_goals == 50
    assert 0.0 <= res.success_rate <= 1.0
    with pytest.raises(ValueError):
        evaluate(env, zero_policy, episodes=0)
    env.close()


def test_env_build_frees_mujocos_copy_of_the_xml_model(tmp_path):
    """make_task_env gives back what building leaves behind (mintrl.envs.memory): MuJoCo's copy
    of the last XML model is freed (its meshes, BVHs and textures: ~45 MB), the env still steps."""
    import mujoco

    from mintrl.envs.memory import release_build_memory

    with make_task_env("reach-v3", seed=0, max_path_length=5) as env:
        with pytest.raises(mujoco.FatalError, match="No XML model loaded"):
            mujoco.mj_saveLastXML(str(tmp_path / "last.xml"), env.raw_env.model)
        env.reset()
        assert env.step(np.zeros(4, np.float32)).obs.shape == (39,)
    release_build_memory()  # idempotent


def test_action_clip_is_np_clip(reach):
    a = np.array([-3.0, -1.0, 0.25, 7.5], np.float32)
    np.testing.assert_array_equal(reach._check_action(a), np.clip(a, -1.0, 1.0))


class _ScriptedEnv:
    """Goal variation ``g`` (plus ``shift``): episodes of ``3 + g`` steps (truncated), success
    only at step ``g + 1`` when ``g`` is odd (never the last step), reward 1 + the action."""

    def __init__(self, num_goals: int, shift: int) -> None:
        self.num_goals, self.shift = num_goals, shift
        self.goal, self.t = 0, 0

    def reset(self, goal=None):
        self.goal, self.t = (0 if goal is None else goal) + self.shift, 0
        return np.array([self.goal, 0.0], np.float32)

    def step(self, action):
        self.t += 1
        g = self.goal
        return (np.array([g, self.t], np.float32), 1.0 + float(action[0]), False,
                self.t >= 3 + g, g % 2 == 1 and self.t == g + 1)


def test_evaluate_many_equals_evaluate_per_task():
    """The evaluator's lockstep path (one policy call for every task) gives each task exactly
    :func:`evaluate`'s result: success at any step, episodes of different lengths, returns."""
    def batch_act(obs):
        return np.stack([[0.1 * o[0], 0.0] for o in obs])

    def make():
        return [_ScriptedEnv(num_goals=4, shift=s) for s in (0, 1, 2)]

    many = evaluate_many(make(), batch_act, episodes=6, max_steps=5)
    single = [evaluate(e, lambda o: batch_act(o[None])[0], episodes=6, max_steps=5)
              for e in make()]
    assert many == single
    assert [r.episode_successes[:4] for r in many] == [(False, True, False, True),
                                                        (True, False, True, False),
                                                        (False, True, False, False)]
    assert many[0].episode_returns[:2] == pytest.approx((3.0, 4.0 + 0.1 * 4))


def test_goal_draws_follow_the_stream_given_and_the_variations_stay_the_seeds():
    """An actor passes its own stream for the per-episode goal draws: a restarted actor, or a
    second actor on the task, does not replay the seed's goal sequence."""
    def goals(env, n=12):
        drawn = []
        for _ in range(n):
            env.reset()
            drawn.append(env.goal)
        return drawn

    seeded = [make_task_env("reach-v3", seed=5) for _ in range(2)]
    streamed = [make_task_env("reach-v3", seed=5, goal_rng=np.random.default_rng(s))
                for s in (1, 2)]
    try:
        assert goals(seeded[0]) == goals(seeded[1])  # the seed's stream: the same every time
        one, two = goals(streamed[0]), goals(streamed[1])
        rng = np.random.default_rng(1)
        assert one == [int(rng.integers(50)) for _ in range(12)] and one != two
        variations = [t.data for t in seeded[0]._tasks]
        assert all([t.data for t in e._tasks] == variations for e in streamed)
    finally:
        for e in seeded + streamed:
            e.close()
