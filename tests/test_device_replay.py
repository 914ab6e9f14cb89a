"""The device replay (run on the CPU here): the host replay's rows, batches drawn on the device,
checkpoints shared with the host replay, and the learner's ``replay_on`` setting."""

import dataclasses

import numpy as np
import pytest
import torch

from mintrl import wire
from mintrl.bus import LocalBus, LocalNetwork
from mintrl.config import SettingError
from mintrl.replay import ReplaySpec, TaskReplay, seed_of
from mintrl.sac.device_replay import DeviceReplay
from services.learner.config import LearnerConfig
from services.learner.settings import check, check_device_memory, make_replay, replay_on_device
from tests.helpers import random_transitions, small_learner

SPEC = ReplaySpec(num_tasks=3, capacity=8, obs_dim=2, act_dim=1, goal_dim=2)


def _chunk(n, task, start=0):
    """Rows whose every field is a function of the row's id (the reward): a gather that mixes
    rows, or columns of fields, shows in :func:`_check_rows`."""
    ids = (1000 * task + start + np.arange(n)).astype(np.float32)
    return {"obs": np.stack([ids, -ids], 1), "action": (ids + 0.25)[:, None],
            "reward": ids, "next_obs": np.stack([ids + 0.5, -ids - 0.5], 1),
            "terminated": ids % 3 == 0, "goal": np.stack([ids * 2, ids * 3], 1)}


def _check_rows(fields, goal_per_row=True):
    r = np.asarray(fields["reward"])
    np.testing.assert_array_equal(np.asarray(fields["obs"]), np.stack([r, -r], -1))
    np.testing.assert_array_equal(np.asarray(fields["action"])[..., 0], r + 0.25)
    np.testing.assert_array_equal(np.asarray(fields["next_obs"]), np.stack([r + 0.5, -r - 0.5], -1))
    np.testing.assert_array_equal(np.asarray(fields["terminated"]).astype(bool), r % 3 == 0)
    if goal_per_row and "goal" in fields:
        np.testing.assert_array_equal(np.asarray(fields["goal"]), np.stack([r * 2, r * 3], -1))


def _filled(spec=SPEC, seed=0):
    """A host and a device replay given the same chunks (a wrap, a chunk larger than the ring)."""
    host, dev = TaskReplay(spec, seed=seed), DeviceReplay(spec, "cpu", seed=seed)
    start = [0, 0, 0]
    for task, n in [(0, 5), (1, 3), (0, 6), (2, 11), (1, 2)]:
        chunk = _chunk(n, task, start[task])
        start[task] += n
        host.insert(task, chunk)
        dev.insert(task, chunk)
    return host, dev


@pytest.mark.parametrize("kind", ["host", "device"])
def test_every_field_of_a_sampled_row_is_that_row(kind):
    host, dev = _filled()
    rb = host if kind == "host" else dev
    for tasks in (None, [0, 2], [1]):
        _check_rows(rb.sample(64, tasks=tasks))
    b = dev.sample_batch(64, tasks=[0, 2])
    _check_rows({"obs": b.obs, "action": b.action, "reward": b.reward, "next_obs": b.next_obs,
                 "terminated": b.terminated})
    first = b.reward[:, 0].numpy()  # a goal-conditioned batch: one goal per group, its rows'
    np.testing.assert_array_equal(b.cond.numpy(), np.stack([first * 2, first * 3], -1))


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


def test_device_batch_rows_come_from_each_tasks_filled_part():
    spec = ReplaySpec(num_tasks=2, capacity=50, obs_dim=2, act_dim=1)
    rb = DeviceReplay(spec, "cpu", seed=1)
    rb.insert(0, {k: v for k, v in _chunk(7, 0).items() if k != "goal"})
    rb.insert(1, {k: v for k, v in _chunk(30, 1).items() if k != "goal"})
    b = rb.sample_batch(256)
    assert b.obs.shape == (2, 256, 2) and b.action.shape == (2, 256, 1)
    assert b.reward.shape == (2, 256) and b.terminated.dtype == torch.float32
    assert b.cond is None and b.task is None
    assert all(t.is_contiguous() for t in (b.obs, b.action, b.reward, b.next_obs, b.terminated))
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
    assert set((b.reward[1] // 1000).tolist()) == {2}  # group 1 is task 2's
    s = dev.sample(4, tasks=[0, 2])
    assert s["goal"].shape == (2, 4, 2) and s["terminated"].dtype == np.bool_


@pytest.mark.parametrize("direction", ["host->device", "device->host"])
def test_checkpoints_load_across_kinds(direction):
    host, dev = _filled(seed=3)
    if direction == "host->device":
        src, kind = host, lambda seed: DeviceReplay(SPEC, "cpu", seed=seed)
    else:
        src, kind = dev, lambda seed: TaskReplay(SPEC, seed=seed)
    state = src.state_dict()
    a, b = kind(1), kind(2)  # seeded apart: alike after loading only if the load sets the RNG
    a.load_state_dict(state)
    b.load_state_dict(state)
    for name, rows in host.data.items():
        np.testing.assert_array_equal(np.asarray(a.data[name]), rows, err_msg=name)
    np.testing.assert_array_equal(a.size, host.size)
    np.testing.assert_array_equal(a.inserted, host.inserted)
    sa, sb = a.sample(8), b.sample(8)  # the RNG reseeded from the other kind's state: alike
    for name in sa:
        np.testing.assert_array_equal(sa[name], sb[name])
    _check_rows(sa)
    src.sample(8)  # the source's RNG moves on: a checkpoint of it seeds other draws
    before, after = kind(1), kind(1)
    before.load_state_dict(state)
    after.load_state_dict(src.state_dict())
    assert not np.array_equal(before.sample(64)["reward"], after.sample(64)["reward"])


def test_seeds_follow_the_generator_state():
    g = torch.Generator().manual_seed(4)
    before = g.get_state()
    torch.rand(100, generator=g)
    after = g.get_state()
    assert seed_of(before) != seed_of(after)  # a long state: every byte counts, not its repr
    assert seed_of({"torch_generator": after, "device": "cpu"}) == seed_of(after)
    numpy_state = np.random.default_rng(3).bit_generator.state
    assert seed_of(numpy_state) == seed_of(np.random.default_rng(3).bit_generator.state)
    assert seed_of(numpy_state) != seed_of(np.random.default_rng(4).bit_generator.state)


def test_a_generator_state_of_another_device_type_reseeds():
    _host, dev = _filled()
    cuda_like = {"torch_generator": torch.zeros(16, dtype=torch.uint8), "device": "cuda"}
    state = {**dev.state_dict(), "rng": cuda_like}  # a CUDA run's checkpoint
    other = DeviceReplay(SPEC, "cpu")
    other.load_state_dict(state)  # a CPU generator cannot take that state: reseeded from it
    again = DeviceReplay(SPEC, "cpu", seed=77)
    again.load_state_dict(state)
    torch.testing.assert_close(other.sample_batch(8).reward, again.sample_batch(8).reward)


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
        dev.insert(3, _chunk(2, 0))
    empty = DeviceReplay(SPEC, "cpu")
    with pytest.raises(ValueError, match=r"cannot sample: tasks \[0, 1, 2\]"):
        empty.sample_batch(4)
    for tasks in ([-1], [3], [0.5]):  # numpy would wrap the -1 to the last task
        with pytest.raises(ValueError, match=r"tasks must be ids in \[0, 3\)"):
            _host.sample(2, tasks=tasks)
        with pytest.raises(ValueError, match=r"tasks must be ids in \[0, 3\)"):
            dev.sample_batch(2, tasks=tasks)
    for k, v in dev.data.items():
        assert torch.equal(v, before[k]), k


def test_a_replay_too_large_for_the_device_is_a_clear_error(monkeypatch):
    def oom(self):
        raise torch.OutOfMemoryError("CUDA out of memory. Tried to allocate 20.00 GiB")
    monkeypatch.setattr(DeviceReplay, "_allocate", oom)
    with pytest.raises(ValueError, match=r"does not fit on cpu .*--replay-on host"):
        DeviceReplay(SPEC, "cpu")


RUN = "devreplay"


def _learner(tmp_path, replay_on):
    return small_learner(tmp_path, RUN, device="cpu", replay_on=replay_on)


def test_learner_trains_from_a_device_replay_and_its_checkpoint_resumes_on_the_host(tmp_path):
    learner = _learner(tmp_path, "device")
    assert isinstance(learner.replay, DeviceReplay) and learner.replay_on_device
    for task in (0, 1):
        assert learner.ingest.handle(wire.transitions_key(RUN, task), random_transitions(RUN, task, 0))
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


def test_where_replay_lives():
    cpu, cuda = torch.device("cpu"), torch.device("cuda")
    assert not replay_on_device("auto", cpu) and replay_on_device("auto", cuda)
    assert replay_on_device("device", cpu) and not replay_on_device("host", cuda)
    assert type(_learner_replay("auto")) is TaskReplay  # the CPU default
    assert type(_learner_replay("device")) is DeviceReplay


def _learner_replay(replay_on):
    cfg = LearnerConfig(run=RUN, suite="MT10", device="cpu", replay_on=replay_on, capacity=16)
    return make_replay(cfg, check(cfg))


def test_a_replay_beyond_the_gpus_free_memory_is_a_bad_setting(monkeypatch):
    monkeypatch.setattr(torch.cuda, "mem_get_info", lambda device=None: (2**30, 80 * 2**30))
    spec = ReplaySpec(num_tasks=50, capacity=100_000, obs_dim=39, act_dim=4)  # 1.55 GiB
    with pytest.raises(ValueError, match=r"1\.55 GiB does not fit in 80% of the 1\.00 GiB free"):
        check_device_memory(spec, torch.device("cuda"))
    check_device_memory(ReplaySpec(num_tasks=10, capacity=100_000, obs_dim=39, act_dim=4),
                        torch.device("cuda"))  # 0.31 GiB: fits


def test_replay_on_is_checked():
    with pytest.raises(ValueError, match="replay_on must be one of auto, device, host; got 'gpu'"):
        LearnerConfig(replay_on="gpu")
    assert LearnerConfig().replay_on == "auto"


def test_learner_seed_must_leave_room_for_every_task_seed():
    """Task i's envs are seeded seed + i, which Meta-World takes below 2**32."""
    from services.learner.settings import check

    check(LearnerConfig(seed=2**32 - 10, suite="MT10"))
    with pytest.raises(ValueError, match="seed must be below 2\\*\\*32 - 10"):
        check(LearnerConfig(seed=2**32 - 9, suite="MT10"))
    for bad in (-1, 2**32):
        with pytest.raises(ValueError, match="seed must be in"):
            LearnerConfig(seed=bad)


@pytest.mark.parametrize("other", [{"tasks": ("push-v3", "reach-v3")}, {"hidden": 8},
                                   {"method": "film"}, {"capacity": 77}])
def test_a_checkpoint_resumes_only_the_run_that_saved_it(tmp_path, other):
    """Replay buckets, temperatures and per-task parameters are indexed by task: tasks in
    another order used to load silently, each task then training on another's data."""
    learner = _learner(tmp_path, "host")
    learner.save_checkpoint()
    learner.close()
    from services.learner.service import LearnerService

    resumed = LearnerService(dataclasses.replace(learner.cfg, **other), LocalBus(LocalNetwork()))
    with pytest.raises(SettingError, match="saved by a run with other settings"):
        resumed.restore()
    same = _learner(tmp_path, "host")
    assert same.restore()
    same.close()
    from services.learner.service import LearnerService

    spelled = LearnerService(dataclasses.replace(learner.cfg, suite="CUSTOM"),
                             LocalBus(LocalNetwork()))  # the suite's name in another case
    assert spelled.restore()
    spelled.close()


def test_the_learner_seed_fixes_the_update_noise(tmp_path):
    """``--seed`` seeds the networks and the update's policy noise (torch's global generator):
    two learners of one seed make the same first updates; another seed does not."""
    def first_updates(seed):
        learner = small_learner(tmp_path / str(seed) / str(len(runs)), RUN, device="cpu",
                                seed=seed)
        for task in (0, 1):
            learner.ingest.handle(wire.transitions_key(RUN, task), random_transitions(RUN, task, 0))
        for _ in range(2):
            assert learner.step()
        out = [p.detach().clone() for p in learner.state.nets.actor.parameters()]
        learner.close()
        return out

    runs = []
    for seed in (3, 3, 4):
        torch.randn(len(runs) + 1)  # whatever drew from torch's generator before, differently
        runs.append(first_updates(seed))
    assert all(torch.equal(a, b) for a, b in zip(runs[0], runs[1], strict=True))
    assert not all(torch.equal(a, b) for a, b in zip(runs[0], runs[2], strict=True))


@pytest.mark.parametrize("direction", ["host->host", "host->device", "device->host",
                                       "device->device"])
def test_a_replay_no_task_has_filled_round_trips(direction):
    """Every task below capacity: the checkpoint holds the filled rows only (rows past the
    largest fill were never written), and the load zeroes the rest of each ring."""
    make = {"host": lambda: TaskReplay(SPEC, seed=5), "device": lambda: DeviceReplay(SPEC, "cpu", seed=5)}
    src_kind, dst_kind = direction.split("->")
    src = make[src_kind]()
    for task, n in [(0, 3), (1, 5), (2, 1)]:
        src.insert(task, _chunk(n, task))
    state = src.state_dict()
    assert all(np.asarray(v).shape[1] == 5 for v in state["data"].values())  # not capacity 8
    dst = make[dst_kind]()
    dst.insert(0, _chunk(8, 0, start=500))  # what the load must replace, wholly
    dst.load_state_dict(state)
    np.testing.assert_array_equal(dst.size, [3, 5, 1])
    for name, rows in src.data.items():
        got, want = np.asarray(dst.data[name]), np.asarray(rows)
        np.testing.assert_array_equal(got, want, err_msg=name)
        assert not got[0, 3:].any() and not got[2, 1:].any(), name  # zeroed past the fill
    sample = dst.sample(16)
    _check_rows(sample)
    assert (np.asarray(sample["reward"])[0] < 3).all()  # task 0 draws its 3 rows only
