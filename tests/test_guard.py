"""Bad learning signals: a non-finite update is skipped, counted and rolled back; never published."""

import numpy as np
import torch

from mintrl import wire
from mintrl.bus import LocalBus, LocalNetwork
from services.learner.config import LearnerConfig
from services.learner.service import LearnerService

RUN = "guard"


def _chunk(task, seq, n=40):
    rng = np.random.default_rng(seq)
    return wire.Transitions(
        run=RUN, actor="a", task=task, seq=seq, policy_version=0,
        obs=rng.standard_normal((n, 39)).astype(np.float32),
        action=rng.uniform(-1, 1, (n, 4)).astype(np.float32),
        reward=rng.standard_normal(n).astype(np.float32),
        next_obs=rng.standard_normal((n, 39)).astype(np.float32),
        terminated=np.zeros(n, bool), truncated=np.zeros(n, bool),
        success=np.zeros(n, bool)).encode()


def test_non_finite_update_is_rolled_back_and_never_published(tmp_path):
    net = LocalNetwork()
    cfg = LearnerConfig(run=RUN, suite="custom", tasks=("reach-v3", "push-v3"), hidden=16, depth=1,
                        batch_per_task=8, warmup_steps=10, param_period=2, metrics_port=0,
                        runs_dir=str(tmp_path), checkpoint_minutes=0)
    learner = LearnerService(cfg, LocalBus(net))
    learner.wire_up()
    published = []
    watcher = LocalBus(net)
    watcher.subscribe(wire.params_key(RUN), lambda _k, p: published.append(wire.decode_params(p)))
    for task in (0, 1):
        learner.ingest.handle(wire.transitions_key(RUN, task), _chunk(task, 0))
    learner.guard.remember(learner.state)
    for _ in range(4):
        assert learner.step()
    good = {k: v.copy() for k, v in learner.state.nets.actor.export().items()}
    with torch.no_grad():  # a diverged critic: the next update's losses are NaN
        next(iter(learner.state.nets.q1.parameters())).fill_(float("nan"))
    n_published = len(published)
    assert learner.step()
    assert learner.metrics.updates_skipped._value.get() == 1
    assert learner.state.updates == 5  # counting goes on, versions never repeat
    for k, v in learner.state.nets.actor.export().items():
        np.testing.assert_array_equal(v, good[k])
    assert all(torch.isfinite(p).all() for p in learner.state.nets.q1.parameters())
    for _ in range(3):
        assert learner.step()  # training continues from the good state
    assert learner.publisher.flush(10)  # params go out on the publisher's thread
    assert len(published) > n_published
    for msg in published:
        assert all(np.isfinite(t).all() for t in msg.tensors.values())
    versions = [m.version for m in published]
    assert versions == sorted(versions)
    learner.close()
    watcher.close()
