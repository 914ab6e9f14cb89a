"""Goal-conditioned pushing (paper 6.2, appendix B): ranges, the 200-goal discretisation, the env."""

import numpy as np
import pytest

from mintrl.envs import push


def test_buckets_are_200_seeded_goals_inside_the_paper_ranges():
    b = push.goal_buckets()
    assert b.shape == (200, 4) and push.NUM_BUCKETS == 200
    low, high = push.goal_low_high()
    np.testing.assert_array_equal(low, [-0.2, 0.6, -0.2, 0.85])
    np.testing.assert_array_equal(high, [0.2, 0.7, 0.2, 0.95])
    assert np.all(b >= low) and np.all(b <= high)
    # they fill the box: every coordinate spans most of its range, every quarter is used
    span = (b.max(0) - b.min(0)) / (high - low)
    assert np.all(span > 0.95)
    quarters = np.floor((b - low) / (high - low) * 4).clip(0, 3)
    for d in range(4):
        assert np.bincount(quarters[:, d].astype(int), minlength=4).min() >= 30
    np.testing.assert_array_equal(b, push.goal_buckets())  # deterministic
    assert not np.allclose(b, push.goal_buckets(seed=1))
    assert len(np.unique(b, axis=0)) == 200
    assert np.all(b[:, 3] - b[:, 1] >= 0.15)  # target always beyond the puck: reset never loops


def test_nearest_bucket_maps_each_bucket_to_itself():
    b = push.goal_buckets()
    np.testing.assert_array_equal(push.nearest_bucket(b), np.arange(200))
    near = b[17] + np.array([1e-4, -1e-4, 1e-4, 0.0])
    assert push.nearest_bucket(near)[0] == 17


def test_schedules_of_the_paper():
    rng = np.random.default_rng(0)
    roll = push.rollout_buckets(rng)
    assert roll.shape == (27,)  # 9 goals x 3 paths
    goals = roll.reshape(9, 3)
    assert np.all(goals == goals[:, :1]) and len(set(goals[:, 0])) == 9
    sizes = np.zeros(200, dtype=int)
    sizes[[3, 5, 7]] = 10
    np.testing.assert_array_equal(push.update_buckets(rng, sizes), [3, 5, 7])
    sizes[:] = 1
    upd = push.update_buckets(rng, sizes)
    assert len(set(upd.tolist())) == 9 == push.GOALS_PER_UPDATE and push.BATCH_PER_GOAL == 128
    with pytest.raises(ValueError, match="no bucket"):
        push.update_buckets(rng, np.zeros(200))
    ind = push.independent_buckets()
    assert len(set(ind.tolist())) == 10 and ind.min() >= 0 and ind.max() < 200
    np.testing.assert_array_equal(ind, push.independent_buckets())


def test_suite_names():
    s = push.make_push_suite()
    assert len(s) == 200 and s.tasks[17].name == "push-goal-017" and s.tasks[17].index == 17
    assert push.bucket_index("push-goal-199") == 199
    with pytest.raises(ValueError):
        push.bucket_index("push-v3")
    ten = push.make_push_suite(buckets=push.independent_buckets())
    assert len(ten) == 10 and ten.tasks[0].index == 0


def test_env_puts_puck_and_target_at_the_bucket_goal_even_at_the_corners():
    corners = np.array([[-0.2, 0.6, 0.2, 0.95], [0.2, 0.7, -0.2, 0.85], [0.0, 0.65, 0.0, 0.9]])
    for k, g in enumerate(corners):
        with push.make_push_env(k, seed=3, buckets=corners, max_path_length=20) as env:
            obs = env.reset()
            np.testing.assert_allclose(env.puck_position()[:2], g[:2], atol=1e-3)
            np.testing.assert_allclose(env.goal_position()[:2], g[2:], atol=1e-6)
            np.testing.assert_allclose(obs[-3:-1], g[2:], atol=1e-6)  # the target is observed
            np.testing.assert_allclose(env.goal_vector, g.astype(np.float32))
            start = np.linalg.norm(np.r_[g[:2], push.TABLE_Z] - np.r_[g[2:], push.TABLE_Z])
            assert env.distance == pytest.approx(start, abs=2e-3)
            for _ in range(20):
                r = env.step(np.zeros(4, dtype=np.float32))
                # observed after every step too (Meta-World clips observations to its goal box)
                np.testing.assert_allclose(r.obs[-3:-1], g[2:], atol=1e-6)
            assert r.truncated and not r.success
            assert env.last_info["distance"] == pytest.approx(start, abs=5e-3)  # untouched puck
            assert env.last_info["success"] is False


def test_env_by_name_and_reset_repeats_the_goal():
    with push.make_push_env("push-goal-042", seed=0) as env:
        assert env.name == "push-goal-042" and env.num_goals == 1
        g = push.goal_buckets()[42]
        for _ in range(2):
            env.reset()
            np.testing.assert_allclose(env.goal_position()[:2], g[2:], atol=1e-6)
    with pytest.raises(ValueError, match="closer than"):
        push.bucket_task(np.array([0.0, 0.7, 0.0, 0.8]))
    with pytest.raises(ValueError, match="bucket must be"):
        push.make_push_env(200)


def test_actor_loop_streams_bucket_goals_and_conditions_the_policy_on_them():
    """Actor groundwork: a hosted push bucket stamps its goal on every row, the numpy
    goal_mint policy acts on it, and the learner's decoder accepts the chunks."""
    from mintrl import wire
    from mintrl.envs import make_task_env
    from mintrl.metrics import ActorMetrics
    from mintrl.nn import make_net
    from mintrl.policy import NumpyPolicy
    from services.actor.loop import EnvLoop, HostedTask

    net = make_net("goal_mint", 39, 8, push.NUM_BUCKETS, 8, 1, goal_dim=push.GOAL_DIM)
    spec = {**net.net_spec(), "act_dim": 4, "log_std_min": -10.0, "log_std_max": 2.0}
    policy = NumpyPolicy(spec, net.export())
    sent = []
    loop = EnvLoop("r", "a", ActorMetrics(), lambda task, payload: sent.append(payload),
                   chunk_size=5, flush_seconds=60.0, rng=np.random.default_rng(0))
    envs = [make_task_env(push.bucket_name(k), seed=0, max_path_length=50) for k in (7, 150)]
    loop.hosted = [HostedTask(k, e.name, e, e.goal_vector) for k, e in zip((7, 150), envs, strict=True)]
    control = wire.Control(run="r", state="run", allowance=(10,) * push.NUM_BUCKETS,
                           received=(0,) * push.NUM_BUCKETS, warmup=0)
    for _ in range(5):
        assert loop.step(policy, 1, control) == 2
    msgs = [wire.decode_transitions(p, key_task=None, num_tasks=push.NUM_BUCKETS, obs_dim=39,
                                    act_dim=4, goal_dim=push.GOAL_DIM) for p in sent]
    assert sorted(m.task for m in msgs) == [7, 150]
    for m in msgs:
        assert m.n == 5
        np.testing.assert_allclose(m.goal, np.repeat(push.goal_buckets()[m.task][None], 5, 0),
                                   rtol=1e-6)
    for h in loop.hosted:
        h.env.close()


def test_push10_suite_is_the_independent_baseline_and_builds_its_envs():
    from mintrl.envs import make_suite, make_task_env, task_seed

    suite = make_suite("push10")
    assert suite.name == "push10" and len(suite) == push.INDEPENDENT_GOALS
    assert suite.names == [push.bucket_name(int(k)) for k in push.independent_buckets()]
    with make_task_env(suite.names[0], seed=task_seed(0, 0), max_path_length=10) as env:
        assert isinstance(env, push.PushEnv) and env.name == suite.names[0]
        env.reset()
        g = push.goal_buckets()[push.bucket_index(suite.names[0])]
        np.testing.assert_allclose(env.goal_position()[:2], g[2:], atol=1e-6)
