"""Bad learning signals: a non-finite update is skipped, counted and rolled back; never published."""

import math

import numpy as np
import pytest
import torch

from mintrl import checkpoint, wire
from mintrl.bus import LocalBus, LocalNetwork
from tests.helpers import random_transitions, small_learner

RUN = "guard"


def _chunk(task, seq, n=40):
    return random_transitions(RUN, task, seq, n)


def _learner(tmp_path, net):
    learner = small_learner(tmp_path, RUN, net)
    learner.guard.keep_share = math.inf  # keep the good state at every publish (default: 0.5%)
    for task in (0, 1):
        learner.ingest.handle(wire.transitions_key(RUN, task), _chunk(task, 0))
    learner.guard.remember(learner.state)
    return learner


def _watch(net):
    """A subscriber to the params the learner publishes, and the list they land in."""
    published = []
    watcher = LocalBus(net)
    watcher.subscribe(wire.params_key(RUN), lambda _k, p: published.append(wire.decode_params(p)))
    return watcher, published


def _poison_critic(learner):
    with torch.no_grad():  # a diverged critic: the next update's losses are NaN
        next(iter(learner.state.nets.q1.parameters())).fill_(float("nan"))


def _skipped(learner):
    return learner.metrics.updates_skipped._value.get()


def test_non_finite_update_is_rolled_back_and_never_published(tmp_path):
    net = LocalNetwork()
    learner = _learner(tmp_path, net)
    watcher, published = _watch(net)
    for _ in range(4):
        assert learner.step()
    good = {k: v.copy() for k, v in learner.state.nets.actor.export().items()}
    _poison_critic(learner)
    n_published = len(published)
    assert learner.step() and _skipped(learner) == 0  # update 5: not checked before a publish
    assert not all(np.isfinite(v).all() for v in learner.state.nets.actor.export().values())
    assert learner.step()  # update 6 would publish: the check finds the window bad
    assert _skipped(learner) == 2  # updates 5 and 6 discarded
    assert learner.state.updates == 6  # counting goes on, versions never repeat
    for k, v in learner.state.nets.actor.export().items():
        np.testing.assert_array_equal(v, good[k])
    assert all(torch.isfinite(p).all() for p in learner.state.nets.q1.parameters())
    assert learner.guard.losses and all(np.isfinite(list(learner.guard.losses.values())))
    for _ in range(4):
        assert learner.step()  # training continues from the good state
    assert _skipped(learner) == 2
    assert learner.publisher.flush(10)  # params go out on the publisher's thread
    assert len(published) > n_published
    for msg in published:
        assert all(np.isfinite(t).all() for t in msg.tensors.values())
    versions = [m.version for m in published]
    assert versions == sorted(versions)
    learner.close()
    watcher.close()


def test_publish_or_checkpoint_between_checks_rolls_a_bad_window_back_first(tmp_path):
    """A params refresh or a checkpoint can come between two regular checks: each checks first,
    so neither ever carries the non-finite state."""
    net = LocalNetwork()
    learner = _learner(tmp_path, net)
    watcher, published = _watch(net)
    for _ in range(2):
        assert learner.step()
    _poison_critic(learner)
    assert learner.step() and _skipped(learner) == 0  # update 3: no check yet
    learner.publish_params()  # a refresh between checks
    assert _skipped(learner) == 1
    assert learner.publisher.flush(10)
    assert published and all(np.isfinite(t).all() for m in published for t in m.tensors.values())
    assert learner.step()  # update 4 (checked: fine)
    _poison_critic(learner)
    assert learner.step()  # update 5
    path = learner.save_checkpoint()
    assert _skipped(learner) == 2
    tensors = list(_tensors(checkpoint.load(path, restore_rng=False)["sac"]))
    assert tensors and all(torch.isfinite(t).all() for t in tensors)
    learner.close()
    watcher.close()


def _tensors(tree):
    if isinstance(tree, torch.Tensor):
        yield tree
    elif isinstance(tree, dict):
        for v in tree.values():
            yield from _tensors(v)
    elif isinstance(tree, (list, tuple)):
        for v in tree:
            yield from _tensors(v)


def test_a_step_between_checks_reads_nothing_back_from_the_device(tmp_path, monkeypatch):
    """Between two params publishes an update leaves its results on the device: nothing in
    the step reads a tensor's value on the host (on a GPU each such read would wait for the
    queued work)."""
    net = LocalNetwork()
    learner = _learner(tmp_path, net)
    for _ in range(2):
        assert learner.step()  # updates 1 and 2 (checked, published)

    def no_host_read(*_a, **_k):
        raise AssertionError("a tensor was read on the host between checks")

    with monkeypatch.context() as m:
        for name in ("item", "tolist", "__bool__", "__float__", "__int__", "__index__", "numpy",
                 "cpu", "__array__"):
            m.setattr(torch.Tensor, name, no_host_read)
        assert learner.step()  # update 3: nothing read back
        assert learner.guard.pending == 1
    assert learner.step()  # update 4: checked and published
    assert learner.guard.pending == 0 and _skipped(learner) == 0
    learner.close()


def test_the_good_state_is_kept_only_as_often_as_its_cost_allows(tmp_path):
    """Copying the state costs ~10 ms at paper size on a CPU, so a publish keeps it only when
    the copy's cost stays within ``keep_share`` of the time since the last; a rollback then goes
    further back and discards more."""
    learner = _learner(tmp_path, LocalNetwork())  # kept once, before any update
    learner.guard.keep_share = 1e-12  # the next copy would be due in years
    start = {k: v.copy() for k, v in learner.state.nets.actor.export().items()}
    for _ in range(4):
        assert learner.step()  # publishes at 2 and 4, keeps nothing
    assert learner.guard.since_good == 4
    _poison_critic(learner)
    for _ in range(2):
        assert learner.step()
    assert _skipped(learner) == 6  # all six updates since the kept state
    for k, v in learner.state.nets.actor.export().items():
        np.testing.assert_array_equal(v, start[k])
    learner.close()


def _freeze_a_critic_weight(learner):
    """An infinite second moment (once a gradient beyond ~1e19): that weight's Adam steps are
    zeros from then on, while every loss and everything published stays finite."""
    moments = next(iter(learner.state.critic_opt.state.values()))
    moments["exp_avg_sq"].view(-1)[0] = float("inf")
    return moments


def test_a_non_finite_optimiser_moment_is_rolled_back_before_the_state_is_kept(tmp_path):
    learner = _learner(tmp_path, LocalNetwork())  # keep_share inf: a copy due at every publish
    for _ in range(2):
        assert learner.step()  # updates 1 and 2 (published, kept)
    _freeze_a_critic_weight(learner)
    assert learner.step()  # update 3
    assert learner.step()  # update 4: a copy is due, so the whole state is checked first
    assert _skipped(learner) == 2
    moments = next(iter(learner.state.critic_opt.state.values()))
    assert torch.isfinite(moments["exp_avg_sq"]).all()
    assert learner.guard.losses and all(np.isfinite(list(learner.guard.losses.values())))
    for _ in range(2):
        assert learner.step()
    assert _skipped(learner) == 2
    learner.close()


def test_only_a_kept_copy_or_a_checkpoint_pays_for_the_whole_state_check(tmp_path):
    """Between copies a publish checks the losses and the actor (cheap); a checkpoint checks
    everything and never holds a non-finite moment."""
    learner = _learner(tmp_path, LocalNetwork())
    learner.guard.keep_share = 1e-12  # no copy due again
    assert learner.step() and learner.step()
    _freeze_a_critic_weight(learner)
    assert learner.step() and learner.step()  # update 4 publishes: not looked at
    assert _skipped(learner) == 0
    path = learner.save_checkpoint()
    assert _skipped(learner) == 4  # back to the copy kept before update 1
    tensors = list(_tensors(checkpoint.load(path, restore_rng=False)["sac"]))
    assert tensors and all(torch.isfinite(t).all() for t in tensors if t.is_floating_point())
    learner.close()


def test_state_finite_sees_every_part_of_the_state(tmp_path):
    import copy

    from services.learner.guard import params_finite, state_finite

    learner = _learner(tmp_path, LocalNetwork())
    assert learner.step() and learner.step()  # the optimisers have state
    state = learner.state
    good = copy.deepcopy(state.state_dict())
    assert bool(state_finite(state)) and bool(params_finite(state))
    pokes = {"target critic": lambda: next(iter(state.nets.q1_target.parameters())),
             "actor moment": lambda: next(iter(state.actor_opt.state.values()))["exp_avg"],
             "critic moment": lambda: next(iter(state.critic_opt.state.values()))["exp_avg_sq"],
             "temperature step": lambda: next(iter(state.alpha_opt.state.values()))["step"]}
    for what, tensor in pokes.items():
        t = tensor()
        with torch.no_grad():
            t[(0,) * t.dim()] = float("nan")  # (a target critic's tensor is a strided view)
        assert not bool(state_finite(state)), what
        assert bool(params_finite(state)), what  # none of these is published
        state.load_state_dict(copy.deepcopy(good))
        assert bool(state_finite(state))
    learner.close()


def test_a_run_starts_from_finite_moments_or_not_at_all(tmp_path):
    """A checkpoint written before the whole state was checked may carry an infinite moment:
    that optimiser's moments start anew; a non-finite network tensor is an error."""
    learner = _learner(tmp_path, LocalNetwork())
    assert learner.step() and learner.step()
    _freeze_a_critic_weight(learner)
    learner.guard.start(learner.state)
    assert not learner.state.critic_opt.state and learner.state.actor_opt.state
    assert learner.step() and learner.step() and _skipped(learner) == 0  # trains on
    _poison_critic(learner)
    with pytest.raises(RuntimeError, match="non-finite network tensors"):
        learner.guard.start(learner.state)
    learner.close()


def test_losses_of_a_discarded_window_are_never_reported(tmp_path):
    """A checkpoint right after a rollback settles with no update pending: the discarded NaN
    losses must not come back as the newest good ones."""
    learner = _learner(tmp_path, LocalNetwork())
    assert learner.step() and learner.step()
    good = dict(learner.guard.losses)
    _poison_critic(learner)
    assert learner.step() and learner.step()  # the window with NaN losses is rolled back
    assert _skipped(learner) == 2
    learner.save_checkpoint()
    assert learner.guard.losses == good
    learner.close()
