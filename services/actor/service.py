"""The actor service: its wiring (``build``) and its one loop (``ActorService.run``).

Wiring, in one place:
- declares ``alive/actor/<id>``; asks ``assign`` for up to ``slots`` tasks (again every
  ``reask_seconds``, handing back what it hosts, so a restarted learner or a freed task is picked
  up by itself)
- subscribes ``params`` (decoded off the env loop, :class:`ParamClient`) and ``control``
- publishes ``transitions/<task>`` reliably with congestion BLOCK
It imports no torch.
"""

from __future__ import annotations

import itertools
import logging
import threading
import time
import uuid

import numpy as np

from mintrl import wire
from mintrl.bus import Bus, Publisher
from mintrl.envs import make_task_env, task_seed
from mintrl.envs.push import GOAL_SUITES, PushEnv, make_push_env
from mintrl.logs import RateLimited
from mintrl.metrics import ActorMetrics, run_info, serve
from mintrl.security import Security
from mintrl.service_main import NO_SHM_POOL, check_common, open_client_bus
from services.actor.config import ActorConfig, metrics_address
from services.actor.loop import EnvLoop, HostedTask, PolicyActError, build_all, close_envs, host
from services.actor.params import ParamClient
from services.actor.rotation import RotatingLoop

log = logging.getLogger("mintrl.actor")
_rate_limited = RateLimited(log)  # control comes ~10 times a second
CONTROL_STALE_S = 3.0
METRICS_RETRY_S = 30.0  # how often an actor whose learner did not resolve looks its route up


def noise_rng(ident: str, entropy: int | None = None) -> np.random.Generator:
    """The random stream of one actor process's actions (warm-up and policy noise), from fresh
    OS entropy (or ``entropy``, to draw a logged stream again). An actor restarted under the
    same id (``mintrl up`` gives fixed ids and restarts crashed actors) must not replay its
    first life's actions on the same env seeds: that would send the learner the same warm-up
    transitions twice. The entropy is logged with the id."""
    seq = np.random.SeedSequence(entropy)
    log.info("actor %s: action noise entropy %d", ident, seq.entropy)
    return np.random.default_rng(seq)


class ActorService:
    def __init__(self, cfg: ActorConfig, bus: Bus) -> None:
        self.cfg = cfg
        self.bus = bus
        self.ident = wire.check_ident(cfg.ident or f"actor-{uuid.uuid4().hex[:10]}", "actor")
        self.metrics = ActorMetrics()
        run_info(self.metrics.registry, "actor", cfg.run)
        self.params = ParamClient(cfg.run, self.metrics.params_rejected)
        self.stop_event = threading.Event()
        self.metrics_at, self._metrics_guessed = metrics_address(cfg)
        if cfg.metrics_port > 0 and not self.metrics_at:
            log.warning("/metrics on %s:%d is not listed for Prometheus (the learner's "
                        "/sd/actors): %s", cfg.metrics_addr, cfg.metrics_port,
                        "no route to the learner yet, looking again" if self._metrics_guessed
                        else "a loopback address, and the learner is not on this machine; "
                        "bind --metrics-addr 0.0.0.0 or name --metrics-advertise")
        self._control: tuple[float, wire.Control] | None = None
        self._publishers: dict[int, Publisher] = {}
        self._handles: list[object] = []
        self.loop = self._loop(rng=noise_rng(self.ident))
        self.assign: wire.Assign | None = None
        self._short_control = 0  # the allowance length last warned about

    # -- wiring ---------------------------------------------------------------------------------
    def wire_up(self) -> None:
        run, b = self.cfg.run, self.bus
        self._handles += [
            b.declare_token(wire.alive_key(run, "actor", self.ident)),
            b.subscribe(wire.params_key(run), self.params.on_params),
            b.subscribe(wire.control_key(run), self._on_control),
        ]
        self._handles.append(serve(self.metrics.registry, self.cfg.metrics_port, self.cfg.metrics_addr))
        if self._metrics_guessed:  # off the env loop: a name lookup may wait for seconds
            threading.Thread(target=self.resolve_metrics, name="mintrl-metrics-route",
                             daemon=True).start()

    def resolve_metrics(self) -> None:
        """Look the route to the learner up every :data:`METRICS_RETRY_S` until its name
        resolves, then tell that address from the next ``assign_request`` on."""
        while self._metrics_guessed and not self.stop_event.wait(METRICS_RETRY_S):
            at, self._metrics_guessed = metrics_address(self.cfg)
            if not self._metrics_guessed:
                self.metrics_at = at  # one attribute: read whole by the loop's next ask
                log.info("/metrics told to the learner as %s", at or "nothing")

    def _on_control(self, _key: str, payload: bytes) -> None:
        try:
            msg = wire.decode_control(payload, run=self.cfg.run, actor=self.ident)
        except wire.WireError as e:
            _rate_limited.warning("control", "ignoring bad control message: %s", e)
            return
        self._control = (time.monotonic(), msg)
        tasks = self.loop.tasks()
        if tasks and max(tasks) >= len(msg.allowance) and self._short_control != len(msg.allowance):
            self._short_control = len(msg.allowance)  # said once per length
            log.warning("control has allowances for %d tasks, this actor hosts tasks %s: those "
                        "beyond it do not step (a learner of another suite under this run name?)",
                        len(msg.allowance), list(tasks))
        if msg.state == "stop":
            log.info("learner says the run is finished: stopping")
            self.stop_event.set()

    def control(self) -> wire.Control | None:
        c = self._control
        return c[1] if c and time.monotonic() - c[0] < CONTROL_STALE_S else None

    def _send(self, task: int, payload: bytes) -> None:
        pub = self._publishers.get(task)
        if pub is None:
            pub = self._publishers[task] = self.bus.publisher(
                wire.transitions_key(self.cfg.run, task), block=True)
        pub.put(payload)

    # -- assignment -----------------------------------------------------------------------------
    def ask(self) -> None:
        current = self.loop.tasks()
        req = wire.AssignRequest(actor=self.ident, slots=self.cfg.slots, current=current,
                                 metrics=self.metrics_at)
        replies = self.bus.get(wire.assign_key(self.cfg.run), req.encode(), timeout=2.0)
        for _key, payload in replies:
            try:
                assign = wire.decode_assign(payload)
            except wire.WireError as e:
                log.warning("ignoring bad assign reply: %s", e)
                continue  # another reply may be good
            before = self.assign
            try:  # building envs from what the learner names: keep the tasks hosted till now
                self._apply(assign)
            except Exception as e:  # noqa: BLE001 - a task or seed this actor cannot build
                self.assign = before
                log.warning("cannot host the assigned tasks (%s: %s); keeping %s",
                            type(e).__name__, e, list(self.loop.tasks()))
            return

    def _loop(self, cls: type[EnvLoop] = EnvLoop, rng: np.random.Generator | None = None,
              **kw: int) -> EnvLoop:
        """A fresh loop of ``cls`` on this actor's settings, the random stream and the chunk
        counters (``seqs``) and the process's ``epoch`` carried on."""
        cfg = self.cfg
        loop = cls(cfg.run, self.ident, self.metrics, self._send, cfg.chunk_size,
                   cfg.flush_seconds, self.loop.rng if rng is None else rng, **kw)
        if rng is None:
            loop.seqs, loop.epoch = self.loop.seqs, self.loop.epoch
        return loop

    def _apply(self, assign: wire.Assign) -> None:
        """Host ``assign``'s tasks (goal buckets: :meth:`_apply_goals`). Every new env is built
        before anything changes: a failure leaves the hosted tasks, their envs and the loop as
        they were (buffered rows of tasks that would go are sent first, which does no harm)."""
        self.assign = assign
        if assign.suite in GOAL_SUITES:
            self._apply_goals(assign)
        else:
            self._apply_tasks(assign)
        self.params.set_tasks(self.loop.tasks(), self.loop.dims())
        self.metrics.tasks_hosted.set(len(self.loop.tasks()))

    def _apply_tasks(self, assign: wire.Assign) -> None:
        rotating = isinstance(self.loop, RotatingLoop)  # lanes of goal buckets: all of them go
        wanted = {t.task: t.name for t in assign.tasks}
        keep = [] if rotating else [h for h in self.loop.hosted if h.task in wanted]
        gone = [h for h in self.loop.hosted if h not in keep]
        if gone:
            self.loop.flush(force=True)
        have = {h.task for h in keep}

        def build(task: int) -> HostedTask:
            env = make_task_env(wanted[task], seed=task_seed(assign.seed, task),
                                max_path_length=assign.max_path_length,
                                reward_function_version=assign.reward_version,  # type: ignore[arg-type]
                                goal_rng=self.loop.rng.spawn(1)[0])  # this actor's: not replayed
            return host(task, wanted[task], env)

        fresh = build_all([t for t in wanted if t not in have], build)
        before = self.loop.tasks()
        if rotating:
            self.loop = self._loop()
        close_envs(h.env for h in gone)
        self.loop.hosted = sorted(keep + fresh, key=lambda h: h.task)
        if self.loop.tasks() != before:
            log.info("actor %s hosts tasks %s", self.ident, [wanted[t] for t in self.loop.tasks()])
            if not wanted and assign.reason:
                log.info("no tasks: %s", assign.reason)

    def _apply_goals(self, assign: wire.Assign) -> None:
        """Goal-conditioned runs: the assigned buckets are owned, a fixed set of lanes rotates
        over them (:mod:`services.actor.rotation`). The lanes are built before a plain loop's
        envs close (its buffered rows are sent first): a failure leaves what the actor hosted as
        it was."""
        loop = self.loop
        if not isinstance(loop, RotatingLoop):
            self.loop.flush(force=True)
            loop = self._loop(RotatingLoop, goals=self.cfg.goals_per_rollout,
                              paths=self.cfg.paths_per_goal)
        lanes = itertools.count()

        def make_env(bucket: int) -> PushEnv:
            return make_push_env(bucket, seed=task_seed(assign.seed, next(lanes)),
                                 reward_function_version=assign.reward_version,  # type: ignore[arg-type]
                                 max_path_length=assign.max_path_length)

        before = self.loop.tasks()
        loop.set_owned({t.task: t.name for t in assign.tasks}, make_env)
        if loop is not self.loop:
            gone, self.loop = self.loop.hosted, loop
            close_envs(h.env for h in gone)
        if loop.tasks() != before:
            log.info("actor %s owns %d goal buckets, steps %d envs", self.ident,
                     len(loop.tasks()), len(loop.hosted))

    # -- the loop -------------------------------------------------------------------------------
    def run(self) -> None:
        next_ask = next_step = 0.0
        while not self.stop_event.is_set():
            now = time.monotonic()
            if now >= next_ask:
                self.ask()
                next_ask = now + self.cfg.reask_seconds
            policy, version = self.params.current()
            self.metrics.policy_version.set(version)  # an idle actor's too (the lag panel's min)
            if not self.loop.hosted:
                self.stop_event.wait(0.2)
                continue
            if self.cfg.max_steps_per_s:
                self.stop_event.wait(max(0.0, next_step - time.monotonic()))
                next_step = max(next_step, time.monotonic() - 1.0) + 1.0 / self.cfg.max_steps_per_s
            try:
                stepped = self.loop.step(policy, version, self.control())
            except PolicyActError as e:
                self.params.reject(policy, str(e))  # type: ignore[arg-type]
                continue
            if stepped == 0:
                t0 = time.perf_counter()
                self.stop_event.wait(0.01)
                self.metrics.throttled.inc(time.perf_counter() - t0)
        self.loop.flush(force=True)

    def close(self) -> None:
        close_envs(h.env for h in self.loop.hosted)
        for h in self._handles:
            h.close()  # type: ignore[attr-defined]
        self.bus.close()


def check(cfg: ActorConfig) -> None:
    """The settings one field alone cannot check, before the bus opens (a ValueError is a bad
    setting: ``python -m services.actor`` exits 2 with its message)."""
    check_common(cfg)
    if cfg.ident:
        wire.check_ident(cfg.ident, "actor")


def build(cfg: ActorConfig) -> ActorService:
    bus = open_client_bus(cfg.connect, Security.load(cfg.security), zenoh_json5=NO_SHM_POOL)
    svc = ActorService(cfg, bus)
    try:
        svc.wire_up()
    except BaseException:  # e.g. its metrics port taken: a Ray actor rejected for it lives on,
        svc.close()  # and its session's liveliness token counted it in every fair share
        raise
    log.info("actor %s: run %s, %d slots, connecting to %s", svc.ident, cfg.run, cfg.slots,
             ",".join(cfg.connect))
    return svc
