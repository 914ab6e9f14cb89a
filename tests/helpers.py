"""Small shared builders for tests."""

import contextlib
import threading

import numpy as np
import torch

from mintrl.nn import make_net
from mintrl.nn.functional import GOAL_KINDS

GOAL_DIM = 3


def build(kind, in_dim=7, out_dim=5, num_tasks=4, hidden=16, depth=2, **extra):
    if kind in GOAL_KINDS:
        extra.setdefault("goal_dim", GOAL_DIM)
    return make_net(kind, in_dim, out_dim, num_tasks, hidden, depth, **extra)


def randomize(net, scale=0.3):
    """Move every learned parameter off its initial value (identity M, zero generators...)."""
    with torch.no_grad():
        for p in net.parameters():
            p.add_(scale * torch.randn_like(p))
    return net


def conditions(kind, n, num_tasks=4):
    """Random per-row task ids, or goals drawn from a few distinct goals."""
    if kind in GOAL_KINDS:
        goals = torch.randn(3, GOAL_DIM)
        return goals[torch.randint(0, 3, (n,))]
    return torch.randint(0, num_tasks, (n,))


@contextlib.contextmanager
def running(*services):
    """Run each service's ``run`` on a daemon thread; on exit stop, join and close them all."""
    threads = [threading.Thread(target=s.run, daemon=True) for s in services]
    for t in threads:
        t.start()
    try:
        yield
    finally:
        for s in services:
            s.stop_event.set()
        for t in threads:
            t.join(30)
        for s in reversed(services):
            s.close()


def random_transitions(run, task, seq, n=40):
    """An encoded chunk of ``n`` random MT-sized transitions (seeded by ``seq``)."""
    from mintrl import wire
    rng = np.random.default_rng(seq)
    return wire.Transitions(
        run=run, actor="a", task=task, seq=seq, policy_version=0,
        obs=rng.standard_normal((n, 39)).astype(np.float32),
        action=rng.uniform(-1, 1, (n, 4)).astype(np.float32),
        reward=rng.standard_normal(n).astype(np.float32),
        next_obs=rng.standard_normal((n, 39)).astype(np.float32),
        terminated=np.zeros(n, bool), truncated=np.zeros(n, bool),
        success=np.zeros(n, bool)).encode()


def small_learner(tmp_path, run, net=None, **settings):
    """A wired in-process learner of two tasks with tiny networks, on the in-process bus."""
    from mintrl.bus import LocalBus, LocalNetwork
    from services.learner.config import LearnerConfig
    from services.learner.service import LearnerService
    cfg = LearnerConfig(run=run, suite="custom", tasks=("reach-v3", "push-v3"), hidden=16, depth=1,
                        batch_per_task=8, warmup_steps=10, param_period=2, metrics_port=0,
                        runs_dir=str(tmp_path), **{"checkpoint_minutes": 0, **settings})
    learner = LearnerService(cfg, LocalBus(net or LocalNetwork()))
    learner.wire_up()
    return learner


def msgpack_objects(o):
    """The objects msgpack builds for decoded value ``o`` (a map entry counts two)."""
    items = [*o, *o.values()] if type(o) is dict else o if type(o) is list else []
    return 1 + sum(msgpack_objects(x) for x in items)
