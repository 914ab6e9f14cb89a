"""Goal-conditioned pushing on the runtime: the learner's schedule (9 of 200 buckets per update,
pooled pacing), the actors' bucket rotation, the evaluator's push path, and the reward switch."""

import time

import numpy as np
import pytest

from mintrl import wire
from mintrl.bus import LocalBus, LocalNetwork
from mintrl.envs import push
from mintrl.metrics import ActorMetrics
from services.actor.config import ActorConfig
from services.actor.rotation import RotatingLoop
from services.actor.service import ActorService
from services.evaluator.evaluation import Evaluation
from services.learner.config import LearnerConfig
from services.learner.ratelimit import UpdateToData
from services.learner.schedule import Schedule
from services.learner.service import LearnerService
from tests.helpers import running

RUN = "pushrt"


def test_schedule_samples_nine_buckets_with_data_and_pools_the_pacing():
    s = Schedule(200, goal_conditioned=True, goals_per_update=9, pooled_steps=27, seed=0)
    sizes = np.zeros(200, np.int64)
    sizes[[3, 50, 199]] = 5
    assert s.tasks(sizes).tolist() == [3, 50, 199]  # fewer hold data: all of them
    sizes[:] = 1
    picks = {tuple(s.tasks(sizes)) for _ in range(20)}
    assert all(len(p) == 9 and len(set(p)) == 9 for p in picks) and len(picks) > 1
    received = np.zeros(200, np.int64)
    received[7] = 27 * 10 + 5  # one bucket holding everything still counts: pooled
    assert s.paced(received).tolist() == [10]
    pace = UpdateToData(1.0, warmup=4, lead=2, budget_per_task=s.budget(27 * 20))
    assert pace.can_update(5, s.paced(received)) and not pace.can_update(6, s.paced(received))
    assert s.budget(27 * 20) == 20 and s.budget(0) == 0
    # control spreads the pooled allowance evenly; summed over all buckets it covers the pool
    assert s.per_task(100) * 200 >= 100 * 27 > (s.per_task(100) - 1) * 200
    flat = Schedule(10, goal_conditioned=False)
    assert flat.tasks(sizes[:10]) is None and flat.per_task(100) == 100
    assert flat.paced(received[:10]) is not None and flat.budget(95) == 10


@pytest.mark.parametrize(("suite", "method", "match"), [
    ("push", "mint", "goal-conditioned"), ("MT10", "goal_mint", "conditions on goals")])
def test_learner_refuses_a_method_that_does_not_fit_the_suite(tmp_path, suite, method, match):
    cfg = LearnerConfig(run=RUN, suite=suite, method=method, hidden=8, depth=1, metrics_port=0,
                        runs_dir=str(tmp_path))
    with pytest.raises(ValueError, match=match):
        LearnerService(cfg, LocalBus(LocalNetwork()))


def _control(num, allowance, received, warmup=0):
    return wire.Control(run=RUN, state="run", allowance=(allowance,) * num,
                        received=tuple(received), warmup=warmup)


def test_rotation_lanes_share_seq_per_bucket_and_rotate_at_episode_end():
    sent = []
    loop = RotatingLoop(RUN, "a", ActorMetrics(), lambda task, payload: sent.append(payload),
                        5, 60.0, np.random.default_rng(0), goals=2, paths=2)
    owned = {k: push.bucket_name(k) for k in (4, 9, 17, 30, 111)}
    loop.set_owned(owned, lambda k: push.make_push_env(k, max_path_length=7))
    assert len(loop.hosted) == 4 and loop.tasks() == (4, 9, 17, 30, 111)
    first = [h.task for h in loop.hosted]
    assert first[0] == first[1] and first[2] == first[3] and first[0] != first[2]
    control = _control(200, 10**6, [0] * 200)
    for _ in range(7 * 6):
        assert loop.step(None, 0, control) == 4
    loop.flush(force=True)
    msgs = [wire.decode_transitions(p, key_task=None, num_tasks=200, obs_dim=39, act_dim=4,
                                    goal_dim=push.GOAL_DIM) for p in sent]
    assert {m.task for m in msgs} <= set(owned) and len({m.task for m in msgs}) > 2
    for k in {m.task for m in msgs}:
        seqs = [m.seq for m in msgs if m.task == k]
        assert seqs == list(range(len(seqs))), k  # one counter per bucket, shared by lanes
    for m in msgs:
        np.testing.assert_allclose(m.goal, np.repeat(push.goal_buckets()[m.task][None], m.n, 0),
                                   rtol=1e-6)
    assert sum(m.n for m in msgs) == 4 * 7 * 6
    for h in loop.hosted:
        h.env.close()


def test_rotation_lanes_stay_in_lockstep_after_an_action_fails_part_way():
    """The env refuses one lane's action (NaN) after the lanes before it stepped: every lane
    starts afresh on a new bucket, and from then on their episodes end on the same step."""
    from services.actor.loop import PolicyActError

    loop = RotatingLoop(RUN, "a", ActorMetrics(), lambda *_: None, 5, 60.0,
                        np.random.default_rng(0), goals=2, paths=2)
    loop.set_owned({k: push.bucket_name(k) for k in (4, 9, 17, 30)},
                   lambda k: push.make_push_env(k, max_path_length=7))
    control = _control(200, 10**6, [0] * 200)
    for _ in range(3):
        loop.step(None, 0, control)

    class Policy:
        def __init__(self, fail=False):
            self.fail = fail

        def act(self, obs, rng=None, goal=None):
            if self.fail:
                raise FloatingPointError("overflow")
            actions = np.zeros((len(obs), 4), np.float32)
            actions[2] = np.nan
            return actions

    with pytest.raises(PolicyActError):  # before any lane stepped: the episodes go on
        loop.step(Policy(fail=True), 1, control)
    assert [h.env.episode_step for h in loop.hosted] == [3, 3, 3, 3]
    with pytest.raises(PolicyActError):
        loop.step(Policy(), 1, control)
    assert [h.env.episode_step for h in loop.hosted] == [0, 0, 0, 0]
    ends = []
    for _ in range(14):
        loop.step(None, 0, control)
        ends.append([h.env.episode_step == 0 for h in loop.hosted])
    assert all(len(set(e)) == 1 for e in ends), ends  # all lanes end together ...
    assert sum(e[0] for e in ends) == 2  # ... every 7 steps
    for h in loop.hosted:
        h.env.close()


def test_rotation_paces_on_the_owned_buckets_summed():
    loop = RotatingLoop(RUN, "a", ActorMetrics(), lambda *_: None, 50, 60.0,
                        np.random.default_rng(0), goals=1, paths=2)
    loop.set_owned({1: push.bucket_name(1), 2: push.bucket_name(2)},
                   lambda k: push.make_push_env(k, max_path_length=50))
    received = [0] * 200
    received[1] = 30  # bucket 1 over its own share, bucket 2 under: the sum decides
    assert list(loop.budgets(_control(200, 20, received))) == [10, 10]
    received[2] = 10
    assert list(loop.budgets(_control(200, 20, received))) == [0, 0]
    assert loop.step(None, 0, _control(200, 20, received)) == 0
    assert loop.warm(_control(200, 20, received, warmup=25), np.arange(2))
    assert not loop.warm(_control(200, 20, received, warmup=20), np.arange(2))
    for h in loop.hosted:
        h.env.close()


def test_the_pools_room_is_shared_over_the_owned_buckets_whatever_the_coverage():
    """Dividing the pooled allowance by the buckets with an actor made every bucket's allowance
    jump when coverage changed: an actor of 7 buckets dying 10 M env steps into a run gave the
    others about 353 k steps of room, against a lead of 2,700."""
    s = Schedule(200, goal_conditioned=True, pooled_steps=27)
    received = np.random.default_rng(0).integers(40_000, 60_000, 200)
    pool = int(received.sum()) // 27 + 100  # the pool may take 100 units (2,700 steps) more
    for uncovered in ([], list(range(7)), list(range(0, 200, 3))):
        allowance = np.array(s.allowances(pool, received, uncovered))
        owned = np.setdiff1d(np.arange(200), uncovered)
        room = int((allowance - received)[owned].sum())
        assert pool * 27 - received.sum() <= room < pool * 27 - received.sum() + len(owned)
        np.testing.assert_array_equal(allowance[uncovered], received[uncovered])
    flat = Schedule(10, goal_conditioned=False)
    assert flat.allowances(50, np.zeros(10, np.int64), [3]) == (50,) * 10


def test_buckets_without_an_actor_do_not_hold_the_pool_back(tmp_path):
    """The pooled allowance was spread over all 200 buckets, so actors owning 150 could reach
    only 3/4 of it, short of what the first update needs: learner and actors waited for each
    other for good (compose's push default owns 70). Spread over the owned buckets, what the
    owners may step, summed, covers the pool."""
    cfg = LearnerConfig(run=RUN, suite="push", method="goal_mint", hidden=8, depth=1,
                        batch_per_task=4, metrics_port=0, runs_dir=str(tmp_path),
                        checkpoint_minutes=0)  # warm-up 1,000 and lead 100 pooled steps
    net = LocalNetwork()
    learner = LearnerService(cfg, LocalBus(net))
    learner.wire_up()
    latest = LocalBus(net).subscribe_latest(wire.control_key(RUN))
    try:
        learner.coordinator.alive("a")
        owned = learner.coordinator.request("a", 150)
        assert len(owned) == 150
        learner.publish_control()
        control = wire.decode_control(latest.take()[1])
        owners_may = sum(control.allowance[k] - control.received[k] for k in owned)
        need = (cfg.warmup_steps + 1) * cfg.pooled_steps  # env steps before the first update
        assert owners_may >= need
        assert control.warmup * len(owned) >= cfg.warmup_steps * cfg.pooled_steps
    finally:
        learner.close()


class _Env:
    """A stand-in env that records being closed; ``bad_reset`` fails its first reset."""

    obs_dim, act_dim = 39, 4

    def __init__(self, k, bad_reset=False):
        self.name, self.goal_vector, self.closed = push.bucket_name(k), np.zeros(4), False
        self.bad_reset = bad_reset

    def reset(self):
        if self.bad_reset:
            raise RuntimeError("mujoco: unstable simulation")
        return np.zeros(39, np.float32)

    def close(self):
        self.closed = True


def _failing_at(n, built, bad_reset=False):
    """Builds stand-in envs; the ``n``-th build fails (or, ``bad_reset``, its reset)."""
    def make(k, **_):
        if len(built) == n and not bad_reset:
            raise ValueError("seed must be in [0, 2**32)")
        built.append(_Env(k, bad_reset=bad_reset and len(built) == n))
        return built[-1]
    return make


@pytest.mark.parametrize("bad_reset", [False, True])
def test_rotation_lanes_that_fail_part_way_leave_the_loop_as_it_was(bad_reset):
    loop = RotatingLoop(RUN, "a", ActorMetrics(), lambda *_: None, 5, 60.0,
                        np.random.default_rng(0), goals=2, paths=2)
    built = []
    with pytest.raises(RuntimeError if bad_reset else ValueError):
        loop.set_owned({k: push.bucket_name(k) for k in (4, 9, 17)},
                       _failing_at(2, built, bad_reset))
    assert len(built) == 2 + bad_reset and all(e.closed for e in built)  # every env built, closed
    assert loop.hosted == [] and loop.tasks() == () and loop.names == {}
    loop.set_owned({k: push.bucket_name(k) for k in (4, 9, 17)}, _failing_at(99, built))
    assert len(loop.hosted) == 4 and loop.tasks() == (4, 9, 17)


def _push_learner_and_actor(tmp_path):
    net = LocalNetwork()
    cfg = LearnerConfig(run=RUN, suite="push", method="goal_mint", hidden=8, depth=1,
                        batch_per_task=4, metrics_port=0, runs_dir=str(tmp_path),
                        checkpoint_minutes=0)
    learner = LearnerService(cfg, LocalBus(net))
    learner.wire_up()
    actor = ActorService(ActorConfig(run=RUN, slots=200, chunk_size=5, goals_per_rollout=2,
                                     paths_per_goal=2), LocalBus(net))
    actor.wire_up()
    return learner, actor


def _hosted_gauge(actor):
    return actor.metrics.tasks_hosted._value.get()


def test_a_goal_assignment_the_actor_cannot_build_keeps_its_plain_loop(tmp_path, monkeypatch,
                                                                      caplog):
    """An actor hosting a plain task that is assigned goal buckets whose lanes fail part-way
    keeps its task, its env open, its loop and its assignment."""
    from services.actor import service as actor_service
    from services.actor.loop import HostedTask

    learner, actor = _push_learner_and_actor(tmp_path)
    plain, old = actor.loop, _Env(0)
    plain.hosted = [HostedTask(7, "reach-v3", old)]
    built = []
    monkeypatch.setattr(actor_service, "make_push_env", _failing_at(3, built))
    actor.ask()
    assert "cannot host the assigned tasks (ValueError: seed must be in" in caplog.text
    assert actor.loop is plain and [h.task for h in plain.hosted] == [7] and not old.closed
    assert actor.assign is None and len(built) == 3 and all(e.closed for e in built)
    monkeypatch.setattr(actor_service, "make_push_env", _failing_at(99, built))
    actor.ask()  # buildable: the plain loop's env closes only now
    assert isinstance(actor.loop, RotatingLoop) and len(actor.loop.hosted) == 4 and old.closed
    assert actor.assign is not None and len(actor.loop.tasks()) == 200
    assert _hosted_gauge(actor) == 200 and actor.params._tasks == actor.loop.tasks()
    learner.close()
    actor.close()


def test_a_plain_assignment_replaces_the_rotating_loop(tmp_path, monkeypatch):
    """An actor rotating over goal buckets that is assigned plain tasks (a learner of another
    suite under the run name) hosts them in a plain loop; the lanes close, none is kept as a
    task because its bucket number matches a task index."""
    from services.actor import service as actor_service
    from services.actor.loop import EnvLoop

    learner, actor = _push_learner_and_actor(tmp_path)
    lanes = []
    monkeypatch.setattr(actor_service, "make_push_env", _failing_at(99, lanes))
    actor.ask()
    assert isinstance(actor.loop, RotatingLoop) and len(lanes) == 4
    same = actor.loop.hosted[0].task  # a task index equal to a lane's bucket
    plain = wire.Assign(suite="MT10", tasks=(wire.TaskRef(same, "reach-v3"),), obs_dim=39,
                        act_dim=4, max_path_length=20, seed=0)
    envs = []
    monkeypatch.setattr(actor_service, "make_task_env", lambda name, **_: _failing_at(99, envs)(0))
    actor._apply(plain)
    assert type(actor.loop) is EnvLoop and [h.env for h in actor.loop.hosted] == envs
    assert all(e.closed for e in lanes) and not envs[0].closed
    assert _hosted_gauge(actor) == 1 and actor.params._tasks == (plain.tasks[0].task,)
    learner.close()
    actor.close()


def test_assign_carries_the_reward_version_and_rejects_unknown_ones():
    a = wire.Assign(suite="push", tasks=(), obs_dim=39, act_dim=4, max_path_length=500, seed=0,
                    goal_dim=4, reward_version="v1")
    assert wire.decode_assign(a.encode()).reward_version == "v1"
    import msgpack

    body = msgpack.unpackb(a.encode())
    del body["reward_version"]
    assert wire.decode_assign(msgpack.packb(body)).reward_version == "v2"  # older learners
    body["reward_version"] = "v3"
    with pytest.raises(wire.WireError, match="reward_version"):
        wire.decode_assign(msgpack.packb(body))


@pytest.mark.parametrize("method", ["goal_mint", "goal_concat_all", "goal_film"])
def test_push_run_in_process_learner_actor_evaluator(tmp_path, method):
    """The whole goal-conditioned path: 200-bucket learner (goal_mint or the concat-all-fc
    baseline, 9 buckets per update), one actor rotating 2 goals x 2 paths over its buckets with
    V1 rewards, the evaluator's push evaluation with final distances."""
    net = LocalNetwork()
    cfg = LearnerConfig(run=RUN, suite="push", method=method, hidden=16, depth=1,
                        batch_per_task=8, warmup_steps=10, lead_steps=5, param_period=2,
                        pooled_steps=4, max_path_length=20, reward_version="v1",
                        metrics_port=0, runs_dir=str(tmp_path), checkpoint_minutes=0)
    learner = LearnerService(cfg, LocalBus(net))
    assert learner.replay.spec.capacity == 10_000 and learner.replay.spec.goal_dim == 4
    learner.wire_up()
    latest = LocalBus(net).subscribe_latest(wire.params_key(RUN))
    actor = ActorService(ActorConfig(run=RUN, slots=200, chunk_size=5, goals_per_rollout=2,
                                     paths_per_goal=2), LocalBus(net))
    actor.wire_up()
    with running(learner, actor):
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and (learner.state.updates < 30 or np.count_nonzero(
                learner.replay.size) < 4):  # two rotations of 2 goals at least, however loaded
            time.sleep(0.1)
        assert learner.state.updates >= 30
        assert isinstance(actor.loop, RotatingLoop) and len(actor.loop.hosted) == 4
        assert len(actor.loop.tasks()) == 200
        assert all(h.env.reward_function_version == "v1" for h in actor.loop.hosted)
        assert learner.ingest.rejected == {}
        filled = np.flatnonzero(learner.replay.size)
        assert len(filled) >= 4  # lanes rotated over several buckets
        # pooled pacing: updates track pooled steps beyond warm-up, not the emptiest bucket
        updates = learner.state.updates  # read first: both only grow while the run goes on
        pooled = int(learner.ingest.received.sum()) // cfg.pooled_steps
        assert updates <= pooled - cfg.warmup_steps
        k = int(filled[0])
        np.testing.assert_allclose(learner.replay.data["goal"][k, 0], push.goal_buckets()[k],
                                   rtol=1e-6)
        got = None
        while time.monotonic() < deadline and got is None:
            got = latest.take()
            time.sleep(0.05)
        params = wire.decode_params(got[1], run=RUN)
    assert params.run_info["reward_version"] == "v1"
    ev = Evaluation(episodes=12, max_steps=20)
    try:
        report = ev.run(params)
    finally:
        ev.close()
    assert len(report.success) == 12 and all(n.startswith(push.BUCKET_PREFIX) for n in report.success)
    assert report.extras["reward_function_version"] == "v1"
    dist = report.extras["final_distance_per_goal"]
    assert set(dist) == set(report.success) and all(0 < d < 1.5 for d in dist.values())
    assert report.extras["final_distance"] == pytest.approx(np.mean(list(dist.values())))
    assert report.episodes_per_task == 1


def test_checkpoint_keeps_which_buckets_the_next_updates_sample(tmp_path):
    cfg = LearnerConfig(run=RUN, suite="push", method="goal_mint", hidden=8, depth=1,
                        batch_per_task=4, metrics_port=0, runs_dir=str(tmp_path),
                        checkpoint_minutes=0)
    a = LearnerService(cfg, LocalBus(LocalNetwork()))
    rng = np.random.default_rng(0)
    for k in range(0, 200, 3):
        a.replay.insert(k, {"obs": rng.standard_normal((2, 39), np.float32),
                            "action": np.zeros((2, 4), np.float32),
                            "reward": np.zeros(2, np.float32),
                            "next_obs": np.zeros((2, 39), np.float32),
                            "terminated": np.zeros(2, bool),
                            "goal": np.repeat(push.goal_buckets()[k][None], 2, 0).astype(np.float32)})
    a.schedule.tasks(a.replay.size)
    a.save_checkpoint()
    expected = [a.schedule.tasks(a.replay.size).tolist() for _ in range(3)]
    b = LearnerService(cfg, LocalBus(LocalNetwork()))
    assert b.restore()
    assert [b.schedule.tasks(b.replay.size).tolist() for _ in range(3)] == expected


def test_ingest_takes_a_bucket_chunk_only_with_that_buckets_goal(tmp_path):
    """Every row of a bucket's chunk carries the bucket's goal (the update conditions each
    group on one goal): a chunk with other goals is refused, nothing stored."""
    learner, actor = _push_learner_and_actor(tmp_path)
    actor.close()
    goal = push.bucket_goals([push.bucket_name(3)])[0]
    n = 4

    def chunk(seq, goals):
        return wire.Transitions(
            run=RUN, actor="a", task=3, seq=seq, policy_version=0,
            obs=np.zeros((n, 39)), action=np.zeros((n, 4)), reward=np.zeros(n),
            next_obs=np.zeros((n, 39)), terminated=np.zeros(n, bool), truncated=np.zeros(n, bool),
            success=np.zeros(n, bool), goal=goals).encode()

    key = wire.transitions_key(RUN, 3)
    other = np.tile(push.bucket_goals([push.bucket_name(4)]), (n, 1))
    mixed = np.tile(goal, (n, 1))
    mixed[2] += 0.01
    assert not learner.ingest.handle(key, chunk(0, other))
    assert not learner.ingest.handle(key, chunk(1, mixed))
    assert learner.ingest.rejected == {"field": 2} and learner.replay.size[3] == 0
    assert learner.ingest.handle(key, chunk(2, np.tile(goal.astype(np.float64) + 1e-7, (n, 1))))
    assert learner.replay.size[3] == n
    np.testing.assert_array_equal(learner.replay.data["goal"][3, :n], np.tile(goal, (n, 1)))
    learner.close()
