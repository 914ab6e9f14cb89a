"""Matmul FLOPs of a computation, counted from the shapes of its matrix products, and the
machine's dense GEMM rate on exactly those shapes.

:func:`record_gemms` runs a function (one SAC update, backward passes included) under a torch
dispatch mode that sees every ``mm``/``addmm``/``bmm``/``baddbmm`` autograd issues, and keeps
their shapes. FLOPs are ``2 * batch * m * k * n`` per product (bias adds, element-wise work and
the optimiser are not counted: they are what utilisation charges against the update).
:func:`gemm_mix` builds a function that issues the same products on fresh contiguous operands,
so timing it gives the GEMM rate this machine reaches on the update's own shapes.

:func:`mlp_update_flops` is the closed form for networks that are chains of dense layers (Mint,
concat): a cross-check of the recorder (``tests/test_bench.py``).
"""

from __future__ import annotations

import collections
from collections.abc import Callable
from typing import Any

import torch
from torch.utils._python_dispatch import TorchDispatchMode

Shape = tuple[int, int, int, int]  # batch, m, k, n
_GEMMS = {"mm": 0, "addmm": 1, "bmm": 0, "baddbmm": 1}  # name -> index of the first matrix


class _Recorder(TorchDispatchMode):
    def __init__(self) -> None:
        super().__init__()
        self.shapes: list[Shape] = []

    def __torch_dispatch__(self, func: Any, types: Any, args: tuple = (),
                           kwargs: dict | None = None) -> Any:
        name = func.overloadpacket.__name__
        first = _GEMMS.get(name)
        if first is not None:
            a, b = args[first], args[first + 1]
            batch = a.shape[0] if a.ndim == 3 else 1
            self.shapes.append((batch, a.shape[-2], a.shape[-1], b.shape[-1]))
        return func(*args, **(kwargs or {}))


def record_gemms(fn: Callable[[], Any]) -> list[Shape]:
    """The matrix products ``fn()`` issues (forward and backward), in order."""
    rec = _Recorder()
    with rec:
        fn()
    return rec.shapes


def record_issued(fn: Callable[[], Any]) -> list[Shape]:
    """The matrix products ``fn()`` runs as GEMM kernels, seen from the profiler (each
    ``aten::mm``/``addmm``/``bmm``/``baddbmm`` call not inside another). For a compiled
    function these are fewer than :func:`record_gemms` sees in its eager form: on a CPU
    inductor computes products with an inner dimension of 1 (outer products) and batched ones
    with one row or column element-wise, inside its generated kernels (Mint MT10 paper size:
    16 of 86 products, 0.23% of the FLOPs, 5-8% of the products' time at the GEMM rate)."""
    from torch.profiler import ProfilerActivity, profile

    with profile(activities=[ProfilerActivity.CPU], record_shapes=True) as prof:
        fn()
    names = {f"aten::{n}": first for n, first in _GEMMS.items()}
    shapes: list[Shape] = []
    for ev in prof.events():
        first = names.get(ev.name)
        parent = ev.cpu_parent
        if first is None or (parent is not None and parent.name in names):
            continue
        a, b = ev.input_shapes[first], ev.input_shapes[first + 1]
        shapes.append((a[0] if len(a) == 3 else 1, a[-2], a[-1], b[-1]))
    return shapes


def flops(shapes: list[Shape]) -> int:
    return sum(2 * b * m * k * n for b, m, k, n in shapes)


COLD_BYTES = 16 << 20  # operands of one shape cycle through at least this much memory


def gemm_mix(shapes: list[Shape], device: torch.device | str = "cpu", cold: bool = True
             ) -> tuple[Callable[[], int], int]:
    """A function issuing one dense product per recorded shape (returns 1), and the mix's FLOPs.

    Operands are contiguous and random. ``cold``: each distinct shape cycles through enough
    operand copies (``COLD_BYTES``, several times a core's L2 cache) that, as in the update,
    where every product reads activations written long before, operands are not cache-resident;
    otherwise one copy per shape is reused (the kernels' best case, cache-hot)."""
    counts = collections.Counter(shapes)
    ops: list[tuple[list[tuple[torch.Tensor, ...]], int]] = []
    for (b, m, k, n), count in counts.items():
        lead = (b,) if b > 1 else ()
        size = 4 * b * (m * k + k * n + m * n)
        copies = min(count, max(1, -(-COLD_BYTES // size))) if cold else 1
        bufs = [(torch.randn(*lead, m, k, device=device), torch.randn(*lead, k, n, device=device),
                 torch.empty(*lead, m, n, device=device)) for _ in range(copies)]
        ops.append((bufs, count))

    def run() -> int:
        out = None
        for bufs, count in ops:
            f = torch.bmm if bufs[0][0].ndim == 3 else torch.mm
            for i in range(count):
                x, y, out = bufs[i % len(bufs)]
                f(x, y, out=out)
        if out is not None and out.is_cuda:
            torch.cuda.synchronize()
        return 1

    return run, flops(shapes)


def _chain(dims: list[int], rows: int, transforms: list[int]) -> tuple[int, int]:
    """FLOPs of one forward pass of a layer chain and of its first product.

    ``dims``: widths in -> hidden... -> out; ``transforms``: widths of the per-task square maps
    (Mint) applied before each shared layer (empty for plain MLPs)."""
    gemms = []
    for i in range(len(dims) - 1):
        if transforms:
            gemms.append(transforms[i] * transforms[i])
        gemms.append(dims[i] * dims[i + 1])
    return 2 * rows * sum(gemms), 2 * rows * gemms[0]


def mlp_update_flops(kind: str, obs_dim: int, act_dim: int, hidden: int, depth: int,
                     rows: int) -> int:
    """Closed-form matmul FLOPs of one SAC update for ``mint`` or ``concat`` networks.

    Per network: forward F; backward weight gradients F; input gradients F minus the first
    product when the input needs no gradient. Actor: two forwards (next_obs, obs), one backward.
    Twin critics: target forward, forward + full backward (critic loss), forward + input-only
    backward (actor loss, down to the action input)."""
    if kind not in ("mint", "concat"):
        raise ValueError(f"closed form only for mint and concat, not {kind!r}")

    def net(in_dim: int, out_dim: int) -> tuple[int, int]:
        dims = [in_dim] + [hidden] * depth + [out_dim]
        maps = [in_dim] + [hidden] * depth if kind == "mint" else []
        return _chain(dims, rows, maps)

    fa, fa0 = net(obs_dim, 2 * act_dim)
    fc, fc0 = net(obs_dim + act_dim, 1)
    actor = 2 * fa + fa + (fa - fa0)
    critics = 2 * (fc + (fc + fc + fc - fc0) + (fc + fc))
    return actor + critics
