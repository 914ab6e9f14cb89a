"""The evaluator service over the in-process bus (services/evaluator/service.py)."""

import dataclasses
import json
import threading
import time

import numpy as np

from mintrl import wire
from mintrl.bus import LocalBus, LocalNetwork
from mintrl.sac.networks import SACNetworks
from mintrl.sac.presets import preset
from services.evaluator.config import EvaluatorConfig
from services.evaluator.service import EvaluatorService

RUN = "evaltest"


def _running_evaluator(tmp_path, eval_period):
    """An evaluator on the in-process bus, running on a thread; publishers of control and
    params, and a one-task actor network to publish."""
    net = LocalNetwork()
    ev = EvaluatorService(EvaluatorConfig(run=RUN, runs_dir=str(tmp_path), eval_period=eval_period,
                                          episodes=1, max_steps=5), LocalBus(net))
    ev.wire_up()
    bus = LocalBus(net)
    control = bus.publisher(wire.control_key(RUN), block=True)
    params = bus.publisher(wire.params_key(RUN), block=False)
    nets = SACNetworks(dataclasses.replace(preset("mint", "MT10"), hidden=8, depth=1),
                       obs_dim=39, act_dim=4, num_tasks=1)
    thread = threading.Thread(target=ev.run, daemon=True)
    thread.start()
    return ev, control, params, nets, thread


def _evaluated(ev, version, wait_s=30.0):
    """Whether ``ev`` evaluates params ``version`` within ``wait_s``."""
    deadline = time.monotonic() + wait_s
    while ev.last_version != version and time.monotonic() < deadline:
        time.sleep(0.02)
    return ev.last_version == version


def _rejected(ev, reason, count, wait_s=30.0):
    """Whether ``ev`` has refused ``count`` params messages for ``reason`` within ``wait_s``."""
    value = ev.metrics.registry.get_sample_value
    deadline = time.monotonic() + wait_s
    while (value("mintrl_eval_params_rejected_total", {"reason": reason}) or 0) < count \
            and time.monotonic() < deadline:
        time.sleep(0.02)
    return value("mintrl_eval_params_rejected_total", {"reason": reason}) == count


def _params(nets, version, env_steps=None):
    return wire.Params(run=RUN, version=version, net=nets.actor_message_spec(),
                       tensors=nets.actor.export(),
                       env_steps=10 * version if env_steps is None else env_steps,
                       run_info={"suite": "custom", "tasks": ["reach-v3"], "seed": 0}).encode()


def test_evaluator_waits_for_the_final_params_the_stop_names(tmp_path):
    """The learner's "stop" control can overtake its last params (they leave from its publisher
    thread): the evaluator keeps going until it has evaluated the version the stop names."""
    ev, control, params, nets, thread = _running_evaluator(tmp_path, eval_period=10**6)
    try:
        control.put(wire.Control(run=RUN, state="stop", allowance=(0,), version=3, updates=3,
                                 received=(100,)).encode())
        time.sleep(1.0)
        assert thread.is_alive() and ev.run_finished.is_set() and ev.final_version == 3
        params.put(_params(nets, 3, env_steps=100))
        thread.join(60)
        assert not thread.is_alive() and ev.last_version == 3
        last = json.loads((tmp_path / RUN / "eval.jsonl").read_text().splitlines()[-1])
        assert last["version"] == 3 and last["env_steps"] == 100
    finally:
        ev.stop_event.set()
        thread.join(10)
        ev.close()


def test_a_restarted_evaluator_shows_its_runs_newest_evaluation(tmp_path):
    """Its gauges start from the newest complete line of eval.jsonl, not from 0 (a mean success
    of 0 after every restart drew a false drop on the dashboards and fired the alert), and it
    says which run it serves."""
    log = tmp_path / RUN / "eval.jsonl"
    log.parent.mkdir(parents=True)
    lines = [wire.Eval(run=RUN, version=v, env_steps=10 * v, episodes_per_task=1,
                       success={"reach-v3": s}, returns={"reach-v3": 10.0 * v}, mean_success=s,
                       time=0.0, extras={"final_distance": 0.1}).to_dict()
             for v, s in ((10, 0.2), (20, 0.6))]
    log.write_text("".join(json.dumps(e) + "\n" for e in lines) + '{"version": 30, "succ')
    ev = EvaluatorService(EvaluatorConfig(run=RUN, runs_dir=str(tmp_path)), LocalBus(LocalNetwork()))
    value = ev.metrics.registry.get_sample_value
    assert value("mintrl_eval_mean_success") == 0.6
    assert value("mintrl_eval_success_rate", {"task": "reach-v3"}) == 0.6
    assert value("mintrl_eval_return", {"task": "reach-v3"}) == 200.0
    assert value("mintrl_eval_version") == 20 and value("mintrl_eval_final_distance") == 0.1
    assert value("mintrl_evaluations_total") == 0  # this process has evaluated nothing yet
    assert value("mintrl_run_info", {"run": RUN, "role": "evaluator"}) == 1
    assert ev.last_version == 20 and ev.last_env_steps == 200  # and goes on from there
    ev.close()


def test_a_restarted_evaluator_sees_a_learner_resumed_while_it_was_down(tmp_path):
    """The evaluator's second life starts from eval.jsonl: the version it evaluated last is not
    evaluated again, and a learner resumed from an older checkpoint, already past that version
    but not its env steps, is a restart: the abandoned snapshots are set aside, and the new
    ones are not pruned in their place."""
    ev, _control, params, nets, thread = _running_evaluator(tmp_path, eval_period=5)
    try:
        for version in (10, 20):
            params.put(_params(nets, version))
            assert _evaluated(ev, version)
    finally:
        ev.stop_event.set()
        thread.join(10)
        ev.close()
    ev, _control, params, nets, thread = _running_evaluator(tmp_path, eval_period=5)
    try:
        assert ev.last_version == 20
        going_on = wire.decode_params(_params(nets, 22))  # the same learner going on
        assert ev._restarted(going_on) and not ev.due(going_on, final=False)  # not due yet
        assert ev.last_version == 20 and ev.snapshots.versions() == [10, 20]
        params.put(_params(nets, 23, env_steps=150))  # resumed at 12 (120 env steps), now 23
        assert _evaluated(ev, 23)
        assert ev.snapshots.versions() == [10, 23]
        versions = [json.loads(line)["version"]
                    for line in (tmp_path / RUN / "eval.jsonl").read_text().splitlines()]
        assert versions == [10, 20, 23]
    finally:
        ev.stop_event.set()
        thread.join(10)
        ev.close()


def test_a_learner_resumed_from_an_older_checkpoint_is_evaluated_again(tmp_path):
    """A resumed learner counts from its checkpoint's update again: its params (and its final
    ones) come below the versions already evaluated and must not be skipped as old."""
    ev, control, params, nets, thread = _running_evaluator(tmp_path, eval_period=5)

    def evaluated(version):
        return _evaluated(ev, version)

    try:
        for version in (10, 20):  # the learner before it stopped
            params.put(_params(nets, version))
            assert evaluated(version)
        params.put(_params(nets, 12))  # resumed from its checkpoint of update 12
        assert evaluated(12)
        assert ev.snapshots.versions() == [10, 12]  # 20 (abandoned) is no longer served
        aside = list((tmp_path / RUN / "snapshots").glob("abandoned-*/*.msgpack"))
        assert [p.name for p in aside] == [ev.snapshots.path(20).name]
        params.put(_params(nets, 14))  # not due: 2 updates after the last evaluation
        time.sleep(0.5)
        assert ev.last_version == 12
        control.put(wire.Control(run=RUN, state="stop", allowance=(0,), version=15, updates=15,
                                 received=(100,)).encode())
        params.put(_params(nets, 15))  # its final params, below the 20 evaluated before
        thread.join(60)
        assert not thread.is_alive() and ev.last_version == 15
        versions = [json.loads(line)["version"]
                    for line in (tmp_path / RUN / "eval.jsonl").read_text().splitlines()]
        assert versions == [10, 20, 12, 15]
    finally:
        ev.stop_event.set()
        thread.join(10)
        ev.close()


def test_unusable_params_below_the_evaluated_version_do_not_set_snapshots_aside(tmp_path):
    """A decodable params message whose network does not build, with a version below the last
    evaluated, is not a restarted learner: it is ignored and ``snapshots/*`` keeps serving."""
    ev, control, params, nets, thread = _running_evaluator(tmp_path, eval_period=5)
    try:
        params.put(_params(nets, 10))
        assert _evaluated(ev, 10)
        nested: list = []
        for _ in range(900):  # str() of it raises RecursionError; the decoder lets it through
            nested = [nested]
        huge = {**nets.actor_message_spec(), "kind": "superposition", "num_tasks": 65536,
                "hidden": 4096, "in_dim": 4096, "seed": 0}  # rotations of 4 TiB, if built
        for i, net in enumerate([{"kind": nested}, huge, {"kind": "nonsense"}]):
            params.put(wire.Params(run=RUN, version=i, net=net, tensors={
                "W1": np.zeros((4096, 1), np.float32)}).encode())
            # the evaluator takes the latest params: each is refused before the next goes
            assert _rejected(ev, "unusable", i + 1), i
            assert thread.is_alive()
        params.put(b"\x93junk")  # and one that does not decode
        assert _rejected(ev, "decode", 1)
        assert ev.last_version == 10 and ev.snapshots.versions() == [10]
        assert not list((tmp_path / RUN / "snapshots").glob("abandoned-*"))
        params.put(_params(nets, 15))  # the learner's own params go on being evaluated
        assert _evaluated(ev, 15)
        assert ev.snapshots.versions() == [10, 15]
    finally:
        ev.stop_event.set()
        thread.join(10)
        ev.close()


def test_an_evaluation_checks_the_network_before_it_builds_envs(monkeypatch):
    """run_info comes from the wire: a task list that does not match the network, or a name
    that does not build, leaves no env behind (the envs built before the failing one close)."""
    import pytest

    from services.evaluator import evaluation as ev_mod

    nets = SACNetworks(dataclasses.replace(preset("mint", "MT10"), hidden=8, depth=1),
                       obs_dim=39, act_dim=4, num_tasks=2)
    built = []

    class Env:
        def __init__(self, name):
            if name == "no-such-v3":
                raise ValueError(f"unknown env {name}")
            self.closed = False
            built.append(self)

        def close(self):
            self.closed = True

    monkeypatch.setattr(ev_mod, "make_task_env", lambda name, **_: Env(name))

    def msg(tasks):
        return wire.decode_params(wire.Params(
            run=RUN, version=1, net=nets.actor_message_spec(), tensors=nets.actor.export(),
            run_info={"suite": "custom", "tasks": tasks, "seed": 0}).encode())

    evaluation = ev_mod.Evaluation(episodes=1, max_steps=5)
    with pytest.raises(ValueError, match="names 3 tasks, the network has 2"):
        evaluation.run(msg(["reach-v3"] * 3))
    assert not built
    with pytest.raises(ValueError, match="unknown env"):
        evaluation.run(msg(["reach-v3", "no-such-v3"]))
    assert len(built) == 1 and built[0].closed and evaluation.envs == []


def test_evaluation_episodes_are_no_longer_than_the_runs_own(monkeypatch):
    """An evaluation plays at most the run's episode length (run_info max_path_length, as the
    learner publishes it); a bad value from the wire is ignored."""
    from services.evaluator import evaluation as ev_mod

    assert ev_mod.horizon(500, {"max_path_length": 150}) == 150
    assert ev_mod.horizon(100, {"max_path_length": 150}) == 100
    for bad in (0, -3, "150", True, 1.5, None):
        assert ev_mod.horizon(500, {"max_path_length": bad}) == 500
    assert ev_mod.horizon(500, {}) == 500

    played = []
    monkeypatch.setattr(ev_mod, "evaluate_many", lambda envs, act, episodes, steps: (
        played.append(steps), [type("R", (), {"success_rate": 1.0, "mean_return": 2.0})()])[1])
    nets = SACNetworks(dataclasses.replace(preset("mint", "MT10"), hidden=8, depth=1),
                       obs_dim=39, act_dim=4, num_tasks=1)
    msg = wire.decode_params(wire.Params(
        run=RUN, version=1, net=nets.actor_message_spec(), tensors=nets.actor.export(),
        run_info={"suite": "custom", "tasks": ["reach-v3"], "seed": 0,
                  "max_path_length": 7}).encode())
    evaluation = ev_mod.Evaluation(episodes=1, max_steps=20)
    try:
        report = evaluation.run(msg)
    finally:
        evaluation.close()
    assert played == [7] and report.extras["max_steps"] == 7


def test_a_stop_during_an_evaluation_ends_it_at_once_and_keeps_nothing(tmp_path):
    """An MT50 evaluation takes minutes: the stop is checked at every policy call, so a
    stopped evaluator closes its session instead of being killed when its grace runs out;
    the unfinished evaluation is neither logged nor published."""
    ev, _control, params, nets, thread = _running_evaluator(tmp_path, eval_period=1)
    calls = []
    real = ev.evaluation.run

    def run(msg, stop=None):
        def stopping():  # the stop arrives after a few steps of the evaluation
            calls.append(1)
            if len(calls) == 3:
                ev.stop_event.set()
            return stop()
        return real(msg, stop=stopping)
    ev.evaluation.run = run
    params.put(_params(nets, 5))
    thread.join(30)
    assert not thread.is_alive() and len(calls) == 3
    assert ev.last_version is None and not (tmp_path / RUN / "eval.jsonl").exists()
    assert not ev.metrics.registry.get_sample_value("mintrl_eval_params_rejected_total",
                                                    {"reason": "unusable"})
    ev.close()


def test_snapshot_versions_of_more_than_twelve_digits_are_listed_and_pruned(tmp_path):
    """``path`` writes versions of 10**12 and more with all their digits: the listing must
    find them (it served, kept and set aside only the 12-digit names)."""
    from services.evaluator.snapshots import SnapshotStore

    store = SnapshotStore(tmp_path, RUN, keep=2)
    for v in (6, 10**12, 10**13 + 5):
        store.save(v, b"x")
    assert store.versions() == [10**12, 10**13 + 5]  # 6 pruned: the newest two kept
    assert store.serve(wire.snapshots_wildcard(RUN), b"")[0] == wire.snapshot_key(RUN, 10**13 + 5)
    assert store.set_aside_above(10**12) == 1 and store.versions() == [10**12]
    (tmp_path / "0000000000006.msgpack").write_bytes(b"x")  # 13 digits, not a name path() writes
    assert store.versions() == [10**12]


def test_bad_or_foreign_control_does_not_end_the_evaluation(tmp_path):
    """A control message that does not decode, or a "stop" of another run on a shared router,
    is ignored: only this run's learner ends the evaluator's run."""
    ev = EvaluatorService(EvaluatorConfig(run=RUN, runs_dir=str(tmp_path)), LocalBus(LocalNetwork()))
    try:
        ev._on_control("k", b"\xc1junk")
        ev._on_control("k", wire.Control(run="other", state="stop", allowance=(0,), version=9,
                                         updates=9).encode())
        assert not ev.run_finished.is_set() and ev.final_version == 0
        ev._on_control("k", wire.Control(run=RUN, state="stop", allowance=(0,), version=9,
                                         updates=9).encode())
        assert ev.run_finished.is_set() and ev.final_version == 9
    finally:
        ev.close()
