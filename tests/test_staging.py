"""The packed batch (one host buffer, one copy: how a GPU learner stages replay samples) equals
``Batch.from_replay``'s, field by field, for every kind of sample the learner draws."""

import dataclasses

import numpy as np
import pytest
import torch

from mintrl.replay import ReplaySpec, TaskReplay
from mintrl.sac.learning import Batch
from mintrl.sac.staging import Stager


def _replay(goal_dim=0, tasks=4, rows=50):
    rb = TaskReplay(ReplaySpec(num_tasks=tasks, capacity=rows, obs_dim=39, act_dim=4,
                               goal_dim=goal_dim), seed=0)
    rng = np.random.default_rng(1)
    for k in range(tasks):
        data = {"obs": rng.standard_normal((rows, 39), dtype=np.float32),
                "action": rng.uniform(-1, 1, (rows, 4)).astype(np.float32),
                "reward": rng.standard_normal(rows, dtype=np.float32),
                "next_obs": rng.standard_normal((rows, 39), dtype=np.float32),
                "terminated": rng.random(rows) < 0.3}
        if goal_dim:
            data["goal"] = np.repeat(rng.standard_normal((1, goal_dim), dtype=np.float32), rows, 0)
        rb.insert(k, data)
    return rb


@pytest.mark.parametrize("goal_dim, tasks", [(0, None), (0, np.array([0, 2, 3])),
                                             (3, np.array([1, 3]))])
def test_packed_batch_equals_from_replay(goal_dim, tasks):
    rb = _replay(goal_dim)
    stager = Stager("cpu", pack=True)
    for rows in (16, 16, 40, 16):  # buffers taken in turn, grown for the larger batch
        sample = rb.sample(rows, tasks)
        want = Batch.from_replay(sample, tasks=tasks)
        keep = stager.batch(sample, tasks)
        for _ in range(2):  # the next batches reuse both buffers: this one stays intact
            stager.batch(rb.sample(rows, tasks), tasks)
        for field in dataclasses.fields(Batch):
            a, b = getattr(keep, field.name), getattr(want, field.name)
            if b is None:
                assert a is None, field.name
                continue
            assert a.dtype == b.dtype and a.shape == b.shape, field.name
            assert torch.equal(a, b), field.name
        assert keep.obs.is_contiguous() and keep.next_obs.is_contiguous()


def test_on_a_cpu_the_stager_is_from_replay_itself():
    rb = _replay()
    sample = rb.sample(8)
    batch = Stager("cpu").batch(sample)
    assert batch.obs.data_ptr() == torch.from_numpy(sample["obs"]).data_ptr()  # no copy
