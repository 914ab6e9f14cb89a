"""Twin critics as one stacked computation (the learner's fast path for ``q1`` and ``q2``).

SAC's two critics have the same kind and shape, so :class:`TwinCritic` holds their parameters
stacked on a leading axis of 2 and evaluates both with one batched matrix product per layer
instead of two. The math is still :mod:`mintrl.nn.functional`'s, run with :class:`TwinOps`:

- activations are ``(2U, B, d)``: critic 0's U task groups, then critic 1's;
- per-task tensors (Mint ``M``/``beta``, task biases, rotations, ...) are ``(2K, ...)`` (a view of
  the stored ``(2, K, ...)``), so ``task_affine`` is the usual ``bmm`` over ``2U`` groups;
- shared weights are ``(2, out, in)``: ``linear`` is one ``baddbmm`` over the twin axis.

``SACNetworks`` keeps ``q1``/``q2`` (and their targets) as ordinary :class:`TaskNet` modules whose
parameters are views of these stacked tensors: one storage, two ways to read it.
"""

from __future__ import annotations

from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from mintrl.nn import functional
from mintrl.nn.base import TaskNet


class _SavedOutputReLU(torch.autograd.Function):
    """``relu`` whose backward keeps a float tensor, not a bool mask.

    Used only while ``torch.compile`` traces. With ``torch.relu`` there, AOTAutograd's partitioner
    saves the bool mask ``y <= 0`` for the backward pass (a quarter of the bytes), and inductor's
    CPU code writes bool tensors very slowly: the fused bias + ReLU kernel took 2.6 ms a call
    against 28-35 us for the same kernel without the mask, 7.8 ms of every Mint MT10 update
    (BENCHMARKS.md). The gradient is
    ``grad * sign(y)``: ``grad`` where ``y > 0``, 0 where ``y == 0``, as ``threshold_backward``
    gives for every finite ``grad``, and the partitioner keeps ``y`` or ``sign(y)``, both
    float. (A ``where(y > 0, ...)`` backward is moved into the forward graph and saved as a bool
    mask again.) Since the phases compile as one joint graph each (``torch.func``, no
    partitioner: :mod:`mintrl.sac.compiled`), ``torch.relu`` measured the same; this one stays,
    tested and no slower."""

    @staticmethod
    def forward(x: torch.Tensor) -> torch.Tensor:
        return x.clamp_min(0.0)

    @staticmethod
    def setup_context(ctx: Any, inputs: tuple[torch.Tensor], output: torch.Tensor) -> None:
        ctx.save_for_backward(output)

    @staticmethod
    def backward(ctx: Any, grad: torch.Tensor) -> torch.Tensor:
        (out,) = ctx.saved_tensors
        return grad * out.sign()


class TorchOps:
    """The torch primitives of :mod:`mintrl.nn.functional`, tuned for the learner.

    Biases are added in place to the product (``bmm`` then ``add_``) rather than through
    ``baddbmm``: on CPU a product with ``beta=1`` runs about 10% slower than one writing fresh
    output, and the in-place add touches memory the product has just left in cache. ``relu``
    is torch's in eager mode and :class:`_SavedOutputReLU` under ``torch.compile``. An affine
    kind's per-task map is folded into the shared layer after it wherever that issues fewer
    products (:meth:`fold_pays`, :func:`mintrl.nn.functional._folded_linear`)."""

    fold_maps = True  # False: every map applied as it stands (the reference's products)
    inputs_only = False  # True: the parameters are constants, only the input's gradient flows

    def fold_pays(self, rows: int, out: int) -> bool:
        """Whether folding a group's ``d x d`` map into a shared layer of ``out`` outputs saves
        products, with ``rows`` rows per group. Per group, in units of ``d x d`` multiply-adds:
        the fold costs ``out`` and spares the map's forward product, ``rows``; with parameter
        gradients the backward spares ``2 rows`` (the map's input gradient and its own) and
        costs ``2 out`` (the gradients of ``W`` and ``M`` through the fold), so it pays when
        ``rows > out``, forward only or not. With the parameters constant (``inputs_only``: the
        actor loss reads the critics detached) the backward spares ``rows`` and costs nothing:
        it pays when ``2 rows > out``. At the paper's 128 rows per task and width 160 that
        folds the output layers everywhere and every map of the critics in the actor loss.
        The rule is conservative for the map on a network's input when that input needs no
        gradient (replay data): there the fold also spares the shared layer's input-gradient
        product, and folding ``M0`` would save about 0.6% more of a Mint MT10 update; the ops
        do not know which inputs need gradients, so that fold is not taken."""
        return self.fold_maps and rows * (2 if self.inputs_only else 1) > out

    def linear(self, x: torch.Tensor, w: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        return F.linear(x, w, b)

    def fold(self, w: torch.Tensor, m: torch.Tensor) -> torch.Tensor:
        """A shared ``w`` (out, d) times each group's ``m`` (U, d, d): (U, out, d)."""
        return torch.matmul(w, m)

    def task_affine(self, x: torch.Tensor, m: torch.Tensor, c: torch.Tensor | None
                    ) -> torch.Tensor:
        y = torch.bmm(x, m.transpose(-1, -2))
        return y if c is None else y.add_(c.unsqueeze(1))

    def goal_bias(self, cond: torch.Tensor, g: torch.Tensor) -> torch.Tensor:
        """Each group's goal ``cond`` (U, goal_dim) times ``g`` (out, goal_dim): (U, out)."""
        return F.linear(cond, g)

    def relu(self, x: torch.Tensor) -> torch.Tensor:
        if torch.compiler.is_compiling():
            return _SavedOutputReLU.apply(x)
        return torch.relu(x)

    def tanh(self, x: torch.Tensor) -> torch.Tensor:
        return torch.tanh(x)


class TwinOps(TorchOps):
    """Two networks at once: shared weights ``(2, out, in)`` act on their half of the rows."""

    def linear(self, x: torch.Tensor, w: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        rows = x.reshape(2, -1, x.shape[-1])  # (2U, B, in) or (2U, in) -> (2, U*B, in)
        y = torch.bmm(rows, w.transpose(1, 2)).add_(b.unsqueeze(1))
        return y.reshape(*x.shape[:-1], w.shape[1])

    def goal_bias(self, cond: torch.Tensor, g: torch.Tensor) -> torch.Tensor:
        """Each critic's ``g`` (2, out, goal_dim) on its half of the groups' goals (2U, ...)."""
        y = torch.bmm(cond.reshape(2, -1, cond.shape[-1]), g.transpose(1, 2))
        return y.reshape(-1, g.shape[1])

    def fold(self, w: torch.Tensor, m: torch.Tensor) -> torch.Tensor:
        """Each critic's ``w`` (2, out, n) times its groups' ``m`` (2U, n, d): (2U, out, d), as
        one product per critic: the groups' ``M^T`` stacked (U d, n) times ``w^T`` (n, out).
        The critics' matrices are stored input-major, so both operands are read as they lie
        and the result comes out as ``task_affine``'s ``bmm`` reads it (a transposed view)."""
        groups, n, d = m.shape
        mt = m.transpose(-1, -2).reshape(2, -1, n)
        return torch.bmm(mt, w.transpose(1, 2)).reshape(groups, d, -1).transpose(-1, -2)


class ConstTwinOps(TwinOps):
    """:class:`TwinOps` for critics read with constant parameters (the actor loss)."""

    inputs_only = True


TORCH_OPS = TorchOps()
TWIN_OPS = TwinOps()
CONST_TWIN_OPS = ConstTwinOps()


class TwinCritic(nn.Module):
    """Two :class:`TaskNet` critics of one spec, parameters stacked ``(2, ...)``.

    Its parameters are not written to ``state_dict``: ``SACNetworks`` saves and restores them
    through the ``q1``/``q2`` views, so checkpoints keep the per-critic layout.
    """

    def __init__(self, nets: tuple[TaskNet, TaskNet]) -> None:
        super().__init__()
        a, b = nets
        if a.spec.kind != b.spec.kind or set(a.params) != set(b.params):
            raise ValueError("twin critics must have the same kind and parameters")
        self.spec = a.spec
        self._forward = functional.FORWARD[a.spec.kind]
        self._per_task = frozenset(a.per_task_names())
        self._fixed = tuple(a._fixed)
        self._names = tuple(a.params)
        one = a.tensors()
        self._matrices = frozenset(n for n, t in one.items()
                                   if t.ndim == (3 if n in self._per_task else 2))
        for n, p in a.params.items():  # registered directly (no child module: see the docstring)
            self.register_parameter(n, nn.Parameter(self._store(n, p, b.params[n])))
        for n in self._fixed:
            self.register_buffer(n, self._store(n, getattr(a, n), getattr(b, n)),
                                 persistent=False)

    def _store(self, name: str, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        """Matrices are kept transposed (input-major), so the forward products ``x @ W^T`` read
        contiguous memory (on CPU about 10% faster than a transposed operand)."""
        t = torch.stack([a.detach(), b.detach()])
        return t.transpose(-1, -2).contiguous() if name in self._matrices else t

    def stacked(self) -> dict[str, torch.Tensor]:
        """Every tensor ``(2, ...)`` in the :class:`TaskNet` layout (matrices as transposed
        views of their storage); parameters and fixed buffers."""
        out = {}
        for n in (*self._names, *self._fixed):
            t = getattr(self, n)
            out[n] = t.transpose(-1, -2) if n in self._matrices else t
        return out

    def tensors(self, detach: bool = False) -> dict[str, torch.Tensor]:
        """The tensors in :class:`TwinOps` layout (per-task ones flattened to ``(2K, ...)``)."""
        out = {}
        for n, t in self.stacked().items():
            t = t.flatten(0, 1) if n in self._per_task else t
            out[n] = t.detach() if detach else t
        return out

    def twin_cond(self, cond: torch.Tensor | None) -> torch.Tensor | None:
        if cond is None:
            return None
        if cond.is_floating_point():  # goals: both critics see the same goals
            return torch.cat([cond, cond])
        return torch.cat([cond, cond + self.spec.num_tasks])

    def forward_grouped(self, xg: torch.Tensor, cond: torch.Tensor | None = None, *,
                        detach: bool = False) -> torch.Tensor:
        """``xg`` (U, B, in_dim) task-grouped, as :meth:`TaskNet.forward_grouped`; returns
        ``(2, U, B)`` for one-output critics, else ``(2, U, B, out_dim)``. ``detach``: no gradient
        reaches the critics' parameters (the actor loss), only the input."""
        u, b, d = xg.shape
        x2 = xg.unsqueeze(0).expand(2, u, b, d).reshape(2 * u, b, d)
        y = self._forward(self.tensors(detach), x2, self.twin_cond(cond), self.spec.depth,
                          ops=CONST_TWIN_OPS if detach else TWIN_OPS)
        y = y.reshape(2, u, b, -1)
        return y.squeeze(-1) if y.shape[-1] == 1 else y

    # checkpoints go through the q1/q2 views (see the class docstring)
    def _save_to_state_dict(self, destination: dict[str, Any], prefix: str,
                            keep_vars: bool) -> None:
        return

    def _load_from_state_dict(self, state_dict: dict[str, Any], prefix: str,
                              local_metadata: dict[str, Any], strict: bool,
                              missing_keys: list[str], unexpected_keys: list[str],
                              error_msgs: list[str]) -> None:
        return


def alias(twin: TwinCritic, nets: tuple[TaskNet, TaskNet]) -> None:
    """Point every tensor of ``nets[i]`` at ``twin``'s slice ``i`` (views: no copy).

    The views do not require gradients: the stacked parameters are the ones optimised.
    """
    stacked = twin.stacked()
    for i, net in enumerate(nets):
        for n, p in net.params.items():
            p.data = stacked[n].data[i]
            p.requires_grad_(False)
        for n in net._fixed:
            setattr(net, n, stacked[n][i])
