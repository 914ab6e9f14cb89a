"""The actor's env loop bookkeeping (services/actor/loop.py), on a fake env: fast, no MuJoCo."""

import time

import numpy as np
import pytest

from mintrl import wire
from mintrl.envs import StepResult
from mintrl.metrics import ActorMetrics
from services.actor import loop as loop_mod
from services.actor.loop import IN_FLIGHT_S, LOST_S, REFLECT_S, EnvLoop, HostedTask, close_envs

OBS, ACT, EPISODE = 5, 2, 7


class FakeEnv:
    """Observation = [episode step, goal, 0...]; episodes of EPISODE steps, success at step 3."""

    obs_dim, act_dim = OBS, ACT

    def __init__(self) -> None:
        self.t = 0
        self.resets = 0

    def reset(self, goal=None) -> np.ndarray:
        self.t = 0
        self.resets += 1
        return self._obs()

    def _obs(self) -> np.ndarray:
        o = np.zeros(OBS, np.float32)
        o[0], o[1] = self.t, self.resets
        return o

    def step(self, action) -> StepResult:
        self.t += 1
        return StepResult(self._obs(), float(action[0]), False, self.t >= EPISODE, self.t == 3)


class Clock:
    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


class ZeroPolicy:
    def act(self, obs, rng=None, goal=None):
        return np.full((obs.shape[0], ACT), 0.5, np.float32)


@pytest.fixture
def clock(monkeypatch):
    c = Clock()
    monkeypatch.setattr(loop_mod.time, "monotonic", c)
    return c


def _control(allowance, received=0, warmup=0, num=3):
    return wire.Control(run="r", state="run", allowance=(allowance,) * num,
                        received=(received,) * num, warmup=warmup)


def _summed_in_flight(h: HostedTask, counted_before: float) -> int:
    """The definition, summed over the deque each call: buffered rows plus the rows of every
    chunk sent at or after ``counted_before``."""
    return h.buffered() + sum(n for t, n, *_ in h.recent if t >= counted_before)


def test_in_flight_running_count_equals_the_summed_definition(clock):
    sent = []
    loop = EnvLoop("r", "a", ActorMetrics(), lambda task, b: sent.append(b), chunk_size=4,
                   flush_seconds=0.3, rng=np.random.default_rng(0))
    loop.hosted = [HostedTask(0, "t0", FakeEnv()), HostedTask(2, "t2", FakeEnv())]
    rng = np.random.default_rng(1)
    control = _control(10**9)
    checked = 0
    for _ in range(400):
        clock.now += float(rng.choice([0.0, 0.01, 0.07, 0.2, 0.6]))
        if rng.random() < 0.3:
            control = _control(10**9)  # a new control message arrives now and then
        counted = clock.now - REFLECT_S if rng.random() < 0.5 else clock.now - 1.0
        for h in loop.hosted:
            expected = _summed_in_flight(h, counted)
            assert h.in_flight(counted) == expected
            assert h.recent_rows == sum(e[1] for e in h.recent)
            checked += expected > h.buffered()  # some chunks really were in flight
        loop.step(ZeroPolicy(), 3, control)
        if rng.random() < 0.1:
            loop.flush(force=True)
    assert checked > 50 and len(sent) > 100
    # the budget is the allowance left after what was received and what is in flight: the
    # chunks sent in the last IN_FLIGHT_S, or since REFLECT_S before this control message
    # first reached the loop, whichever is longer
    control = _control(1000, received=10)
    counted = min(clock.now - IN_FLIGHT_S, clock.now - REFLECT_S)
    assert list(loop.budgets(control)) == [1000 - 10 - _summed_in_flight(h, counted)
                                           for h in loop.hosted]
    assert list(loop.budgets(None)) == [0, 0]


def _stepped_until_throttled(loop, control, clock):
    steps = 0
    while loop.step(ZeroPolicy(), 1, control):
        steps += 1
        clock.now += 0.001
    return steps


def test_a_throttled_task_with_large_chunks_resumes_without_waiting_for_the_flush(clock):
    """With chunks of 1,000 rows and a lead of 100 the budget never reached chunk_size // 5
    (200): every cycle waited flush_seconds (1 s) before stepping again (94 updates/s)."""
    loop = EnvLoop("r", "a", ActorMetrics(), lambda task, b: None, chunk_size=1000,
                   flush_seconds=1.0, rng=np.random.default_rng(0))
    loop.hosted = [HostedTask(0, "t0", FakeEnv())]
    assert _stepped_until_throttled(loop, _control(100, num=1), clock) == 100
    clock.now += IN_FLIGHT_S + 0.01  # the chunks counted, well before flush_seconds
    assert _stepped_until_throttled(loop, _control(200, received=100, num=1), clock) == 100


def test_a_control_that_stops_changing_does_not_let_the_actor_step_again(clock):
    """A control message that is not followed by newer ones (a learner stalled for a second)
    let the actor step the same allowance again each time its sent chunks aged past 0.5 s.
    A new control message that counts them frees them (after IN_FLIGHT_S, as before)."""
    loop = EnvLoop("r", "a", ActorMetrics(), lambda task, b: None, chunk_size=10,
                   flush_seconds=60.0, rng=np.random.default_rng(0))
    loop.hosted = [HostedTask(0, "t0", FakeEnv())]
    control = _control(100, num=1)
    assert _stepped_until_throttled(loop, control, clock) == 100
    for _ in range(4):
        clock.now += 0.7
        assert list(loop.budgets(control)) == [0]
        assert _stepped_until_throttled(loop, control, clock) == 0
    after = _control(200, received=100, num=1)
    assert list(loop.budgets(after)) == [100]


EPOCH = 7  # the loops' process id in the ack tests


def _acked(allowance, received, acks, epoch=EPOCH):
    """A control of one task acking ``{actor: {task: seq}}``, each of process ``epoch``."""
    return wire.Control(run="r", state="run", allowance=(allowance,), received=(received,),
                        acks={a: {t: (s, epoch) for t, s in v.items()} for a, v in acks.items()})


def test_acked_chunks_leave_in_flight_at_once_and_the_others_after_lost_s(clock):
    loop = EnvLoop("r", "a", ActorMetrics(), lambda task, b: None, chunk_size=10,
                   flush_seconds=60.0, rng=np.random.default_rng(0), epoch=EPOCH)
    loop.hosted = [HostedTask(0, "t0", FakeEnv())]
    assert _stepped_until_throttled(loop, _acked(40, 0, {}), clock) == 40  # seqs 0-3
    clock.now += 1.0  # past IN_FLIGHT_S: under acks, time alone frees nothing yet
    assert list(loop.budgets(_acked(60, 20, {"b": {0: 3}}))) == [0]  # another actor's ack
    # an ack of another epoch is an earlier process's under this id: it acks nothing
    assert list(loop.budgets(_acked(60, 20, {"a": {0: 1}}, epoch=EPOCH + 1))) == [0]
    assert list(loop.budgets(_acked(60, 20, {"a": {0: 4}}))) == [0]  # above what it sent
    assert list(loop.budgets(_acked(60, 20, {"a": {0: 1}}))) == [60 - 20 - 20]  # 0, 1 counted
    clock.now += LOST_S  # 2 and 3 never acked (lost, refused): they stop counting
    assert list(loop.budgets(_acked(60, 20, {"a": {0: 1}}))) == [40]


def test_an_earlier_processs_ack_under_the_same_id_acks_nothing_of_this_one(clock):
    """A process restarted under its id (``--ident``): until the learner hears its new
    stream, control acks the predecessor's last chunks, with seqs below the new process's
    next one; taken for its own, they freed its uncounted chunks and it stepped its room again.
    Acks name the epoch of the process that sent the chunk, and an actor takes only its own."""
    loop = EnvLoop("r", "a", ActorMetrics(), lambda t, b: None, chunk_size=50,
                   flush_seconds=60.0, rng=np.random.default_rng(0), epoch=EPOCH)
    loop.hosted = [HostedTask(0, "t0", FakeEnv())]
    old = EPOCH + 1
    # the predecessor's seq 0 (50 rows) counted; room 100: this process sends its seqs 0 and 1
    assert _stepped_until_throttled(loop, _acked(150, 50, {"a": {0: 0}}, epoch=old), clock) == 100
    assert loop.seqs == {0: 2}
    assert _stepped_until_throttled(loop, _acked(150, 50, {"a": {0: 0}}, epoch=old), clock) == 0
    # a late chunk of the predecessor's counted: its ack moves, and still acks nothing here
    assert list(loop.budgets(_acked(150, 60, {"a": {0: 1}}, epoch=old))) == [150 - 60 - 100]
    # then this process's seq 0 (the stream restarts: the ack goes down to 0, its epoch)
    assert list(loop.budgets(_acked(250, 110, {"a": {0: 0}}))) == [250 - 110 - 50]


def test_a_chunks_time_in_flight_starts_when_its_put_returned(clock):
    """A put blocked on a slow learner (congestion control BLOCK) does not eat into the
    chunk's LOST_S: it counts from when the put returned."""
    def blocked_put(task, payload):
        clock.now += LOST_S  # the put waited this long for the learner

    loop = EnvLoop("r", "a", ActorMetrics(), blocked_put, chunk_size=10, flush_seconds=60.0,
                   rng=np.random.default_rng(0), epoch=EPOCH)
    loop.hosted = [HostedTask(0, "t0", FakeEnv())]
    control = _acked(10, 0, {})
    assert sum(loop.step(ZeroPolicy(), 1, control) for _ in range(30)) == 10  # then in flight
    assert clock.now - loop.hosted[0].recent[-1][0] < 0.1
    assert list(loop.budgets(control)) == [0]


def test_a_lanes_acked_chunk_behind_one_not_acked_waits_for_it(clock):
    """A lane that moved between buckets holds chunks of several streams: they leave in the
    order sent, so an acked chunk behind one not acked counts once too often for a while."""
    h = HostedTask(3, "b3", FakeEnv())
    h.recent.extend([(clock.now, 5, 3, 0), (clock.now, 7, 4, 0)])
    h.recent_rows = 12
    assert h.in_flight(clock.now - LOST_S, {4: 0}) == 12
    assert h.in_flight(clock.now - LOST_S, {3: 0}) == 7
    assert h.in_flight(clock.now - LOST_S, {3: 0, 4: 0}) == 0


@pytest.mark.parametrize("acks", [True, False], ids=["acks", "time-rule"])
def test_with_acks_the_actor_never_steps_past_its_allowance_however_late_chunks_count(clock, acks):
    """The learner counts each chunk 1.5 s after it was sent (a checkpoint holding the ingest
    lock; control, sent ahead of other traffic, overtaking chunks). With acks the actor's steps
    stay within the allowance in hand at every step; under the time rule (a learner that sends
    no acks) a chunk counts as in flight for 0.5 s only, and the actor overshoots."""
    sent = []  # (sent at, seq, rows)
    loop = EnvLoop("r", "a", ActorMetrics(), lambda task, b: sent.append(
        (clock.now, loop.hosted[0].recent[-1][3], loop.hosted[0].recent[-1][1])), chunk_size=20,
        flush_seconds=1.0, rng=np.random.default_rng(0))
    loop.hosted = [HostedTask(0, "t0", FakeEnv())]
    stepped, worst, control, next_control, end = 0, -10**9, None, clock.now, clock.now + 30
    while clock.now < end:
        if clock.now >= next_control:
            counted = [(seq, n) for t, seq, n in sent if clock.now - t >= 1.5]
            received = sum(n for _, n in counted)
            ack = ({"a": {0: (max(s for s, _ in counted), loop.epoch)}} if counted else {}) \
                if acks else None
            control = wire.Control(run="r", state="run", allowance=(received + 100,),
                                   received=(received,), acks=ack)
            next_control += 0.1
        stepped += loop.step(ZeroPolicy(), 1, control)
        worst = max(worst, stepped - control.allowance[0])
        clock.now += 0.001
    assert stepped > 1000  # it kept stepping: about the lead per 1.5 s
    assert worst <= 0 if acks else worst >= 100


def test_loop_chunks_counters_and_warmup(clock):
    sent = []
    m = ActorMetrics()
    loop = EnvLoop("r", "a", m, lambda task, b: sent.append((task, b)), chunk_size=5,
                   flush_seconds=60.0, rng=np.random.default_rng(0))
    loop.hosted = [HostedTask(1, "t1", FakeEnv())]
    control = _control(10**9)
    for _ in range(3 * EPISODE):  # 21 steps: 4 full chunks
        assert loop.step(ZeroPolicy(), 7, control) == 1
    loop.flush(force=True)  # the last row
    msgs = [wire.decode_transitions(b, key_task=task, num_tasks=3, obs_dim=OBS, act_dim=ACT)
            for task, b in sent]
    assert [x.seq for x in msgs] == [0, 1, 2, 3, 4] and [x.n for x in msgs] == [5, 5, 5, 5, 1]
    obs = np.concatenate([x.obs for x in msgs])
    next_obs = np.concatenate([x.next_obs for x in msgs])
    truncated = np.concatenate([x.truncated for x in msgs])
    np.testing.assert_array_equal(np.concatenate([x.action for x in msgs]), 0.5)
    assert all(x.policy_version == 7 for x in msgs)
    np.testing.assert_array_equal(obs[:, 0], np.tile(np.arange(EPISODE), 3))
    np.testing.assert_array_equal(next_obs[:, 0], np.tile(np.arange(1, EPISODE + 1), 3))
    np.testing.assert_array_equal(np.flatnonzero(truncated), [6, 13, 20])
    # obs continues from next_obs within an episode, from a reset across one
    same = ~truncated[:-1]
    np.testing.assert_array_equal(obs[1:][same], next_obs[:-1][same])

    def value(name):
        return m.registry.get_sample_value(name, {"task": "t1"})

    assert value("mintrl_env_steps_total") == 21
    assert value("mintrl_episodes_total") == 3
    assert value("mintrl_episode_success_total") == 3
    assert value("mintrl_chunks_sent_total") == 5
    # below warm-up the loop acts at random (uniform in [-1, 1]), not with the policy
    sent.clear()
    assert loop.warm(_control(10**9, received=0, warmup=5), [0])
    assert not loop.warm(_control(10**9, received=5, warmup=5), [0])
    loop.step(ZeroPolicy(), 8, _control(10**9, received=0, warmup=5))
    loop.flush(force=True)
    action = wire.decode_transitions(sent[0][1], key_task=1, num_tasks=3, obs_dim=OBS,
                                     act_dim=ACT).action
    assert not np.allclose(action, 0.5) and np.all(np.abs(action) <= 1.0)


def test_only_the_tasks_in_warm_up_act_at_random(clock):
    """A task that comes to an actor later (a rotation, an actor that died) starts its own
    warm-up; the actor's other tasks go on with the policy (before, every hosted task acted at
    random until the newcomer's warm-up was over)."""
    sent = []
    loop = EnvLoop("r", "a", ActorMetrics(), lambda task, b: sent.append((task, b)), chunk_size=5,
                   flush_seconds=60.0, rng=np.random.default_rng(0))
    loop.hosted = [HostedTask(0, "t0", FakeEnv()), HostedTask(1, "t1", FakeEnv())]
    control = wire.Control(run="r", state="run", allowance=(10**9,) * 3, received=(50, 0, 0),
                           warmup=5)
    assert loop.warm(control, [0, 1]) == [1]
    for _ in range(5):
        assert loop.step(ZeroPolicy(), 8, control) == 2
    loop.flush(force=True)
    actions = {task: wire.decode_transitions(b, key_task=task, num_tasks=3, obs_dim=OBS,
                                             act_dim=ACT).action for task, b in sent}
    np.testing.assert_array_equal(actions[0], 0.5)  # the policy's
    assert not np.allclose(actions[1], 0.5) and np.all(np.abs(actions[1]) <= 1.0)


def test_one_task_act_is_the_batched_call(clock):
    class Recorder:
        def act(self, obs, rng=None, goal=None):
            self.obs, self.goal = obs, goal
            return np.zeros((obs.shape[0], ACT), np.float64)

    loop = EnvLoop("r", "a", ActorMetrics(), lambda *_: None, 5, 60.0, np.random.default_rng(0))
    loop.hosted = [HostedTask(0, "t0", FakeEnv(), goal=np.arange(4, dtype=np.float32))]
    p = Recorder()
    a = loop._act(p)
    assert a.dtype == np.float32 and a.shape == (1, ACT)
    np.testing.assert_array_equal(p.obs, loop.hosted[0].obs[None])
    np.testing.assert_array_equal(p.goal, np.arange(4, dtype=np.float32)[None])
    loop.hosted.append(HostedTask(1, "t1", FakeEnv(), goal=np.ones(4, np.float32)))
    loop._act(p)
    assert p.obs.shape == (2, OBS) and p.goal.shape == (2, 4)


def test_throttle_hysteresis_unchanged(clock):
    loop = EnvLoop("r", "a", ActorMetrics(), lambda *_: None, chunk_size=50, flush_seconds=1.0,
                   rng=np.random.default_rng(0))
    loop.hosted = [HostedTask(0, "t0", FakeEnv())]
    h = loop.hosted[0]
    loop._throttle([5])
    assert not h.throttled
    loop._throttle([0])
    assert h.throttled and h.throttled_since == clock.now
    loop._throttle([5])  # below chunk_size // 5 = 10: keeps waiting
    assert h.throttled
    loop._throttle([10])
    assert not h.throttled
    loop._throttle([0])
    clock.now += 1.5
    loop._throttle([3])  # waited flush_seconds: the small remainder goes
    assert not h.throttled


def test_actor_session_keeps_no_shared_memory_pool(monkeypatch):
    """The actor's Zenoh session does not copy its puts into a 16 MiB shared-memory pool (27 MB
    of a one-task actor's RSS); it still receives shared memory (shared_memory/enabled)."""
    import json

    from mintrl import bus as bus_mod
    from mintrl.service_main import NO_SHM_POOL, open_client_bus
    from services.actor import service
    from services.actor.config import ActorConfig

    c = bus_mod.zenoh_config(bus_mod.BusConfig(mode="client", zenoh_json5=NO_SHM_POOL))
    assert json.loads(c.get_json("transport/shared_memory/transport_optimization/enabled")) is False
    assert json.loads(c.get_json("transport/shared_memory/enabled")) is True
    seen = []
    monkeypatch.setattr(bus_mod, "ZenohBus", lambda config: seen.append(config) or config)
    open_client_bus(("tcp/127.0.0.1:1",), zenoh_json5=NO_SHM_POOL)
    assert seen[0].zenoh_json5 == NO_SHM_POOL

    class OpenedError(Exception):
        pass

    def fake_open(connect, security=None, **kwargs):
        seen.append(kwargs)
        raise OpenedError

    monkeypatch.setattr(service, "open_client_bus", fake_open)
    with pytest.raises(OpenedError):
        service.build(ActorConfig())
    assert seen[-1]["zenoh_json5"] == NO_SHM_POOL


def _loop_hosting(tasks):
    loop = EnvLoop("r", "a", ActorMetrics(), lambda task, payload: None, 5, 1.0,
                   np.random.default_rng(0))
    loop.hosted = [HostedTask(t, f"task{t}", FakeEnv()) for t in tasks]
    return loop


def test_a_control_without_received_or_for_fewer_tasks_does_not_stop_the_loop(clock):
    """``received`` is optional on the wire (it then reads as zeros), and a control from a
    learner of a smaller suite under the same run name gives the tasks it lacks no allowance
    (both once raised IndexError in the actor's loop)."""
    bare = wire.decode_control(wire.Control(run="r", state="run", allowance=(10, 10)).encode())
    assert bare.received == (0, 0)
    loop = _loop_hosting([0, 1])
    assert loop.step(ZeroPolicy(), 1, bare) == 2
    short = wire.Control(run="r", state="run", allowance=(10,), received=(0,))
    loop = _loop_hosting([0, 3])
    assert loop.budgets(short)[1] == 0
    assert loop.step(ZeroPolicy(), 1, short) == 1  # task 0 steps, task 3 waits
    assert loop.step(ZeroPolicy(), 1, wire.Control(run="r", state="run", allowance=(5,))) == 1


def test_close_envs_closes_every_env_when_one_fails(caplog):
    class Env:
        def __init__(self, bad):
            self.bad, self.closed = bad, False

        def close(self):
            if self.bad:
                raise OSError("viewer already gone")
            self.closed = True

    envs = [Env(False), Env(True), Env(False)]
    close_envs(envs)
    assert envs[0].closed and envs[2].closed
    assert "closing an env failed (OSError: viewer already gone)" in caplog.text


def test_a_task_that_leaves_the_actor_and_comes_back_continues_its_seq(monkeypatch):
    """The learner drops a repeated ``seq`` of (actor, task) as a duplicate: a task handed back
    to the actor (fair-share rebalancing) must go on counting, not start again at 0."""
    from mintrl.bus import LocalBus, LocalNetwork
    from services.actor import service as actor_service
    from services.actor.config import ActorConfig
    from services.actor.service import ActorService

    net = LocalNetwork()
    got: list[wire.Transitions] = []
    LocalBus(net).subscribe(wire.transitions_wildcard("r"), lambda key, b: got.append(
        wire.decode_transitions(b, key_task=None, num_tasks=10, obs_dim=OBS, act_dim=ACT)))
    monkeypatch.setattr(actor_service, "make_task_env", lambda name, **_: FakeEnv())
    svc = ActorService(ActorConfig(run="r", slots=2, chunk_size=5), LocalBus(net))

    def assign(*tasks: int) -> None:
        svc._apply(wire.Assign(suite="MT10", tasks=tuple(wire.TaskRef(t, f"t{t}") for t in tasks),
                               obs_dim=OBS, act_dim=ACT, max_path_length=EPISODE, seed=0))

    def steps(n: int) -> None:
        for _ in range(n):
            svc.loop.step(None, 0, _control(10**9))

    assign(0, 1)
    steps(12)  # two full chunks of each task, 2 rows buffered
    assign(0)  # task 1 goes: its 2 rows are sent
    steps(5)
    assign(0, 1)  # and comes back, on a fresh env
    steps(5)
    svc.loop.flush(force=True)
    seqs = {t: [m.seq for m in got if m.task == t] for t in (0, 1)}
    assert seqs[1] == [0, 1, 2, 3] and seqs[0] == list(range(len(seqs[0])))
    assert [m.actor for m in got] == [svc.ident] * len(got)


def test_params_below_the_held_version_are_a_restarted_learner_and_are_taken():
    import dataclasses

    from mintrl.sac.networks import SACNetworks
    from mintrl.sac.presets import preset
    from services.actor.params import ParamClient

    cfg = dataclasses.replace(preset("mint", "MT10"), hidden=8, depth=1)
    nets = SACNetworks(cfg, obs_dim=39, act_dim=4, num_tasks=2)

    def params(version):
        return wire.Params(run="r", version=version, net=nets.actor_message_spec(),
                           tensors=nets.actor.export()).encode()

    client = ParamClient("r")
    client.set_tasks((1,))
    client.on_params("k", params(20))
    first, version = client.current()
    assert first is not None and version == 20
    client.on_params("k", params(20))  # the same version again: kept as it is
    assert client.current()[0] is first
    client.on_params("k", params(12))  # the learner resumed from its checkpoint of update 12
    policy, version = client.current()
    assert version == 12 and policy is not None and policy is not first


def test_an_actor_restarted_under_its_id_does_not_repeat_its_actions(caplog):
    """Same id, two processes' lives: different warm-up actions; the logged entropy redraws one."""
    import logging
    import re

    from services.actor.service import noise_rng

    with caplog.at_level(logging.INFO, logger="mintrl.actor"):
        first, second = noise_rng("run-actor0"), noise_rng("run-actor0")
    a, b = first.uniform(-1, 1, (8, ACT)), second.uniform(-1, 1, (8, ACT))
    assert not np.allclose(a, b)
    entropy = int(re.search(r"entropy (\d+)", caplog.records[0].getMessage()).group(1))
    again = noise_rng("run-actor0", entropy)
    np.testing.assert_array_equal(again.uniform(-1, 1, (8, ACT)), a)


class CheckingEnv(FakeEnv):
    """FakeEnv that checks an action before it steps, as TaskEnv does."""

    def step(self, action) -> StepResult:
        from mintrl.envs import ActionError

        a = np.asarray(action)
        if a.shape != (ACT,) or not np.isfinite(a).all():
            raise ActionError(f"bad action {a.tolist()}")
        return super().step(a)


def _tiny_params(version, obs_dim=OBS, act_dim=ACT, edit=None):
    import dataclasses

    from mintrl.sac.networks import SACNetworks
    from mintrl.sac.presets import preset

    cfg = dataclasses.replace(preset("mint", "MT10"), hidden=8, depth=1)
    nets = SACNetworks(cfg, obs_dim=obs_dim, act_dim=act_dim, num_tasks=3)
    net, tensors = nets.actor_message_spec(), nets.actor.export()
    if edit is not None:
        edit(net, tensors)
    return wire.Params(run="r", version=version, net=net, tensors=tensors).encode()


def test_params_that_do_not_fit_the_hosted_envs_are_rejected_counted_and_not_retried():
    from services.actor.params import ParamClient

    m = ActorMetrics()
    client = ParamClient("r", m.params_rejected)
    client.set_tasks((1,), (OBS, ACT, 0))

    def rejected(reason):
        return m.registry.get_sample_value("mintrl_actor_params_rejected_total",
                                           {"reason": reason}) or 0

    client.on_params("k", _tiny_params(5, obs_dim=OBS + 1))  # a network for other envs
    assert client.current() == (None, 0) and rejected("unusable") == 1
    client.on_params("k", _tiny_params(5, obs_dim=OBS + 1))  # re-sent: not built again
    assert rejected("unusable") == 1
    client.on_params("k", _tiny_params(6))
    good, version = client.current()
    assert good is not None and version == 6
    client.on_params("k", _tiny_params(7, act_dim=ACT + 1))  # the policy held is kept
    assert client.current() == (good, 6) and rejected("unusable") == 2
    client.on_params("k", b"\x93garbage")
    assert client.current() == (good, 6) and rejected("decode") == 1
    client.set_tasks((1,), (OBS + 1, ACT, 0))  # other envs: the policy held no longer fits
    assert client.current()[0] is None and rejected("unusable") == 3


@pytest.mark.parametrize("edit, message", [
    (lambda net, t: net.update(log_std_min=-1.0, log_std_max=800.0), "log-std bounds"),
    (lambda net, t: net.update(depth=float("inf")), "depth"),
    (lambda net, t: net.update(num_tasks=10**9), "num_tasks"),
    (lambda net, t: t.update(W1=np.full_like(t["W1"], 3e38)), "not finite"),
])
def test_params_whose_network_cannot_act_are_unusable(edit, message):
    """Each of these once built a policy that raised in the actor's env loop (an overflow in
    the sampled head, NaN actions) or allocated by a size from the wire."""
    from mintrl.policy import NumpyPolicy, PolicyError

    msg = wire.decode_params(_tiny_params(1, edit=edit))
    with pytest.raises(PolicyError, match=message):
        NumpyPolicy(msg.net, msg.tensors, tasks=[1])


def test_a_policy_that_fails_in_the_loop_raises_before_any_env_takes_its_action(clock):
    from services.actor.loop import PolicyActError

    class Bad:
        def __init__(self, actions=None, error=None):
            self.actions, self.error = actions, error

        def act(self, obs, rng=None, goal=None):
            if self.error:
                raise self.error
            return self.actions

    loop = EnvLoop("r", "a", ActorMetrics(), lambda *_: None, 5, 60.0, np.random.default_rng(0))
    loop.hosted = [HostedTask(0, "t0", CheckingEnv()), HostedTask(1, "t1", CheckingEnv())]
    control = _control(10**9)
    nan_second = np.array([[0.1, 0.2], [np.nan, 0.0]], np.float32)
    for policy in (Bad(nan_second), Bad(np.zeros((1, ACT))), Bad(error=OverflowError("range"))):
        with pytest.raises(PolicyActError):
            loop.step(policy, 3, control)
    # the first task stepped with its good action; the second took none
    assert loop.hosted[0].buffered() == 1 and loop.hosted[1].buffered() == 0
    assert loop.hosted[0].env.t == 1 and loop.hosted[1].env.t == 0
    assert loop.step(ZeroPolicy(), 3, control) == 2  # a good policy steps both again


def test_the_actor_drops_a_policy_that_fails_and_steps_on(monkeypatch):
    """In the service's loop: a policy that fails is rejected (counted, logged) and the actor
    goes on at random instead of dying; the same version re-sent is not taken again."""
    import threading
    import time

    from mintrl.bus import LocalBus, LocalNetwork
    from services.actor import service as actor_service
    from services.actor.config import ActorConfig
    from services.actor.service import ActorService

    monkeypatch.setattr(actor_service, "make_task_env", lambda name, **_: CheckingEnv())
    svc = ActorService(ActorConfig(run="r", slots=1, chunk_size=5), LocalBus(LocalNetwork()))
    assign = wire.Assign(suite="MT10", tasks=(wire.TaskRef(1, "t1"),), obs_dim=OBS,
                         act_dim=ACT, max_path_length=EPISODE, seed=0)
    svc._apply(assign)
    svc.params.on_params("k", _tiny_params(4))
    policy, version = svc.params.current()
    assert policy is not None and version == 4
    policy.act = lambda obs, rng=None, goal=None: np.full((1, ACT), np.nan, np.float32)
    svc._control = (time.monotonic() + 3600, _control(10**9))
    m = svc.metrics.registry.get_sample_value
    thread = threading.Thread(target=svc.run, daemon=True)
    thread.start()
    deadline = time.monotonic() + 20
    while (m("mintrl_env_steps_total", {"task": "t1"}) or 0) < 20 and time.monotonic() < deadline:
        time.sleep(0.01)
    svc.stop_event.set()
    thread.join(10)
    assert not thread.is_alive()
    assert m("mintrl_actor_params_rejected_total", {"reason": "act"}) == 1
    assert svc.params.current()[0] is None
    assert m("mintrl_env_steps_total", {"task": "t1"}) >= 20  # stepping on, at random
    svc.params.on_params("k", _tiny_params(4))
    assert svc.params.current()[0] is None
    svc._apply(assign)  # the next assign reply (every 2 s) names the same task: not rebuilt
    assert svc.params.current()[0] is None
    svc.params.on_params("k", _tiny_params(5))  # a newer version is taken
    assert svc.params.current()[1] == 5 and svc.params.current()[0] is not None


def test_each_actor_draws_its_envs_goals_from_its_own_stream(monkeypatch):
    """Two actors (or one restarted) on the same task and seed: each env gets a goal stream of
    its actor's own, not the task seed's, so their goal sequences differ."""
    from mintrl.bus import LocalBus, LocalNetwork
    from services.actor import service as actor_service
    from services.actor.config import ActorConfig
    from services.actor.service import ActorService

    streams = []
    monkeypatch.setattr(actor_service, "make_task_env",
                        lambda name, goal_rng=None, **_: (streams.append(goal_rng), FakeEnv())[1])
    assign = wire.Assign(suite="MT10", tasks=(wire.TaskRef(0, "t0"),), obs_dim=OBS,
                         act_dim=ACT, max_path_length=EPISODE, seed=0)
    for _ in range(2):
        svc = ActorService(ActorConfig(run="r", slots=1, chunk_size=5), LocalBus(LocalNetwork()))
        svc._apply(assign)
        svc.close()
    assert len(streams) == 2 and all(isinstance(g, np.random.Generator) for g in streams)
    assert streams[0].integers(2**62, size=4).tolist() != streams[1].integers(2**62, size=4).tolist()



def test_an_actor_without_tasks_exports_the_params_version_it_holds():
    """The dashboard's lag panel takes the minimum over actors: a standby actor that never set
    its gauge (0) made the learner's whole version count look like one actor's lag."""
    import threading

    from mintrl.bus import LocalBus, LocalNetwork
    from services.actor.config import ActorConfig
    from services.actor.service import ActorService

    svc = ActorService(ActorConfig(run="r", slots=2, chunk_size=5), LocalBus(LocalNetwork()))
    svc.params.version = 37  # params arrived; no task assigned
    thread = threading.Thread(target=svc.run, daemon=True)
    thread.start()
    try:
        deadline = time.monotonic() + 10
        while svc.metrics.policy_version._value.get() != 37 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not svc.loop.hosted and svc.metrics.policy_version._value.get() == 37
    finally:
        svc.stop_event.set()
        thread.join(10)
        svc.close()


def test_actor_control_bad_foreign_and_stale(monkeypatch):
    """Control that does not decode, or a "stop" of another run, changes nothing; this run's
    control is used for CONTROL_STALE_S only: after it, budgets are 0 and nothing is sent (a
    learner gone quiet must not be flooded for ever)."""
    from mintrl.bus import LocalBus, LocalNetwork
    from services.actor import service as actor_service
    from services.actor.config import ActorConfig
    from services.actor.service import CONTROL_STALE_S, ActorService

    net = LocalNetwork()
    sent: list[bytes] = []
    LocalBus(net).subscribe(wire.transitions_wildcard("r"), lambda _k, b: sent.append(b))
    monkeypatch.setattr(actor_service, "make_task_env", lambda name, **_: FakeEnv())
    now = [1000.0]
    import types  # the service module's clock only (patching time.monotonic itself would
    clock = types.SimpleNamespace(**vars(time))  # freeze every thread's clock)
    clock.monotonic = lambda: now[0]
    monkeypatch.setattr(actor_service, "time", clock)
    svc = ActorService(ActorConfig(run="r", slots=2, chunk_size=2), LocalBus(net))
    svc._apply(wire.Assign(suite="MT10", tasks=(wire.TaskRef(0, "t0"),), obs_dim=OBS,
                           act_dim=ACT, max_path_length=EPISODE, seed=0))
    svc._on_control("k", b"\xc1junk")
    svc._on_control("k", wire.Control(run="other", state="stop", allowance=(10**6,) * 3).encode())
    assert svc.control() is None and not svc.stop_event.is_set()
    assert svc.loop.step(None, 0, svc.control()) == 0 and not sent  # no control: no budget
    svc._on_control("k", _control(10**6).encode())
    assert svc.control() is not None
    for _ in range(4):
        assert svc.loop.step(None, 0, svc.control()) == 1
    assert len(sent) == 2
    now[0] += CONTROL_STALE_S + 0.1  # the learner went quiet
    assert svc.control() is None
    assert svc.loop.step(None, 0, svc.control()) == 0
    svc.loop.flush(force=True)
    assert len(sent) == 2  # nothing stepped after it went stale (the buffer was empty)


def test_a_bad_assign_reply_is_skipped_for_a_good_one(monkeypatch):
    from mintrl.bus import LocalBus, LocalNetwork
    from services.actor import service as actor_service
    from services.actor.config import ActorConfig
    from services.actor.service import ActorService

    net = LocalNetwork()
    monkeypatch.setattr(actor_service, "make_task_env", lambda name, **_: FakeEnv())
    good = wire.Assign(suite="MT10", tasks=(wire.TaskRef(1, "t1"),), obs_dim=OBS, act_dim=ACT,
                       max_path_length=EPISODE, seed=0).encode()
    learner = LocalBus(net)
    handles = [learner.queryable(wire.assign_key("r"), lambda _k, _p: b"\x92garbage"),
               learner.queryable(wire.assign_key("r"), lambda _k, _p: good)]
    svc = ActorService(ActorConfig(run="r", slots=2, chunk_size=5), LocalBus(net))
    svc.ask()
    assert svc.assign is not None and list(svc.loop.tasks()) == [1]
    for h in handles:
        h.close()


def test_an_actor_whose_build_fails_after_wiring_leaves_no_token_behind(monkeypatch):
    """Under Ray a rejected actor (its metrics port taken) stays in its process: its session
    and liveliness token stayed too, and the learner counted it in every fair share."""
    import socket

    from mintrl.bus import LocalBus, LocalNetwork
    from mintrl.config import SettingError
    from services.actor import service as actor_service
    from services.actor.config import ActorConfig

    net = LocalNetwork()
    monkeypatch.setattr(actor_service, "open_client_bus", lambda *a, **k: LocalBus(net))
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        cfg = ActorConfig(run="r", slots=2, metrics_port=taken.getsockname()[1])
        with pytest.raises(SettingError, match="cannot serve /metrics"):
            actor_service.build(cfg)
    assert not net.tokens and not net.subscribers and not net.queryables
