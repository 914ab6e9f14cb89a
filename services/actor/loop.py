"""The actor's env loop: hosted tasks stepped in lockstep, transitions buffered into chunks.

One policy call per step covers every hosted task (the numpy policy is built for exactly those
tasks). A task steps only while it has step allowance; its chunk is sent when full, when its
allowance runs out, or after ``flush_seconds``. Every chunk of (actor, task) carries ``seq`` one
above the previous one and the policy version its first action was taken with.
"""

from __future__ import annotations

import collections
import time
from collections.abc import Callable

import numpy as np

from mintrl import wire
from mintrl.envs import TaskEnv
from mintrl.metrics import ActorMetrics

IN_FLIGHT_S = 0.5  # sent chunks younger than this may not be counted in control yet


class HostedTask:
    """One hosted task: its env, the current observation, the chunk being filled."""

    def __init__(self, task: int, name: str, env: TaskEnv, goal: np.ndarray | None = None) -> None:
        self.task, self.name, self.env = task, name, env
        # goal-conditioned runs: every row of a chunk carries the task's goal, the policy sees it
        self.goal = goal
        self.obs = env.reset()
        self.seq = 0
        self.rows: dict[str, list] = collections.defaultdict(list)
        self.first_version = 0
        self.opened = time.monotonic()
        self.recent: collections.deque[tuple[float, int]] = collections.deque()
        self.episode_success = False
        self.throttled = False
        self.throttled_since = 0.0

    def buffered(self) -> int:
        return len(self.rows["reward"])

    def in_flight(self, now: float) -> int:
        while self.recent and now - self.recent[0][0] > IN_FLIGHT_S:
            self.recent.popleft()
        return self.buffered() + sum(n for _, n in self.recent)

    def record(self, action: np.ndarray, step: tuple, version: int) -> None:
        obs2, reward, terminated, truncated, success = step
        if not self.buffered():
            self.first_version, self.opened = version, time.monotonic()
        r = self.rows
        r["obs"].append(self.obs)
        r["action"].append(action)
        r["reward"].append(reward)
        r["next_obs"].append(obs2)
        r["terminated"].append(terminated)
        r["truncated"].append(truncated)
        r["success"].append(success)
        self.episode_success |= bool(success)
        self.obs = self.env.reset() if terminated or truncated else obs2

    def take_chunk(self, run: str, actor: str) -> wire.Transitions:
        r = self.rows
        msg = wire.Transitions(
            run=run, actor=actor, task=self.task, seq=self.seq, policy_version=self.first_version,
            obs=np.asarray(r["obs"], np.float32), action=np.asarray(r["action"], np.float32),
            reward=np.asarray(r["reward"], np.float32),
            next_obs=np.asarray(r["next_obs"], np.float32),
            terminated=np.asarray(r["terminated"], bool),
            truncated=np.asarray(r["truncated"], bool), success=np.asarray(r["success"], bool),
            goal=None if self.goal is None else np.repeat(self.goal[None], len(r["reward"]), 0))
        self.seq += 1
        self.recent.append((time.monotonic(), msg.n))
        self.rows = collections.defaultdict(list)
        return msg


class EnvLoop:
    def __init__(self, run: str, actor: str, metrics: ActorMetrics, send: Callable[[int, bytes], None],
                 chunk_size: int, flush_seconds: float, rng: np.random.Generator) -> None:
        self.run, self.actor, self.metrics, self.send = run, actor, metrics, send
        self.chunk_size, self.flush_seconds, self.rng = chunk_size, flush_seconds, rng
        self.hosted: list[HostedTask] = []

    def budgets(self, control: wire.Control | None) -> np.ndarray:
        """Env steps each hosted task may take now (0 without a fresh control message)."""
        if control is None or control.state != "run":
            return np.zeros(len(self.hosted), dtype=np.int64)
        now = time.monotonic()
        return np.array([control.allowance[h.task] - control.received[h.task] - h.in_flight(now)
                         for h in self.hosted], dtype=np.int64)

    def step(self, policy: object | None, version: int, control: wire.Control | None) -> int:
        """Step every hosted task that has allowance once; returns how many stepped."""
        budget = self.budgets(control)
        self._throttle(budget)
        active = np.array([i for i, h in enumerate(self.hosted) if not h.throttled], dtype=int)
        if not len(active):
            self.flush(force=True)
            return 0
        act_dim = self.hosted[0].env.act_dim
        warm = control is not None and any(
            control.received[self.hosted[i].task] < control.warmup for i in active)
        if policy is None or warm:
            actions = self.rng.uniform(-1.0, 1.0, (len(self.hosted), act_dim)).astype(np.float32)
        else:
            actions = self._act(policy)
        for i in active:
            self._step_one(self.hosted[i], actions[i], version, budget[i] == 1)
        self.flush()
        return len(active)

    def _act(self, policy: object) -> np.ndarray:
        """Sampled actions for every hosted task (conditioned on their goals, if they have)."""
        obs = np.stack([h.obs for h in self.hosted])
        extra = {}
        if self.hosted[0].goal is not None:
            extra["goal"] = np.stack([h.goal for h in self.hosted])
        return policy.act(obs, self.rng, **extra).astype(np.float32)  # type: ignore[attr-defined]

    def _throttle(self, budget: np.ndarray) -> None:
        """Hysteresis: a task that ran out of allowance waits until it has ``chunk_size // 5``
        steps again (no stream of 1-row chunks at the cap), or until its small remainder has
        waited ``flush_seconds`` (the allowance may never grow again: the run's budget is
        reached with a few steps left)."""
        resume = max(1, self.chunk_size // 5)
        now = time.monotonic()
        for h, b in zip(self.hosted, budget, strict=True):
            was = h.throttled
            waited = now - h.throttled_since >= self.flush_seconds
            h.throttled = b <= 0 or (was and b < resume and not waited)
            if h.throttled and not was:
                h.throttled_since = now

    def _step_one(self, h: HostedTask, action: np.ndarray, version: int, last: bool) -> None:
        result = h.env.step(action)
        h.record(action, result, version)
        self.metrics.env_steps.labels(h.name).inc()
        if result.terminated or result.truncated:
            self.metrics.episodes.labels(h.name).inc()
            if h.episode_success:
                self.metrics.episode_success.labels(h.name).inc()
            h.episode_success = False
        if last or h.buffered() >= self.chunk_size:
            self._send(h)

    def _send(self, h: HostedTask) -> None:
        self.send(h.task, h.take_chunk(self.run, self.actor).encode())
        self.metrics.chunks_sent.labels(h.name).inc()

    def flush(self, force: bool = False) -> None:
        now = time.monotonic()
        for h in self.hosted:
            if h.buffered() and (force or now - h.opened >= self.flush_seconds):
                self._send(h)
