"""What every bench shares: the machine record, timing helpers, output.

Every result is one JSON object carrying ``bench``, ``date``, ``machine`` (CPU model, cores,
torch threads where torch is loaded), ``command`` (how to rerun it) and ``loadavg`` at start and
end (``os.getloadavg()``: the machine is shared, so a figure is only as good as its load).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import statistics
import sys
import time
from collections.abc import Callable, Sequence
from typing import Any

from mintrl.wire import MAX_CHUNK

SUITES = ("MT10", "MT50")
"""The suites the benches size their networks and replays for."""


def methods() -> tuple[str, ...]:
    """The network kinds a bench of an MT suite runs (the goal-conditioned ones have no preset)."""
    from mintrl.nn.functional import KINDS

    return tuple(k for k in KINDS if not k.startswith("goal_"))


def at_least(kind: Callable[[str], Any], lo: float, above: bool = False) -> Callable[[str], Any]:
    """An argparse ``type``: ``kind(text)``, finite and ``>= lo`` (``> lo`` with ``above``),
    or the option's usage error (exit 2) instead of a traceback deep in the bench."""
    def parse(text: str) -> Any:
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
        if not math.isfinite(value) or value < lo or (above and value == lo):
            raise argparse.ArgumentTypeError(f"{text}: must be {'>' if above else '>='} {lo}")
        return value

    return parse


def within(kind: Callable[[str], Any], lo: float, hi: float) -> Callable[[str], Any]:
    """An argparse ``type``: :func:`at_least` ``lo``, and at most ``hi``."""
    low = at_least(kind, lo)

    def parse(text: str) -> Any:
        value = low(text)
        if value > hi:
            raise argparse.ArgumentTypeError(f"{text}: must be in [{lo}, {hi}]")
        return value

    return parse


port = within(int, 1, 65535)
"""An argparse ``type``: a TCP port."""
chunk_rows = within(int, 1, MAX_CHUNK)
"""An argparse ``type``: the rows of one transitions message."""


def int_list(text: str) -> list[int]:
    """An argparse ``type``: a comma list of integers >= 1 (``1,5``), none repeated."""
    items = [t.strip() for t in text.split(",")]
    values = [at_least(int, 1)(t) for t in items]
    if not values or len(set(values)) != len(values):
        raise argparse.ArgumentTypeError(f"{text!r}: a comma list of distinct integers >= 1")
    return values


def suite_list(text: str) -> list[str]:
    """An argparse ``type``: a comma list of :data:`SUITES` (any case), none repeated."""
    values = [t.strip().upper() for t in text.split(",")]
    if not values or any(v not in SUITES for v in values) or len(set(values)) != len(values):
        raise argparse.ArgumentTypeError(f"{text!r}: one or more of {', '.join(SUITES)}, "
                                         "comma-separated, none twice")
    return values


def cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def machine() -> dict[str, Any]:
    info: dict[str, Any] = {"cpu": cpu_model(), "cores": os.cpu_count(),
                            "python": platform.python_version(),
                            "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY", "default"),
                            "gomp_spincount": os.environ.get("GOMP_SPINCOUNT", "default"),
                            "openblas_coretype": os.environ.get("OPENBLAS_CORETYPE", "auto")}
    torch = sys.modules.get("torch")
    if torch is not None:
        info["torch"] = torch.__version__
        info["torch_threads"] = torch.get_num_threads()
        if torch.cuda.is_available():
            info["gpu"] = torch.cuda.get_device_name()
    return info


def loadavg() -> list[float]:
    return [round(x, 2) for x in os.getloadavg()]


def header(name: str, argv: Sequence[str]) -> dict[str, Any]:
    """The common fields of a result, taken when the bench starts."""
    return {"bench": name, "date": time.strftime("%Y-%m-%d %H:%M:%S"),
            "command": " ".join(["mintrl", "bench", name, *argv]),
            "loadavg_start": loadavg()}


def finish(result: dict[str, Any]) -> dict[str, Any]:
    result["loadavg_end"] = loadavg()
    result["machine"] = machine()
    return result


def emit(result: dict[str, Any], as_json: bool) -> None:
    if as_json:
        print(json.dumps(result), flush=True)
        return
    for key, value in result.items():
        if isinstance(value, float):
            value = f"{value:.4g}"
        elif isinstance(value, (dict, list)):
            value = json.dumps(value)
        print(f"{key:>28}: {value}")


def rss_mb(pid: int | str = "self") -> dict[str, float]:
    """Resident memory now and at its peak (VmRSS, VmHWM) of a process, and the anonymous part
    of it now (RssAnon: not file pages, which the kernel can drop and read again), in MB."""
    out = {}
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            key = line.split(":", 1)[0]
            if key in ("VmRSS", "VmHWM", "RssAnon"):
                out[key] = int(line.split()[1]) / 1024.0
    return {"rss_mb": out.get("VmRSS", 0.0), "peak_rss_mb": out.get("VmHWM", 0.0),
            "anon_mb": out.get("RssAnon", 0.0)}


def interleave(fns: dict[str, Callable[[], int]], seconds: float, min_rounds: int = 3
               ) -> dict[str, dict[str, float]]:
    """Run each ``fn`` (which does some work and returns how many units) in turn, round after
    round, until ``seconds`` have passed: load changes then hit every contender alike.

    Returns per name: units, seconds, units_per_s (over the whole run), the median and best
    per-round rates, and ``rounds_per_s`` (every round's rate, for per-round ratios)."""
    totals = {k: [0, 0.0] for k in fns}
    per_round: dict[str, list[float]] = {k: [] for k in fns}
    start, rounds = time.perf_counter(), 0
    while rounds < min_rounds or time.perf_counter() - start < seconds:
        for name, fn in fns.items():
            t0 = time.perf_counter()
            n = fn()
            dt = time.perf_counter() - t0
            totals[name][0] += n
            totals[name][1] += dt
            per_round[name].append(n / dt if dt > 0 else 0.0)
        rounds += 1
    return {k: {"units": totals[k][0], "seconds": totals[k][1],
                "units_per_s": totals[k][0] / totals[k][1] if totals[k][1] else 0.0,
                "median_per_s": statistics.median(per_round[k]), "best_per_s": max(per_round[k]),
                "rounds": rounds, "rounds_per_s": per_round[k]}
            for k in fns}


def median_ratio(a: Sequence[float], b: Sequence[float]) -> float:
    """Median over rounds of ``a[i] / b[i]``: a ratio taken within each round, so load that
    changes from round to round cancels."""
    return statistics.median(x / y for x, y in zip(a, b, strict=True) if y > 0)


def percentile(values: Sequence[float], q: float) -> float:
    if not values:
        return float("nan")
    s = sorted(values)
    i = min(len(s) - 1, max(0, round(q / 100.0 * (len(s) - 1))))
    return s[i]


def child_env() -> dict[str, str]:
    """The child's environment: one OpenBLAS/OpenMP thread unless set, as ``mintrl up``, the
    compose file and ``python -m services.actor`` run actors (a threaded BLAS stalls the one env
    loop under load: folding the 5-task policy took 28 ms median, 180 ms max, against 3 ms)."""
    return {**os.environ, "OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS", "1")}
