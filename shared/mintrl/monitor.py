"""Live progress of a run, read from the services' own ``/metrics`` endpoints.

:class:`Monitor` scrapes each endpoint (plain HTTP on loopback), keeps the previous sample to turn
counters into rates, and :func:`render` shows it as a rich live table, or as one status line per
interval when there is no terminal (``--no-ui``, CI, pipes).
"""

from __future__ import annotations

import http.client
import sys
import threading
import time
import urllib.request
from collections import defaultdict, deque
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from prometheus_client.parser import text_string_to_metric_families

from mintrl.rundir import last_eval

RATE_WINDOW_S = 10.0
SCRAPE_WAIT_S = 2.0  # a snapshot waits this long for its scrapes at most (each has its timeout)
MAX_ROWS = 60  # more tasks than this (goal buckets) are summarised in the live table
Samples = dict[str, dict[tuple[tuple[str, str], ...], float]]


def scrape(port: int, timeout: float = 0.5) -> Samples:
    """All samples of ``127.0.0.1:<port>/metrics``; empty if it does not answer in full.

    A service that exits while it is scraped closes the reply part-way (``IncompleteRead``, an
    ``HTTPException``, not an ``OSError``); a reply that is not the text format is no answer either.
    """
    out: Samples = defaultdict(dict)
    try:
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=timeout) as r:
            text = r.read().decode()
        for fam in text_string_to_metric_families(text):
            for s in fam.samples:
                out[s.name][tuple(sorted(s.labels.items()))] = s.value
    except (OSError, http.client.HTTPException, ValueError):
        return {}
    return out


def _by_task(samples: Samples, name: str) -> dict[str, float]:
    return {dict(k).get("task", ""): v for k, v in samples.get(name, {}).items()}


def _total(samples: Samples, name: str) -> float:
    return sum(samples.get(name, {}).values())


class Monitor:
    def __init__(self, run: str, endpoints: dict[str, int], eval_log: Path,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.run = run
        self.endpoints = endpoints
        self.eval_log = eval_log
        self._clock = clock
        self._history: deque[tuple[float, float, float]] = deque()  # time, env steps, updates

    def scrape_all(self) -> dict[str, Samples]:
        """Every endpoint scraped at once, each on its own thread: one after the other, N
        services that accept but do not answer (stopped, building envs) held the launcher's
        supervision loop for N x the scrape timeout."""
        got: dict[str, Samples] = {}

        def one(role: str, port: int) -> None:
            got[role] = scrape(port)

        threads = [threading.Thread(target=one, args=item, daemon=True)
                   for item in self.endpoints.items()]
        for t in threads:
            t.start()
        deadline = time.monotonic() + SCRAPE_WAIT_S
        for t in threads:
            t.join(max(0.0, deadline - time.monotonic()))
        return {role: got.get(role, {}) for role in self.endpoints}

    def snapshot(self) -> dict[str, Any]:
        merged: Samples = defaultdict(dict)
        up = {}
        for role, s in self.scrape_all().items():
            up[role] = bool(s)
            for name, values in s.items():
                for labels, v in values.items():
                    merged[name][labels] = merged[name].get(labels, 0.0) + v
        now = self._clock()
        if up.get("learner", True):
            steps = _total(merged, "mintrl_learner_env_steps")  # the run's (gauges)
            updates = _total(merged, "mintrl_learner_run_updates")
            if self._history and (steps < self._history[-1][1] or updates < self._history[-1][2]):
                self._history.clear()  # a learner restarted without its checkpoint: counts anew
            self._history.append((now, steps, updates))
            while len(self._history) > 2 and now - self._history[0][0] > RATE_WINDOW_S:
                self._history.popleft()
            t0, s0, u0 = self._history[0]
            dt = now - t0
            rates = ((steps - s0) / dt, (updates - u0) / dt) if dt > 0 else (0.0, 0.0)
        else:  # learner down (starting, restarting, gone): its last counts, no rates from zeros
            _, steps, updates = self._history[-1] if self._history else (now, 0.0, 0.0)
            rates = (0.0, 0.0)
        lag_n = _total(merged, "mintrl_policy_lag_count")
        return {
            "up": up, "env_steps": steps, "updates": updates, "env_steps_per_s": rates[0],
            "updates_per_s": rates[1], "replay": _by_task(merged, "mintrl_replay_size"),
            "utd": _total(merged, "mintrl_update_to_data_ratio"),
            "policy_lag": _total(merged, "mintrl_policy_lag_sum") / lag_n if lag_n else 0.0,
            "rejected": _total(merged, "mintrl_messages_rejected_total"),
            "lost": _total(merged, "mintrl_transitions_lost_total"),
            "eval": self.latest_eval(),
        }

    def latest_eval(self) -> dict[str, Any] | None:
        return last_eval(self.eval_log)


def status_line(s: dict[str, Any]) -> str:
    ev = s["eval"]
    success = f"{ev['mean_success']:.2f}@v{ev['version']}" if ev else "-"
    if ev and "final_distance" in ev:
        success += f" dist {ev['final_distance']:.3f}"
    up = ",".join(r for r, ok in s["up"].items() if not ok) or "all up"
    return (f"env steps {s['env_steps']:.0f} ({s['env_steps_per_s']:.0f}/s) | updates "
            f"{s['updates']:.0f} ({s['updates_per_s']:.1f}/s) | utd {s['utd']:.2f} | lag "
            f"{s['policy_lag']:.1f} | rejected {s['rejected']:.0f} lost {s['lost']:.0f} | "
            f"eval {success} | {up if up == 'all up' else 'down: ' + up}")


def table(run: str, s: dict[str, Any]) -> Any:
    from rich.console import Group
    from rich.table import Table
    from rich.text import Text

    ev = s["eval"] or {}
    t = Table(title=f"mintrl run {run}", expand=False)
    t.add_column("task")
    t.add_column("replay", justify="right")
    t.add_column("eval success", justify="right")
    tasks = list(s["replay"]) + [k for k in ev.get("success", {}) if k not in s["replay"]]
    if len(tasks) > MAX_ROWS:  # goal buckets: the evaluated ones, and the replay in summary
        sizes = np.array(list(s["replay"].values()) or [0.0])
        t.add_row(f"{len(s['replay'])} buckets ({int((sizes > 0).sum())} with data)",
                  f"{sizes.min():.0f}/{sizes.mean():.0f}/{sizes.max():.0f} min/mean/max", "-")
        tasks = list(ev.get("success", {}))[:MAX_ROWS]
    for task in tasks:  # task-index order, as the learner exports them
        rate = ev.get("success", {}).get(task)
        t.add_row(task, f"{s['replay'].get(task, 0):.0f}", "-" if rate is None else f"{rate:.2f}")
    return Group(Text(status_line(s)), t)


class _Lines:
    def __init__(self, monitor: Monitor, every: float = 10.0) -> None:
        self.monitor, self.every, self.last = monitor, every, 0.0

    def update(self) -> None:
        s = self.monitor.snapshot()
        if time.monotonic() - self.last >= self.every:
            self.last = time.monotonic()
            print(time.strftime("%H:%M:%S"), status_line(s), flush=True)

    def close(self) -> None:
        pass


class _Live:
    def __init__(self, monitor: Monitor) -> None:
        from rich.live import Live

        self.monitor = monitor
        self.live = Live(refresh_per_second=1)
        self.live.start()

    def update(self) -> None:
        self.live.update(table(self.monitor.run, self.monitor.snapshot()))

    def close(self) -> None:
        self.live.stop()


def render(monitor: Monitor, no_ui: bool) -> _Lines | _Live:
    return _Lines(monitor) if no_ui or not sys.stdout.isatty() else _Live(monitor)
