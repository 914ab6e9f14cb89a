"""Guard against bad learning signals: non-finite losses or parameters never reach the actors.

The learner keeps the last good state — networks, optimisers and temperatures, copied in memory
right before params are published, as often as that costs at most ``keep_share`` (0.5%) of the
learner's time: the copy of a Mint MT10 state takes 8-10 ms on this 2-core CPU (at every
publish it was 0.8-0.9 ms of every update), so there it is kept about every 2 s, and a rollback
discards at most that much work. Each update's losses are
folded into a flag on the state's device (:meth:`UpdateGuard.observe`: no host synchronisation,
so a GPU learner can queue updates ahead); :meth:`UpdateGuard.settle` reads that flag, the
newest losses and whether the actor's parameters and temperatures are finite in one transfer.
The learner settles before anything leaves it (every params publish, every checkpoint): a bad
window is rolled back to the last good state, and the updates it discards are counted in
``mintrl_learner_updates_skipped_total``. The update counter stays monotonic, so params versions
never repeat.

A NaN in a parameter cannot heal: Adam carries it into the parameter, so the actor's parameters
at the settle plus every update's losses in between cover what is published. Not all of the
state shows there: an infinite second moment (a gradient beyond ~1e19) turns its parameter's
steps into zeros, a weight frozen for good while every loss stays finite, and the critics are
never published. So whenever the state is about to be *kept* (the copy is due) or *saved* (a
checkpoint), the settle checks every floating tensor of it — all networks, target critics and
the optimisers' moments included (:func:`state_finite`; ``bench loop``'s ``check_whole_ms``:
about a sixth of the copy it precedes, 7.7 against 49 ms for Mint MT10 in one run on a slow
day of this CPU) — and a good state or a checkpoint is always wholly finite.
Tensors are tested by their sums (one vectorised reduction per tensor; ``isfinite`` per
element writes a bool tensor per parameter, 15-19x slower on the CPU: 1.7-2.0 ms of every Mint
MT10 update, against 0.1): a sum is non-finite when an element is, and overflows float32 only
for values of magnitude ~1e32, which have diverged anyway.
"""

from __future__ import annotations

import copy
import logging
import math
import time

import torch

from mintrl.sac.learning import LOSS_NAMES, SACState

log = logging.getLogger("mintrl.learner.guard")


def _finite(tensors: list[torch.Tensor]) -> torch.Tensor:
    """A 0-d bool tensor: are all ``tensors`` finite (one sum each; see the module docstring)."""
    return torch.stack([t.sum() for t in tensors]).isfinite().all()


OPTIMISERS = ("actor_opt", "critic_opt", "alpha_opt")  # the SACState fields holding them


def _moments(opt: torch.optim.Optimizer) -> list[torch.Tensor]:
    return [v for s in opt.state.values() for v in s.values()
            if torch.is_tensor(v) and v.is_floating_point()]


def params_finite(state: SACState) -> torch.Tensor:
    """A 0-d bool tensor on the state's device: are the actor's parameters and the log
    temperatures all finite (the published part of the state)."""
    params = [p.detach() for p in state.nets.actor.parameters()]
    params.append(state.nets.log_alpha.detach())
    return _finite(params)


def _net_tensors(state: SACState) -> list[torch.Tensor]:
    return [t for t in state.nets.state_dict().values() if t.is_floating_point()]


def state_finite(state: SACState) -> torch.Tensor:
    """A 0-d bool tensor on the state's device: is every floating tensor of ``state`` finite
    (networks with their target critics and temperatures, the optimisers' moments and step
    counts): what a kept good state or a checkpoint holds."""
    tensors = _net_tensors(state)
    for name in OPTIMISERS:
        tensors += _moments(getattr(state, name))
    return _finite(tensors)


KEEP_SHARE = 0.005


class UpdateGuard:
    def __init__(self, keep_share: float = KEEP_SHARE) -> None:
        self.keep_share = keep_share
        self._kept_at = -math.inf
        self._keep_cost = 0.0  # seconds the last copy took
        self._good: dict[str, object] | None = None
        self.rollbacks = 0
        self.since_good = 0  # updates since the last good state was kept
        self.pending = 0  # updates observed since the last settle
        self._finite: torch.Tensor | None = None  # device bool: every observed loss finite
        self._last: torch.Tensor | None = None  # the newest update's losses (device)
        self.losses: dict[str, float] = {}  # the newest losses as of the last good settle

    def due(self) -> bool:
        """Whether keeping a copy now stays within ``keep_share`` of the time: the time since
        the last copy is at least that copy's cost / ``keep_share``."""
        return (time.monotonic() - self._kept_at) * self.keep_share >= self._keep_cost

    def start(self, state: SACState) -> None:
        """Keep the state a run starts from (fresh or restored) as the first good one. A
        checkpoint written before the whole state was checked may hold non-finite optimiser
        moments: those optimisers start their moments anew (logged); non-finite network tensors
        are an error (nothing good to roll back to: resume from an earlier checkpoint)."""
        if not bool(state_finite(state)):
            if not bool(_finite(_net_tensors(state))):
                raise RuntimeError("the state to start from has non-finite network tensors; "
                                   "resume from an earlier checkpoint")
            for name in OPTIMISERS:
                opt = getattr(state, name)
                moments = _moments(opt)
                if moments and not bool(_finite(moments)):
                    log.warning("%s: non-finite moments in the state to start from; they start "
                                "anew", name)
                    opt.state.clear()
        self.remember(state)

    def remember(self, state: SACState) -> None:
        """Keep ``state`` as the last good one (a deep copy, on the state's device). Only a
        state that passed ``settle(state, whole=True)`` (or a fresh or restored one)."""
        now = time.monotonic()
        self._good = copy.deepcopy(state.state_dict())
        self._kept_at = time.monotonic()
        self._keep_cost = self._kept_at - now
        self.since_good = 0

    def observe(self, losses: torch.Tensor) -> None:
        """Note one update's losses (``LOSS_NAMES`` in order) without reading them."""
        finite = losses.isfinite().all()
        self._finite = finite if self._finite is None else self._finite & finite
        self._last = losses
        self.pending += 1
        self.since_good += 1

    def settle(self, state: SACState, whole: bool = False) -> bool:
        """Whether the updates since the last settle were all good and the published part of
        ``state`` is finite (``whole``: all of ``state``, :func:`state_finite`): one host read.
        On True, :attr:`losses` holds the newest losses."""
        if self.pending == 0 and not whole:
            return True
        device = state.nets.log_alpha.device
        yes = torch.ones((), dtype=torch.bool, device=device)
        # the newest losses only of updates not yet settled (after a rollback: none)
        last = self._last if self.pending and self._last is not None \
            else torch.empty(0, device=device)
        flags = torch.stack([yes if self._finite is None else self._finite, params_finite(state),
                             state_finite(state) if whole else yes])
        *values, losses_ok, params_ok, state_ok = torch.cat([last, flags.to(last.dtype)]).tolist()
        pending, self.pending, self._finite = self.pending, 0, None
        newest = dict(zip(LOSS_NAMES, values, strict=True)) if values else {}
        if losses_ok and params_ok and state_ok:
            self.losses = newest or self.losses
            return True
        what = ("losses" if not losses_ok else "actor parameters" if not params_ok
                else "state (critics, target critics or optimiser moments)")
        log.warning("non-finite %s within the last %d updates, %d since the last good state "
                    "(newest losses %s)", what, pending, self.since_good, newest)
        return False

    def rollback(self, state: SACState) -> int:
        """Back to the last good state; the update count keeps counting. Returns how many
        updates were discarded."""
        if self._good is None:
            raise RuntimeError("no good state to roll back to")
        updates, discarded = state.updates, self.since_good
        state.load_state_dict(copy.deepcopy(self._good))
        state.updates = updates
        self.rollbacks += 1
        self.since_good = self.pending = 0
        self._finite = None  # what was observed since is gone with it
        return discarded
