"""The device replay (run on the CPU here): the host replay's rows, batches drawn on the device,
checkpoints shared with the host replay, and the learner's ``replay_on`` setting."""

import numpy as np
import pytest
import torch

from mintrl import wire
from mintrl.bus import LocalBus, LocalNetwork
from mintrl.replay import ReplaySpec, TaskReplay
from mintrl.sac.device_replay import DeviceReplay
from services.learner.config import LearnerConfig
from services.learner.service import LearnerService

SPEC = ReplaySpec(num_tasks=3, capacity=8, obs_dim=2, act_dim=1, goal_dim=2)


def _chunk(rng, n, task):
    return {"obs": rng.standard_normal((n, 2)).astype(np.float32),
            "action": rng.uniform(-1, 1, (n, 1)).astype(np.float32),
            "reward": (1000 * task + np.arange(n)).astype(np.float32),  # row ids
            "next_obs": rng.standard_normal((n, 2)).astype(np.float32),
            "terminated": rng.random(n) < 0.5,
            "goal": rng.standard_normal((n, 2)).astype(np.float32)}


def _filled(spec=SPEC, seed=0):
    """A host and a device replay given the same chunks (a wrap, a chunk larger than the ring)."""
    host, dev = TaskReplay(spec, seed=seed), DeviceReplay(spec, "cpu", seed=seed)
    rng = np.random.default_rng(0)
    for task, n in [(0, 5), (1, 3), (0, 6), (2, 11), (1, 2)]:
        chunk = _chunk(rng, n, task)
        host.insert(task, chunk)
        dev.insert(task, chunk)
    return host, dev


def test_device_rows_and_bookkeeping_equal_the_host_replays():
    host, dev = _filled()
    for name, rows in host.data.items():
        assert dev.data[name].dtype == {np.float32: torch.float32, np.bool_: torch.bool}[
            rows.dtype.type]
        np.testing.assert_array_equal(dev.data[name].numpy(), rows, err_msg=name)
    for field in ("pos", "size", "inserted"):
        np.testing.assert_array_equal(getattr(dev, field), getattr(host, field))
    assert dev.nbytes() == host.nbytes() == 3 * 8 * SPEC.bytes_per_transition()
    np.testing.assert_array_equal(dev._fill.numpy(), host.size)
    # the float fields are views of one packed tensor (one gather per batch), bools their own
    width = 2 + 1 + 1 + 2 + 2
    assert dev.packed.shape == (3, 8, width)
    for name in ("obs", "action", "reward", "next_obs", "goal"):
        assert dev.data[name].untyped_storage().data_ptr() == dev.packed.untyped_storage().data_ptr()


def test_device_batch_rows_come_from_each_tasks_filled_part():
    spec = ReplaySpec(num_tasks=2, capacity=50, obs_dim=2, act_dim=1)
    rb = DeviceReplay(spec, "cpu", seed=1)
    rng = np.random.default_rng(0)
    rb.insert(0, {k: v for k, v in _chunk(rng, 7, 0).items() if k != "goal"})
    rb.insert(1, {k: v for k, v in _chunk(rng, 30, 1).items() if k != "goal"})
    b = rb.sample_batch(256)
    assert b.obs.shape == (2, 256, 2) and b.action.shape == (2, 256, 1)
    assert b.reward.shape == (2, 256) and b.terminated.dtype == torch.float32
    assert b.cond is None and b.task is None
    assert set(b.reward[0].tolist()) == set(range(7))  # all 7 filled rows, none beyond
    assert set(b.reward[1].tolist()) <= set(range(1000, 1030))
    sub = rb.sample_batch(16, tasks=np.array([1]))
    assert sub.task.tolist() == [1] and sub.cond.tolist() == [1]
    assert set(sub.reward[0].tolist()) <= set(range(1000, 1030))


def test_device_draws_are_uniform():
    spec = ReplaySpec(num_tasks=1, capacity=10, obs_dim=1, act_dim=1)
    rb = DeviceReplay(spec, "cpu", seed=5)
    rb.insert(0, {"obs": np.zeros((4, 1), np.float32), "action": np.zeros((4, 1), np.float32),
                  "reward": np.arange(4, dtype=np.float32), "next_obs": np.zeros((4, 1), np.float32),
                  "terminated": np.zeros(4, bool)})
    draws = torch.cat([rb.sample_batch(1000).reward.reshape(-1) for _ in range(40)])
    counts = np.bincount(draws.numpy().astype(int), minlength=4)
    assert counts.sum() == 40_000
    chi2 = float(((counts - 10_000) ** 2 / 10_000).sum())
    assert chi2 < 16.3, counts  # 3 degrees of freedom: p = 0.001


def test_goal_conditioned_batch_and_host_form():
    _host, dev = _filled()
    b = dev.sample_batch(4, tasks=[0, 2])
    assert b.task.tolist() == [0, 2] and b.cond.shape == (2, 2)  # one goal per group
    s = dev.sample(4, tasks=[0, 2])
    assert s["goal"].shape == (2, 4, 2) and s["terminated"].dtype == np.bool_


@pytest.mark.parametrize("direction", ["host->device", "device->host"])
def test_checkpoints_load_across_kinds(direction):
    host, dev = _filled(seed=3)
    src, kind = (host, lambda: DeviceReplay(SPEC, "cpu", seed=9)) if direction == "host->device" \
        else (dev, lambda: TaskReplay(SPEC, seed=9))
    state = src.state_dict()
    a, b = kind(), kind()
    a.load_state_dict(state)
    b.load_state_dict(state)
    for name, rows in host.data.items():
        np.testing.assert_array_equal(np.asarray(a.data[name]), rows, err_msg=name)
    np.testing.assert_array_equal(a.size, host.size)
    np.testing.assert_array_equal(a.inserted, host.inserted)
    sa, sb = a.sample(8), b.sample(8)  # the RNG reseeded from the other kind's state: alike
    for name in sa:
        np.testing.assert_array_equal(sa[name], sb[name])


def test_device_rng_state_restores_its_draws():
    _host, dev = _filled(seed=4)
    state = dev.state_dict()
    expected = dev.sample_batch(8)
    other = DeviceReplay(SPEC, "cpu", seed=123)
    other.load_state_dict(state)
    torch.testing.assert_close(other.sample_batch(8).reward, expected.reward)


def test_bad_inserts_and_samples_leave_the_rows_alone():
    _host, dev = _filled()
    before = {k: v.clone() for k, v in dev.data.items()}
    with pytest.raises(ValueError, match="task 3 out of range"):
        dev.insert(3, _chunk(np.random.default_rng(1), 2, 0))
    empty = DeviceReplay(SPEC, "cpu")
    with pytest.raises(ValueError, match=r"cannot sample: tasks \[0, 1, 2\]"):
        empty.sample_batch(4)
    for k, v in dev.data.items():
        assert torch.equal(v, before[k]), k


def test_a_replay_too_large_for_the_device_is_a_clear_error(monkeypatch):
    def oom(self):
        raise torch.OutOfMemoryError("CUDA out of memory. Tried to allocate 20.00 GiB")
    monkeypatch.setattr(DeviceReplay, "_allocate", oom)
    with pytest.raises(ValueError, match=r"does not fit on cpu .*--replay-on host"):
        DeviceReplay(SPEC, "cpu")


RUN = "devreplay"


def _transitions(task, seq, n=40):
    rng = np.random.default_rng(seq)
    return wire.Transitions(
        run=RUN, actor="a", task=task, seq=seq, policy_version=0,
        obs=rng.standard_normal((n, 39)).astype(np.float32),
        action=rng.uniform(-1, 1, (n, 4)).astype(np.float32),
        reward=rng.standard_normal(n).astype(np.float32),
        next_obs=rng.standard_normal((n, 39)).astype(np.float32),
        terminated=np.zeros(n, bool), truncated=np.zeros(n, bool),
        success=np.zeros(n, bool)).encode()


def _learner(tmp_path, replay_on):
    cfg = LearnerConfig(run=RUN, suite="custom", tasks=("reach-v3", "push-v3"), hidden=16,
                        depth=1, batch_per_task=8, warmup_steps=10, param_period=2,
                        metrics_port=0, runs_dir=str(tmp_path), checkpoint_minutes=0,
                        device="cpu", replay_on=replay_on)
    learner = LearnerService(cfg, LocalBus(LocalNetwork()))
    learner.wire_up()
    return learner


def test_learner_trains_from_a_device_replay_and_its_checkpoint_resumes_on_the_host(tmp_path):
    learner = _learner(tmp_path, "device")
    assert isinstance(learner.replay, DeviceReplay) and learner.replay_on_device
    for task in (0, 1):
        assert learner.ingest.handle(wire.transitions_key(RUN, task), _transitions(task, 0))
    for _ in range(4):
        assert learner.step()
    assert learner.state.updates == 4
    learner.save_checkpoint()
    rows = {k: v.numpy().copy() for k, v in learner.replay.data.items()}
    learner.close()

    host = _learner(tmp_path, "host")
    assert type(host.replay) is TaskReplay and not host.replay_on_device
    assert host.restore() and host.state.updates == 4
    for k, v in rows.items():
        np.testing.assert_array_equal(host.replay.data[k], v, err_msg=k)
    assert host.step()
    host.close()


def test_replay_on_is_checked():
    with pytest.raises(ValueError, match="replay_on must be one of auto, device, host; got 'gpu'"):
        LearnerConfig(replay_on="gpu")
    assert LearnerConfig().replay_on == "auto"
