"""Learner benchmark: updates/s of the full SAC update, its FLOPs, and how close it runs to the
machine's GEMM rate.

Measures, in one process, interleaved round by round (so machine load hits every contender
alike), for each ``--suite``:

- ``updates_per_s`` of :func:`mintrl.sac.learning.update` (critics, actor, temperatures, targets)
  on task-grouped batches sampled from a filled :class:`~mintrl.replay.TaskReplay`;
- ``reference_updates_per_s`` of the plain eager implementation (:mod:`bench.reference`) on the
  same batches, and ``speedup`` (fast / reference);
- with ``--per-sample-reference``, ``per_sample_updates_per_s`` of the plainest variant of that
  reference (per-task matrices gathered per sample, :class:`bench.reference.PerSampleOps`) and
  ``speedup_vs_per_sample``;
- ``flops_per_update``: matmul FLOPs of one update, counted from the shapes of every matrix
  product it issues, forward and backward (:mod:`bench.flops`). The fast update folds an
  affine kind's per-task maps into the shared layer after them where that saves products
  (``W (M y + beta)`` as ``(W M) y + ...``, :func:`mintrl.nn.functional._folded_linear`; at
  the paper's sizes the output layers, and every map of the actor loss's detached critics), so
  for Mint it issues fewer FLOPs than the reference: ``reference_flops_per_update`` is the
  reference's, recorded the same way, and ``flops_closed_form`` the closed form of the unfolded update (mint,
  concat; it equals the reference's);
- ``gemm_flops_per_s``: the dense GEMM rate of exactly the products the timed update runs as
  GEMM kernels (``gemm_calls_per_update`` of them, seen by the profiler: compiled on a CPU,
  inductor computes outer products and batched products of one row or column inside its
  generated kernels, ``flops_outside_gemms_per_update``; eager, every one of the
  ``products_per_update``) on this machine, with operands cycling through memory larger than
  the L2 cache as in the update (``gemm_flops_per_s_hot``: the same products on
  cache-resident operands), and ``utilisation`` = the update's rate over that mix's (the
  matmul FLOP/s it achieves over the GEMM rate of its products; ``reference_utilisation`` and
  ``eager_utilisation``: the same for those, against the mix of every product);
- ``speedup_bound_products_only``: the speedup the fast update would reach if everything but
  its matrix products (at ``gemm_flops_per_s``) cost nothing: how far its FLOPs alone let it go;
- ``sample_ms``: drawing one batch from replay; ``compile_s`` when the update is compiled
  (``--compile``, by default as the learner decides), and then also ``eager_updates_per_s`` of
  the same update not compiled and ``speedup_vs_eager``.

``--matmul-precision medium`` runs the fast update and the GEMM rate with bf16 products (AMX) and
fp32 accumulation; the reference stays exact fp32, so ``speedup`` then includes the precision.

With several suites (``--suite MT10,MT50``) it adds ``cost_ratio`` (update time of each suite over
the first's). ``--profile`` adds the top operators of a few updates by self CPU time, and
``profile_parts``: all of that time in parts (matrix products, generated kernels, the compiled
graphs' Python glue, Adam, Polyak, guards, copies, the rest) as ms per update and share.
``--profile-kernels`` compiles with inductor's kernel profile on, so that the generated
kernels are timed one by one instead of inside their graph's call (the config changes the
compiled code: its figures are for where the time goes, not for the update's speed).
``heap_kept``: the process keeps freed memory in its C heap, as the learner does
(:func:`mintrl.heap.keep_freed`; ``--heap default`` leaves glibc's defaults, for comparison).

    mintrl bench learner --suite MT10 --method mint --seconds 30 --json
    mintrl bench learner --suite MT10 --method concat --hidden 400 --depth 3 --json
    mintrl bench learner --suite MT10,MT50 --method mint --json
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from typing import Any

import numpy as np
import torch

from bench import flops, reference
from bench.common import SUITES, at_least, interleave, median_ratio, methods, suite_list
from mintrl import heap
from mintrl.replay import ReplaySpec, TaskReplay
from mintrl.sac import compiled
from mintrl.sac.config import (
    COMPILE_MODES,
    MATMUL_PRECISIONS,
    PRESETS,
    TORCH_COMPILE_MODES,
    SACConfig,
)
from mintrl.sac.learning import Batch, SACState, init_state, matmul_precision, update, update_on_device
from mintrl.sac.presets import Domain, preset

OBS_DIM, ACT_DIM = 39, 4
SUITE_TASKS = {"MT10": 10, "MT50": 50}
NUM_BATCHES = 4


def add_network_arguments(p: argparse.ArgumentParser, suite_help: str = "MT10 or MT50",
                          several: bool = False) -> None:
    """The options that size the learner's networks and batch (shared by ``bench loop``);
    ``several``: ``--suite`` takes a comma list."""
    p.add_argument("--suite", default="MT10", help=suite_help,
                   **({"type": suite_list} if several else {"type": str.upper, "choices": SUITES}))
    p.add_argument("--method", default="mint", choices=methods())
    p.add_argument("--preset", default="paper", choices=PRESETS)
    p.add_argument("--hidden", type=at_least(int, 0), default=0, help="width (0: the preset's)")
    p.add_argument("--depth", type=at_least(int, 0), default=0, help="hidden layers (0: the preset's)")
    p.add_argument("--batch-per-task", type=at_least(int, 1), default=128)


def add_compile_mode_argument(p: argparse.ArgumentParser) -> None:
    p.add_argument("--compile-mode", default="default", choices=TORCH_COMPILE_MODES,
                   help="torch.compile's mode when compiled, as the learner's --compile-mode")


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_network_arguments(p, "MT10, MT50, or a comma list (MT10,MT50)", several=True)
    p.add_argument("--seconds", type=at_least(float, 0, above=True), default=20.0,
                   help="measuring time (all contenders)")
    p.add_argument("--threads", type=at_least(int, 0), default=0,
                   help="torch threads (0: torch's default)")
    p.add_argument("--device", default="auto", choices=("auto", "cpu", "cuda"))
    p.add_argument("--compile", default="auto", choices=COMPILE_MODES,
                   help="as the learner's --compile (auto: what the learner would do)")
    add_compile_mode_argument(p)
    p.add_argument("--matmul-precision", default="highest", choices=MATMUL_PRECISIONS,
                   help="of the fast update and the GEMM rate (the reference stays exact)")
    p.add_argument("--no-reference", action="store_true", help="skip the eager reference")
    p.add_argument("--per-sample-reference", action="store_true",
                   help="also time the reference with per-task matrices gathered per sample")
    p.add_argument("--profile", action="store_true", help="add a torch.profiler summary")
    p.add_argument("--profile-kernels", action="store_true",
                   help="with --profile: time inductor's generated kernels one by one")
    p.add_argument("--heap", default="keep", choices=("keep", "default"),
                   help="keep freed memory in the C heap, as the learner does "
                        "(mintrl.heap.keep_freed), or glibc's defaults")


def sac_config(args: argparse.Namespace, suite: str) -> SACConfig:
    domain = Domain(name=suite, num_tasks=SUITE_TASKS[suite])
    base = SACConfig(batch_per_task=args.batch_per_task, compile=args.compile,
                     compile_mode=args.compile_mode,
                     matmul_precision=args.matmul_precision)
    cfg = preset(args.method, domain, args.preset, base)
    over = {k: v for k, v in (("hidden", args.hidden), ("depth", args.depth)) if v}
    return dataclasses.replace(cfg, **over)


def filled_replay(num_tasks: int, capacity: int = 4096, seed: int = 0) -> TaskReplay:
    rb = TaskReplay(ReplaySpec(num_tasks=num_tasks, capacity=capacity, obs_dim=OBS_DIM,
                               act_dim=ACT_DIM), seed=seed)
    rng = np.random.default_rng(seed)
    for k in range(num_tasks):
        rb.insert(k, {"obs": rng.standard_normal((capacity, OBS_DIM), dtype=np.float32),
                      "action": rng.uniform(-1, 1, (capacity, ACT_DIM)).astype(np.float32),
                      "reward": rng.standard_normal(capacity, dtype=np.float32),
                      "next_obs": rng.standard_normal((capacity, OBS_DIM), dtype=np.float32),
                      "terminated": rng.random(capacity) < 0.01})
    return rb


@dataclasses.dataclass
class Contender:
    """One suite's fast state, reference state, batches and GEMM mix."""

    suite: str
    cfg: SACConfig
    state: SACState
    ref: reference.RefState | None
    per_sample: reference.RefState | None
    eager: SACState | None  # the same update not compiled, when ``state`` is
    batches: list[Batch]
    replay: TaskReplay
    shapes: list[flops.Shape]  # every product of the update, as eager autograd issues them
    issued: list[flops.Shape]  # those the timed update runs as GEMM kernels (compiled: fewer)
    ref_flops: int  # the reference's recorded matmul FLOPs (0: no reference)
    gemm: Any  # the GEMM mix of ``issued``
    gemm_hot: Any
    gemm_all: Any  # the mix of ``shapes`` (eager update, reference), when it differs
    device: torch.device
    compile_s: float = 0.0
    cudagraph_skips: int = 0  # graphs compiled without CUDA graphs for this contender
    i: int = 0

    def next_batch(self) -> Batch:
        self.i = (self.i + 1) % len(self.batches)
        return self.batches[self.i]

    def sync(self) -> None:
        if self.device.type == "cuda":
            torch.cuda.synchronize()


def build(args: argparse.Namespace, suite: str, device: torch.device) -> Contender:
    cfg = sac_config(args, suite)
    k = SUITE_TASKS[suite]
    state = init_state(cfg, obs_dim=OBS_DIM, act_dim=ACT_DIM, num_tasks=k, device=device)
    rb = filled_replay(k)
    batches = [Batch.from_replay(rb.sample(cfg.batch_per_task), device=device)
               for _ in range(NUM_BATCHES)]
    t0, skips = time.perf_counter(), compiled.cudagraph_skips()
    update(state, batches[0])  # compiles, when compiling
    compile_s = time.perf_counter() - t0 if state.phases and state.phases.compiled else 0.0
    skips = compiled.cudagraph_skips() - skips
    eager_cfg = dataclasses.replace(cfg, compile="off")
    probe = init_state(eager_cfg, obs_dim=OBS_DIM, act_dim=ACT_DIM, num_tasks=k, device=device)
    shapes = flops.record_gemms(lambda: update(probe, batches[0]))
    issued = (flops.record_issued(lambda: update_on_device(state, batches[0]))
              if state.phases and state.phases.compiled else shapes)
    ref = None if args.no_reference else reference.from_state(state)
    ref_flops = 0 if ref is None else flops.flops(flops.record_gemms(
        lambda: reference.update(reference.from_state(probe), batches[0])))
    per_sample = (reference.from_state(state, per_sample=True) if args.per_sample_reference
                  else None)
    gemm, _ = flops.gemm_mix(issued, device, cold=True)
    hot, _ = flops.gemm_mix(issued, device, cold=False)
    gemm_all = None if issued is shapes else flops.gemm_mix(shapes, device, cold=True)[0]
    eager = probe if state.phases and state.phases.compiled else None
    return Contender(suite, cfg, state, ref, per_sample, eager, batches, rb, shapes, issued,
                     ref_flops, gemm, hot, gemm_all, device, compile_s, skips)


def _fns(c: Contender, per_round: int) -> dict[str, Any]:
    def timed(step: Any, precision: str = "highest") -> Any:
        def fn() -> int:
            with matmul_precision(precision):
                for _ in range(per_round):
                    step()
            c.sync()
            return per_round
        return fn

    mp = c.cfg.matmul_precision  # the update sets its own; the GEMM mix runs under the same
    # the learner's own call: no host read of the losses (the round syncs once at its end)
    fns = {f"{c.suite}/fast": timed(lambda: update_on_device(c.state, c.next_batch())),
           f"{c.suite}/gemm": timed(c.gemm, mp), f"{c.suite}/gemm_hot": timed(c.gemm_hot, mp)}
    if c.gemm_all is not None:
        fns[f"{c.suite}/gemm_all"] = timed(c.gemm_all, mp)
    for name, ref in (("reference", c.ref), ("per_sample", c.per_sample)):
        if ref is not None:
            fns[f"{c.suite}/{name}"] = timed(lambda ref=ref: reference.update(ref, c.next_batch()))
    if c.eager is not None:
        eager = c.eager
        fns[f"{c.suite}/eager"] = timed(lambda: update_on_device(eager, c.next_batch()))
    return fns


def _sample_ms(c: Contender, n: int = 20) -> float:
    t0 = time.perf_counter()
    for _ in range(n):
        Batch.from_replay(c.replay.sample(c.cfg.batch_per_task), device=c.device)
    return (time.perf_counter() - t0) / n * 1e3


def _result(c: Contender, rates: dict[str, dict[str, Any]]) -> dict[str, Any]:
    r_fast, r_gemm = rates[f"{c.suite}/fast"], rates[f"{c.suite}/gemm"]
    fast, gemm_per_s = r_fast["units_per_s"], r_gemm["units_per_s"]
    all_per_s = rates[f"{c.suite}/gemm_all"]["units_per_s"] if c.gemm_all is not None else gemm_per_s
    f, f_issued = flops.flops(c.shapes), flops.flops(c.issued)
    out: dict[str, Any] = {
        "suite": c.suite, "method": c.cfg.method, "hidden": c.cfg.hidden, "depth": c.cfg.depth,
        "matmul_precision": c.cfg.matmul_precision,
        "tasks": SUITE_TASKS[c.suite], "batch_per_task": c.cfg.batch_per_task,
        "updates_per_s": fast, "update_ms": 1e3 / fast,
        "updates_per_s_median_round": r_fast["median_per_s"],
        "updates_per_s_best_round": r_fast["best_per_s"],
        "flops_per_update": f, "gemm_flops_per_s": f_issued * gemm_per_s,
        "gemm_flops_per_s_best_round": f_issued * r_gemm["best_per_s"],
        "gemm_flops_per_s_hot": f_issued * rates[f"{c.suite}/gemm_hot"]["units_per_s"],
        "achieved_flops_per_s": f * fast, "utilisation": fast / gemm_per_s,
        "utilisation_median_round": median_ratio(r_fast["rounds_per_s"], r_gemm["rounds_per_s"]),
        "utilisation_best_rounds": r_fast["best_per_s"] / r_gemm["best_per_s"],
        "gemm_ms_per_update": 1e3 / gemm_per_s, "gemm_calls_per_update": len(c.issued),
        "products_per_update": len(c.shapes), "flops_outside_gemms_per_update": f - f_issued,
        "rounds": r_fast["rounds"], "sample_ms": _sample_ms(c),
        "compiled": bool(c.state.phases and c.state.phases.compiled), "compile_s": c.compile_s,
        "compile_mode": c.cfg.compile_mode,
    }
    if c.state.phases and c.state.phases.cudagraphs:
        out["cudagraph_skips"] = c.cudagraph_skips
    if c.cfg.method in ("mint", "concat"):
        out["flops_closed_form"] = flops.mlp_update_flops(
            c.cfg.method, OBS_DIM, ACT_DIM, c.cfg.hidden, c.cfg.depth,
            SUITE_TASKS[c.suite] * c.cfg.batch_per_task)
    if c.ref is not None:
        r_ref = rates[f"{c.suite}/reference"]
        ref = r_ref["units_per_s"]
        out.update(reference_updates_per_s=ref, reference_update_ms=1e3 / ref,
                   speedup=fast / ref,
                   speedup_median_round=median_ratio(r_fast["rounds_per_s"], r_ref["rounds_per_s"]),
                   speedup_best_rounds=r_fast["best_per_s"] / r_ref["best_per_s"],
                   reference_flops_per_update=c.ref_flops,
                   reference_utilisation=c.ref_flops * ref / (f * all_per_s),
                   speedup_bound_products_only=gemm_per_s / ref)
    if c.per_sample is not None:
        r_ps = rates[f"{c.suite}/per_sample"]
        out.update(per_sample_updates_per_s=r_ps["units_per_s"],
                   per_sample_update_ms=1e3 / r_ps["units_per_s"],
                   speedup_vs_per_sample=fast / r_ps["units_per_s"],
                   speedup_vs_per_sample_median_round=median_ratio(r_fast["rounds_per_s"],
                                                                   r_ps["rounds_per_s"]))
    if c.eager is not None:
        r_e = rates[f"{c.suite}/eager"]
        out.update(eager_updates_per_s=r_e["units_per_s"], eager_update_ms=1e3 / r_e["units_per_s"],
                   speedup_vs_eager=fast / r_e["units_per_s"],
                   speedup_vs_eager_median_round=median_ratio(r_fast["rounds_per_s"],
                                                              r_e["rounds_per_s"]),
                   eager_utilisation=r_e["units_per_s"] / all_per_s)
    if c.state.phases and c.state.phases.errors():
        out["compile_errors"] = c.state.phases.errors()
    return out


PROFILE_PARTS = (  # (part, does an operator's name belong to it)
    ("matrix products", lambda k: k in ("aten::bmm", "aten::mm", "aten::addmm", "aten::baddbmm")),
    ("generated kernels", lambda k: k.startswith("graph_")),
    ("compiled graphs' calls", lambda k: k.startswith("## Call CompiledFxGraph")),
    ("adam", lambda k: "adam" in k),
    ("polyak average", lambda k: "lerp" in k),
    ("guards", lambda k: k == "TorchDynamo Cache Lookup"),
    ("copies and adds", lambda k: k in ("aten::copy_", "aten::add_", "aten::_to_copy")),
)


def profile(c: Contender, updates: int = 5, top: int = 12
            ) -> tuple[list[dict[str, Any]], dict[str, dict[str, float]]]:
    """Top operators of ``updates`` fast updates by self CPU time (ms per update, share), and
    all of it in :data:`PROFILE_PARTS` (with kernel profiling off, the generated kernels' time
    is their graph's call's)."""
    from torch.profiler import ProfilerActivity
    from torch.profiler import profile as torch_profile

    with torch_profile(activities=[ProfilerActivity.CPU]) as prof:
        for _ in range(updates):
            update(c.state, c.next_batch())
    events = sorted(prof.key_averages(), key=lambda e: e.self_cpu_time_total, reverse=True)
    total = sum(e.self_cpu_time_total for e in events) or 1.0
    parts = dict.fromkeys([name for name, _ in PROFILE_PARTS] + ["the rest"], 0.0)
    for e in events:
        part = next((name for name, has in PROFILE_PARTS if has(e.key)), "the rest")
        parts[part] += e.self_cpu_time_total
    return ([{"op": e.key, "ms_per_update": e.self_cpu_time_total / 1e3 / updates,
              "share": e.self_cpu_time_total / total, "calls_per_update": e.count / updates}
             for e in events[:top]],
            {k: {"ms_per_update": v / 1e3 / updates, "share": v / total} for k, v in parts.items()})


def run(args: argparse.Namespace) -> dict[str, Any]:
    if not args.profile_kernels:
        return _run(args)
    import torch._inductor.config as inductor_config

    with inductor_config.patch({"cpp.enable_kernel_profile": True}):  # read when compiling
        return _run(args)


def _run(args: argparse.Namespace) -> dict[str, Any]:
    if args.threads:
        torch.set_num_threads(args.threads)
    heap_kept = args.heap == "keep" and heap.keep_freed()
    dev = args.device
    device = torch.device("cuda" if dev == "auto" and torch.cuda.is_available()
                          else "cpu" if dev == "auto" else dev)
    suites = args.suite  # checked: a list of SUITES
    contenders = [build(args, s, device) for s in suites]
    fns: dict[str, Any] = {}
    for c in contenders:
        per_round = 2 if SUITE_TASKS[c.suite] <= 10 else 1
        # on a GPU an update takes ~1 ms: longer rounds, so the round's one sync does not count
        fns.update(_fns(c, per_round=per_round * (20 if device.type == "cuda" else 1)))
    rates = interleave(fns, args.seconds)
    results = [_result(c, rates) for c in contenders]
    out: dict[str, Any] = {**results[0], "device": str(device), "threads": torch.get_num_threads(),
                           "heap_kept": heap_kept}
    if len(results) > 1:
        base = results[0]["update_ms"]
        out["suites"] = {r["suite"]: r for r in results}
        out["cost_ratio"] = {r["suite"]: r["update_ms"] / base for r in results[1:]}
        first = rates[f"{suites[0]}/fast"]["rounds_per_s"]
        out["cost_ratio_median_round"] = {
            s: median_ratio(first, rates[f"{s}/fast"]["rounds_per_s"]) for s in suites[1:]}
    if args.profile:
        out["profile"], out["profile_parts"] = profile(contenders[0])
    return out
