"""Small shared builders for tests."""

import contextlib
import threading

import torch

from mintrl.nn import make_net

GOAL_DIM = 3


def build(kind, in_dim=7, out_dim=5, num_tasks=4, hidden=16, depth=2, **extra):
    if kind == "goal_mint":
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
    if kind == "goal_mint":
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
