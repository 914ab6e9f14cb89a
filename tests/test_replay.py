"""Per-task replay, host (:class:`TaskReplay`) and device (:class:`DeviceReplay`, run on the
CPU here): every behaviour test runs on both kinds."""

import threading

import numpy as np
import pytest
import torch

from mintrl.replay import ReplaySpec, TaskReplay
from mintrl.sac.device_replay import DeviceReplay

SPEC = ReplaySpec(num_tasks=3, capacity=5, obs_dim=2, act_dim=1)


def _device(spec, seed=0):
    return DeviceReplay(spec, "cpu", seed=seed)


@pytest.fixture(params=[TaskReplay, _device], ids=["host", "device"])
def make(request):
    return request.param


def _rows(store):
    return np.asarray(store)  # a numpy array, or a CPU tensor's values


def _chunk(start, n, obs_dim=2):
    r = np.arange(start, start + n, dtype=np.float32)
    return {"obs": np.repeat(r[:, None], obs_dim, 1), "action": r[:, None], "reward": r,
            "next_obs": np.repeat(r[:, None] + 0.5, obs_dim, 1),
            "terminated": (r % 2 == 0)}


def test_storage_layout_and_memory(make):
    rb = make(SPEC)
    assert tuple(rb.data["obs"].shape) == (3, 5, 2)
    assert tuple(rb.data["reward"].shape) == (3, 5)
    assert rb.nbytes() == 3 * 5 * SPEC.bytes_per_transition()
    assert SPEC.bytes_per_transition() == 4 * 2 + 4 + 4 + 4 * 2 + 1


def test_wraparound_full_flag_and_per_task_indexing(make):
    rb = make(SPEC)
    rb.insert(1, _chunk(0, 3))
    assert rb.size.tolist() == [0, 3, 0] and not rb.full[1]
    rb.insert(1, _chunk(3, 4))  # 7 rows into capacity 5: wraps
    assert rb.size[1] == 5 and rb.full[1] and rb.pos[1] == 2
    assert rb.data["reward"][1].tolist() == [5, 6, 2, 3, 4]
    assert rb.inserted[1] == 7
    assert rb.size[0] == 0 and rb.size[2] == 0 and not _rows(rb.data["reward"][0]).any()
    rb.insert(2, _chunk(100, 2))
    assert rb.data["reward"][2, :2].tolist() == [100, 101]
    # a chunk larger than the ring keeps its newest rows, oldest first from pos
    rb.insert(0, _chunk(10, 12))

    def oldest_first(k):
        return np.roll(np.asarray(rb.data["reward"][k]), -int(rb.pos[k])).tolist()

    assert oldest_first(0) == [17, 18, 19, 20, 21] and rb.size[0] == 5 and rb.inserted[0] == 12
    rb.insert(0, _chunk(30, 1))  # the next row replaces the oldest
    assert oldest_first(0) == [18, 19, 20, 21, 30]
    assert oldest_first(1) == [2, 3, 4, 5, 6]  # the wrapped task too


def test_sampling_is_task_balanced_and_from_the_right_task(make):
    rb = make(SPEC, seed=3)
    rb.insert(0, _chunk(0, 5))
    rb.insert(1, _chunk(10, 2))
    rb.insert(2, _chunk(20, 4))
    s = rb.sample(64)
    assert s["obs"].shape == (3, 64, 2) and s["reward"].shape == (3, 64)
    assert set(s["reward"][0].tolist()) <= {0, 1, 2, 3, 4}
    assert set(s["reward"][1].tolist()) == {10, 11}
    assert set(s["reward"][2].tolist()) <= {20, 21, 22, 23}
    np.testing.assert_array_equal(s["next_obs"], s["obs"] + 0.5)
    sub = rb.sample(8, tasks=[2, 1])
    assert sub["reward"].shape == (2, 8) and set(sub["reward"][1].tolist()) <= {10, 11}


def test_sampling_empty_task_is_an_error(make):
    rb = make(SPEC)
    rb.insert(0, _chunk(0, 2))
    with pytest.raises(ValueError, match=r"\[1, 2\]"):
        rb.sample(4)


def test_save_restore_with_rng_state(make):
    rb = make(SPEC, seed=7)
    rb.insert(0, _chunk(0, 5))
    rb.insert(1, _chunk(10, 3))
    rb.insert(2, _chunk(20, 6))
    state = rb.state_dict()
    expected = rb.sample(16)
    other = make(SPEC, seed=99)
    other.load_state_dict(state)
    got = other.sample(16)
    for k in expected:
        np.testing.assert_array_equal(got[k], expected[k])
    assert other.inserted.tolist() == rb.inserted.tolist()
    with pytest.raises(ValueError, match="spec mismatch"):
        make(ReplaySpec(num_tasks=3, capacity=6, obs_dim=2, act_dim=1)).load_state_dict(state)


def test_bad_spec():
    with pytest.raises(ValueError, match="capacity"):
        ReplaySpec(num_tasks=1, capacity=0, obs_dim=2, act_dim=1)


DEVICES = ["cpu", pytest.param("cuda", marks=pytest.mark.skipif(
    not torch.cuda.is_available(), reason="needs CUDA (bench/gpu.sh runs it there)"))]


@pytest.mark.parametrize("device", DEVICES)
def test_device_replay_checkpoints_and_task_subsets(device):
    """The paths a CUDA learner takes beyond plain draws: a host checkpoint into the device
    replay (rows copied in task by task, fills copied over), the device replay's own checkpoint
    into another (its generator state restored: the same draws), and draws of a task subset
    (the ids copied over from page-locked memory), as a goal suite's updates make."""
    host = TaskReplay(SPEC, seed=2)
    for task, (start, n) in enumerate([(0, 4), (10, 7), (20, 2)]):
        host.insert(task, _chunk(start, n))
    dev = DeviceReplay(SPEC, device, seed=5)
    dev.load_state_dict(host.state_dict())
    for name, rows in host.data.items():
        np.testing.assert_array_equal(dev.data[name].cpu().numpy(), rows, err_msg=name)
    assert dev._fill.cpu().tolist() == host.size.tolist()
    b = dev.sample_batch(64, tasks=[2, 0])
    assert b.task.tolist() == [2, 0] and b.cond.tolist() == [2, 0]
    assert set(b.reward[0].tolist()) == {20, 21} and set(b.reward[1].tolist()) <= {0, 1, 2, 3}
    np.testing.assert_array_equal(b.next_obs.cpu().numpy(), b.obs.cpu().numpy() + 0.5)
    state = dev.state_dict()
    expected = dev.sample_batch(16, tasks=[1])
    other = DeviceReplay(SPEC, device, seed=99)
    other.load_state_dict(state)
    assert torch.equal(other.sample_batch(16, tasks=[1]).reward, expected.reward)


@pytest.mark.parametrize("device", DEVICES)
def test_inserts_from_another_thread_while_the_learner_samples(device):
    """As in the learner: ingest inserts on its thread, the loop samples on its own, both under
    one lock. On CUDA both queue on the same stream, so a batch holds whole rows as they were
    when it was drawn, and the rings end as a host replay given the same chunks."""
    spec = ReplaySpec(num_tasks=2, capacity=64, obs_dim=2, act_dim=1)
    dev, host, lock = DeviceReplay(spec, device), TaskReplay(spec), threading.Lock()
    chunks = [(t, _chunk(100_000 * t + 7 * i, 7)) for i in range(150) for t in (0, 1)]
    for task, chunk in chunks[:2]:
        dev.insert(task, chunk)
        host.insert(task, chunk)

    def ingest():
        for task, chunk in chunks[2:]:
            with lock:
                dev.insert(task, chunk)
            host.insert(task, chunk)

    thread = threading.Thread(target=ingest)
    thread.start()
    batches = []
    while thread.is_alive() or not batches:
        with lock:
            batches.append(dev.sample_batch(32))
    thread.join()
    for b in batches:
        r = b.reward.cpu().numpy()
        np.testing.assert_array_equal(b.obs.cpu().numpy(), np.stack([r, r], -1))
        np.testing.assert_array_equal(b.next_obs.cpu().numpy(), np.stack([r, r], -1) + 0.5)
        np.testing.assert_array_equal(b.action.cpu().numpy()[..., 0], r)
        np.testing.assert_array_equal(b.terminated.cpu().numpy(), (r % 2 == 0).astype(np.float32))
        assert (r[0] < 100_000).all() and (r[1] >= 100_000).all()
    state = dev.state_dict()
    for name, rows in host.data.items():
        np.testing.assert_array_equal(state["data"][name], rows, err_msg=name)
