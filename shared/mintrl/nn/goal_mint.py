"""Goal-conditioned Mint (paper eq. 5): ``a_l = M_l(g) y_l + beta_l(g)``.

Per layer two 2-layer ReLU networks map the goal ``g`` (goal_dim) to ``M_l(g)`` and ``beta_l(g)``;
forward is ``net(x, goal)`` with ``goal`` float (N, goal_dim). Rows with equal goals are grouped
and share one generated matrix; the learner's batches are goal-grouped already.
"""

from __future__ import annotations

from mintrl.nn.base import TaskNet
from mintrl.nn.generated import add_generators


class GoalMintNet(TaskNet):
    def _build(self) -> None:
        add_generators(self, self.spec.goal_dim)
        self._add_trunk()
