"""The actor's env loop: hosted tasks stepped in lockstep, transitions buffered into chunks.

One policy call per step covers every hosted task (the numpy policy is built for exactly those
tasks). A task steps only while it has step allowance; its chunk is sent when full, when its
allowance runs out, or after ``flush_seconds``. Every chunk of (actor, task) carries ``seq`` one
above the previous one and the policy version its first action was taken with.
"""

from __future__ import annotations

import collections
import logging
import secrets
import time
from collections.abc import Callable, Iterable, Mapping, Sequence

import numpy as np

from mintrl import envs, wire
from mintrl.envs import ActionError, TaskEnv, close_envs
from mintrl.metrics import ActorMetrics
from mintrl.policy import NoiseBlocks

log = logging.getLogger("mintrl.actor")

RESUME_STEPS = 10  # a throttled task steps again once this many steps are allowed (fewer for small chunks)
LOST_S = 5.0
"""Under a control that acks chunks (``Control.acks``), a sent chunk is in flight until its
``seq`` is acked, or this long at most after its put returned: a chunk lost (a learner
restarted) is never acked, unless a later one of its stream is."""
IN_FLIGHT_S = 0.5
"""Under a control without acks (another learner), a sent chunk counts as in flight this long
at least (it may not be in ``received`` yet) ..."""
REFLECT_S = 0.1
"""... and until a control message reached the actor this long after it was sent: a control
that stops changing (a learner stalled for a second, not yet stale) no longer lets the actor
step the same allowance again every :data:`IN_FLIGHT_S`. (A chunk leaves in flight no sooner
than before: the learner may count it late, and control, sent ahead of other traffic, can
overtake it.)"""
Acked = Mapping[int, int]
"""This process's acks in a control message: task -> the ``seq`` up to which the learner
counted, or refused, its chunks."""


def new_epoch() -> int:
    """A random non-zero 63-bit process id for chunks (not from the seeded generators)."""
    return secrets.randbits(63) or 1


FIELDS = ("obs", "action", "reward", "next_obs", "terminated", "truncated", "success")
"""The per-row fields of a chunk (``rows``' keys), in :class:`wire.Transitions` order."""


class PolicyActError(RuntimeError):
    """The policy raised, or gave an action the env refused (wrong shape, not finite): its
    params are unusable here. Raised by :meth:`EnvLoop.step` before any env took that action
    (an env checks an action before it steps); the tasks that stepped before it keep their rows."""


def host(task: int, name: str, env: TaskEnv, goal: np.ndarray | None = None) -> HostedTask:
    """A :class:`HostedTask` for a freshly built ``env``, which is closed if its first reset
    fails (nothing else holds it yet)."""
    try:
        return HostedTask(task, name, env, goal)
    except BaseException:
        close_envs([env])
        raise


def build_all(keys: Iterable[int], build: Callable[[int], HostedTask]) -> list[HostedTask]:
    """``build(k)`` for every key, or none: a failure closes the envs built so far."""
    return envs.build_all(keys, build, lambda h: h.env)


class HostedTask:
    """One hosted task: its env, the current observation, the chunk being filled."""

    def __init__(self, task: int, name: str, env: TaskEnv, goal: np.ndarray | None = None) -> None:
        self.task, self.name, self.env = task, name, env
        # goal-conditioned runs: every row of a chunk carries the task's goal, the policy sees it
        self.goal = goal
        self.obs = env.reset()
        self.rows: dict[str, list] = {f: [] for f in FIELDS}
        self.first_version = 0
        self.opened = time.monotonic()
        self.recent: collections.deque[tuple[float, int, int, int]] = collections.deque()
        """The chunks sent and maybe not counted yet: ``(sent at, rows, task, seq)``, in order."""
        self.recent_rows = 0
        """Rows of the chunks in ``recent``, kept as a running sum (``in_flight`` runs per step)."""
        self.episode_success = False
        self.throttled = False
        self.throttled_since = 0.0

    def retask(self, task: int, name: str, goal: np.ndarray | None) -> None:
        """Run ``task`` from a fresh episode on (the env already points at it). The chunk must
        have been sent; chunks sent before still count in :meth:`in_flight`."""
        self.task, self.name, self.goal = task, name, goal
        self.obs = self.env.reset()
        self.episode_success = False

    def buffered(self) -> int:
        return len(self.rows["reward"])

    def in_flight(self, counted_before: float, acked: Acked | None = None) -> int:
        """Rows buffered plus rows of the chunks sent at or after ``counted_before`` and, with
        ``acked``, not acked (those the control the budget comes from may not count yet).
        Chunks leave in the order sent: one acked behind one that is not waits for it (a lane
        that moved between buckets), counted once too often, never once too few."""
        recent = self.recent
        while recent:
            sent, n, task, seq = recent[0]
            if sent >= counted_before and (acked is None or acked.get(task, -1) < seq):
                break
            recent.popleft()
            self.recent_rows -= n
        return self.buffered() + self.recent_rows

    def record(self, action: np.ndarray, step: tuple, version: int) -> None:
        obs2, reward, terminated, truncated, success = step
        r = self.rows
        if not r["reward"]:
            self.first_version, self.opened = version, time.monotonic()
        r["obs"].append(self.obs)
        r["action"].append(action)
        r["reward"].append(reward)
        r["next_obs"].append(obs2)
        r["terminated"].append(terminated)
        r["truncated"].append(truncated)
        r["success"].append(success)
        if success:
            self.episode_success = True
        self.obs = self.env.reset() if terminated or truncated else obs2

    def take_chunk(self, run: str, actor: str, seq: int, epoch: int = 0) -> wire.Transitions:
        r = self.rows
        n = len(r["reward"])
        msg = wire.Transitions(
            run=run, actor=actor, task=self.task, seq=seq, policy_version=self.first_version,
            obs=np.array(r["obs"], np.float32), action=np.array(r["action"], np.float32),
            reward=np.array(r["reward"], np.float32),
            next_obs=np.array(r["next_obs"], np.float32),
            terminated=np.array(r["terminated"], bool),
            truncated=np.array(r["truncated"], bool), success=np.array(r["success"], bool),
            goal=None if self.goal is None else np.repeat(self.goal[None], n, 0), epoch=epoch)
        self.recent.append((time.monotonic(), n, self.task, seq))
        self.recent_rows += n
        self.rows = {f: [] for f in FIELDS}
        return msg


class EnvLoop:
    def __init__(self, run: str, actor: str, metrics: ActorMetrics, send: Callable[[int, bytes], None],
                 chunk_size: int, flush_seconds: float, rng: np.random.Generator,
                 epoch: int | None = None) -> None:
        self.run, self.actor, self.metrics, self.send = run, actor, metrics, send
        self.epoch = new_epoch() if epoch is None else epoch
        """This process's id in its chunks, which acks name: a process restarted under the
        same actor id never takes its predecessor's acks for its own (carried on with
        ``seqs`` when the loop is rebuilt)."""
        self.chunk_size, self.flush_seconds, self.rng = chunk_size, flush_seconds, rng
        self.noise = NoiseBlocks(rng)  # the policy's draws, a block at a time
        self.hosted: list[HostedTask] = []
        self.seqs: dict[int, int] = {}
        """The next ``seq`` of each task this actor ever sent (one counter per (actor, task),
        kept when a task goes and comes back, and shared by every lane on it: the learner drops
        a repeated ``seq`` as a duplicate)."""
        # the Prometheus children of each task name, looked up once (``labels`` costs ~1 us)
        self._counters: dict[str, tuple] = {}
        self._control_seen: tuple[wire.Control, float, Acked | None] | None = None

    def released(self, control: wire.Control) -> tuple[float, Acked | None]:
        """What no longer counts as in flight under ``control``: the chunks sent before the
        moment returned, and those acked in the mapping. With acks, a chunk sent more than
        :data:`LOST_S` ago; without (None), one sent more than :data:`IN_FLIGHT_S` ago and more
        than :data:`REFLECT_S` before ``control`` first reached this loop (each message is a new
        object)."""
        now = time.monotonic()
        seen = self._control_seen
        if seen is None or seen[0] is not control:
            seen = self._control_seen = (control, now, self._own_acks(control))
        if seen[2] is not None:
            return now - LOST_S, seen[2]
        return min(now - IN_FLIGHT_S, seen[1] - REFLECT_S), None

    def _own_acks(self, control: wire.Control) -> Acked | None:
        """This process's acks in ``control``: those of this actor's id and this loop's
        ``epoch`` (another epoch's is an earlier process's under this id, whose last chunks
        the learner counted; its new stream the learner may not have heard yet)."""
        if control.acks is None:
            return None
        epoch, seqs = self.epoch, self.seqs
        return {t: s for t, (s, e) in control.acks.get(self.actor, {}).items()
                if e == epoch and s < seqs.get(t, 0)}

    def budgets(self, control: wire.Control | None) -> Sequence[int]:
        """Env steps each hosted task may take now (0 without a fresh control message, and for
        a task the control has no allowance for: one from a learner of a smaller suite)."""
        if control is None or control.state != "run":
            return [0] * len(self.hosted)
        counted, acked = self.released(control)
        allowance, received, n = control.allowance, control.received, len(control.allowance)
        return [allowance[h.task] - received[h.task] - h.in_flight(counted, acked) if h.task < n
                else 0 for h in self.hosted]

    def step(self, policy: object | None, version: int, control: wire.Control | None) -> int:
        """Step every hosted task that has allowance once; returns how many stepped."""
        hosted = self.hosted
        budget = self.budgets(control)
        self._throttle(budget)
        active = [i for i, h in enumerate(hosted) if not h.throttled]
        if not active:
            self.flush(force=True)
            return 0
        warm = [] if policy is None else self.warm(control, active)
        acting = policy is not None and len(warm) < len(active)
        act_dim = hosted[0].env.act_dim
        if not acting:
            actions = self.rng.uniform(-1.0, 1.0, (len(hosted), act_dim)).astype(np.float32)
        else:
            try:
                actions = self._act(policy)
            except Exception as e:  # noqa: BLE001 - params from the wire: any failure is theirs
                raise PolicyActError(f"the policy failed to act: {type(e).__name__}: {e}") from e
            if warm:  # only those tasks still in warm-up act at random
                actions = np.array(actions, np.float32)
                actions[warm] = self.rng.uniform(-1.0, 1.0, (len(warm), act_dim))
        try:
            for i in active:
                self._step_one(hosted[i], actions[i], version, budget[i] == 1)
        except ActionError as e:
            if not acting:
                raise
            raise PolicyActError(f"the env refused the policy's action: {e}") from e
        self.flush()
        return len(active)

    def dims(self) -> tuple[int, int, int] | None:
        """``(obs_dim, act_dim, goal_dim)`` of the hosted envs (``goal_dim`` 0 without goals),
        what a policy must fit; None while none is hosted."""
        if not self.hosted:
            return None
        h = self.hosted[0]
        return h.env.obs_dim, h.env.act_dim, 0 if h.goal is None else int(np.size(h.goal))

    def tasks(self) -> tuple[int, ...]:
        """The tasks this loop hosts (what the actor reports as ``current``)."""
        return tuple(h.task for h in self.hosted)

    def warm(self, control: wire.Control | None, active: Sequence[int]) -> list[int]:
        """The stepping rows that act at random: their tasks have fewer than ``warmup``
        transitions received (each task by itself: a task that comes to this actor later
        does not send the others back to random actions)."""
        if control is None:
            return []
        received, warmup, hosted = control.received, control.warmup, self.hosted
        return [i for i in active if received[hosted[i].task] < warmup]

    def _act(self, policy: object) -> np.ndarray:
        """Sampled actions for every hosted task (conditioned on their goals, if they have)."""
        hosted = self.hosted
        if len(hosted) == 1:  # no np.stack for one row: a view
            obs = hosted[0].obs[None]
            goal = None if hosted[0].goal is None else np.asarray(hosted[0].goal)[None]
        else:
            obs = np.stack([h.obs for h in hosted])
            goal = None if hosted[0].goal is None else np.stack([h.goal for h in hosted])
        extra = {} if goal is None else {"goal": goal}
        actions = np.asarray(policy.act(obs, self.noise, **extra), dtype=np.float32)  # type: ignore[attr-defined]
        if actions.shape != (len(hosted), hosted[0].env.act_dim):
            raise ValueError(f"actions of shape {actions.shape} for {len(hosted)} envs of "
                             f"{hosted[0].env.act_dim} actions")
        return actions

    def _throttle(self, budget: Sequence[int]) -> None:
        """Hysteresis: a task that ran out of allowance waits until it has ``chunk_size // 5``
        steps again, 10 at most (no stream of 1-row chunks at the cap; with more, a chunk size
        of 5 x the learner's lead or more never resumed before ``flush_seconds``), or until its
        small remainder has waited ``flush_seconds`` (the allowance may never grow again: the
        run's budget is reached with a few steps left)."""
        resume = max(1, min(self.chunk_size // 5, RESUME_STEPS))
        now = time.monotonic()
        for h, b in zip(self.hosted, budget, strict=True):
            was = h.throttled
            if not was and b > 0:  # the common case: stepping and allowed to go on
                continue
            waited = now - h.throttled_since >= self.flush_seconds
            h.throttled = b <= 0 or (was and b < resume and not waited)
            if h.throttled and not was:
                h.throttled_since = now

    def _children(self, name: str) -> tuple:
        c = self._counters.get(name)
        if c is None:
            m = self.metrics
            c = self._counters[name] = (m.env_steps.labels(name), m.episodes.labels(name),
                                        m.episode_success.labels(name), m.chunks_sent.labels(name))
        return c

    def _step_one(self, h: HostedTask, action: np.ndarray, version: int, last: bool) -> None:
        result = h.env.step(action)
        h.record(action, result, version)
        steps, episodes, successes, _ = self._children(h.name)
        steps.inc()
        if result.terminated or result.truncated:
            episodes.inc()
            if h.episode_success:
                successes.inc()
            h.episode_success = False
        if last or h.buffered() >= self.chunk_size:
            self._send(h)

    def _send(self, h: HostedTask) -> None:
        seq = self.seqs.get(h.task, 0)
        self.seqs[h.task] = seq + 1  # first: a chunk whose send fails is a gap, counted as lost
        self.send(h.task, h.take_chunk(self.run, self.actor, seq, self.epoch).encode())
        h.recent[-1] = (time.monotonic(), *h.recent[-1][1:])  # sent now: a put may block
        self._children(h.name)[3].inc()

    def flush(self, force: bool = False) -> None:
        now = time.monotonic()
        for h in self.hosted:
            if h.buffered() and (force or now - h.opened >= self.flush_seconds):
                self._send(h)
