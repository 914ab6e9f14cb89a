"""Choose torch's CPU thread count by measuring updates, and keep re-choosing.

On a small shared machine the best intra-op thread count changes with the load: on an idle
2-core CPU two threads run a Mint MT10 update about 1.7x faster than one, but once other
processes (actors, the evaluator, anything else) want the cores, every parallel region waits
for its slowest, preempted thread, and two threads ran 3-4x *slower* than one (BENCHMARKS.md).

:class:`ThreadTuner` is fed the wall time of each update. It keeps a thread count for
``period`` updates, then probes each candidate count for ``probe`` updates and switches to the
one with the lowest median time. It only calls ``torch.set_num_threads`` between updates.
"""

from __future__ import annotations

import os
import statistics
from collections.abc import Callable, Sequence

import torch


class ThreadTuner:
    def __init__(self, candidates: Sequence[int] | None = None, period: int = 500,
                 probe: int = 5, set_threads: Callable[[int], None] = torch.set_num_threads,
                 ) -> None:
        cores = os.cpu_count() or 1
        self.candidates = list(candidates or sorted({1, cores}))
        if not self.candidates or min(self.candidates) < 1:
            raise ValueError(f"thread candidates must be >= 1, got {self.candidates}")
        self.period, self.probe = max(1, period), max(1, probe)
        self._set = set_threads
        self.threads = max(self.candidates)
        self._set(self.threads)
        self._count = 0
        self._probing: list[int] = []
        self._times: dict[int, list[float]] = {}
        self.history: list[tuple[int, dict[int, float]]] = []  # (chosen, median per count)

    def observe(self, seconds: float) -> None:
        """Record the wall time of the update that just ran (at ``self.threads``)."""
        self._count += 1
        if not self._probing:
            if self._count >= self.period or not self.history:
                self._start_probe()
            return
        times = self._times.setdefault(self.threads, [])
        times.append(seconds)
        if len(times) >= self.probe:
            self._probing.pop(0)
            if self._probing:
                self._use(self._probing[0])
            else:
                self._choose()

    def _start_probe(self) -> None:
        self._count = 0
        self._times = {}
        self._probing = list(self.candidates)
        self._use(self._probing[0])

    def _choose(self) -> None:
        medians = {n: statistics.median(t) for n, t in self._times.items()}
        best = min(medians, key=lambda n: medians[n])
        self.history.append((best, medians))
        self._use(best)

    def _use(self, n: int) -> None:
        if n != self.threads:
            self._set(n)
            self.threads = n
