"""Guard against bad learning signals: non-finite losses or parameters never reach the actors.

After every update the losses (and the actor's parameters, which are what gets published) are
checked. A bad update is rolled back to the last good state — networks, optimisers and
temperatures, kept in memory every ``param_period`` updates, right before params are published —
and counted in ``mintrl_learner_updates_skipped_total``. The update counter stays monotonic, so
params versions never repeat.
"""

from __future__ import annotations

import copy
import logging
import math
from collections.abc import Mapping

import torch

from mintrl.sac.learning import SACState

log = logging.getLogger("mintrl.learner.guard")


class UpdateGuard:
    def __init__(self) -> None:
        self._good: dict[str, object] | None = None
        self.rollbacks = 0

    def remember(self, state: SACState) -> None:
        """Keep ``state`` as the last good one (a deep copy, on the state's device)."""
        self._good = copy.deepcopy(state.state_dict())

    @staticmethod
    def healthy(state: SACState, losses: Mapping[str, float]) -> bool:
        if not all(math.isfinite(v) for v in losses.values()):
            return False
        params = [p.detach() for p in state.nets.actor.parameters()]
        params.append(state.nets.log_alpha.detach())
        return bool(torch.stack([torch.isfinite(p).all() for p in params]).all())

    def rollback(self, state: SACState) -> None:
        """Back to the last good state; the update count keeps counting."""
        if self._good is None:
            raise RuntimeError("no good state to roll back to")
        updates = state.updates
        state.load_state_dict(copy.deepcopy(self._good))
        state.updates = updates
        self.rollbacks += 1
