"""The learner service: its wiring (``build``) and its one loop (``LearnerService.run``).

Wiring, in one place:
- subscribes ``transitions/*``  -> :class:`Ingest` (validate, count, insert into replay)
- queryable ``assign``          -> :class:`TaskCoordinator`
- watches ``alive/actor/*``     -> coordinator releases a gone actor's tasks
- publishes ``params`` every ``param_period`` updates (encoded and put by
  :class:`ParamsPublisher`'s thread), ``control`` a few times a second
- declares ``alive/learner/<id>``
- serves ``/metrics``, and ``/sd/actors`` (the actors' ``/metrics``, for Prometheus) next to it

The loop samples a task-grouped batch, runs the pure SAC ``update``, and paces itself with
:class:`UpdateToData`; it checkpoints every ``checkpoint_minutes``, on stop and on a failure.
"""

from __future__ import annotations

import logging
import os
import threading
import time
import uuid
from pathlib import Path
from typing import Any

import torch

from mintrl import heap, wire
from mintrl.bus import Bus, BusConfig, ZenohBus
from mintrl.busapi import AddressInUseError, BusError
from mintrl.config import SettingError
from mintrl.envs import push
from mintrl.logs import RateLimited
from mintrl.metrics import LearnerMetrics, run_info, serve
from mintrl.rundir import RunLock, write_learner_status
from mintrl.sac.config import SACConfig
from mintrl.sac.learning import SACState, init_state, per_task_alpha, update_on_device
from mintrl.sac.staging import Stager
from mintrl.sac.threads import ThreadTuner
from mintrl.security import Security
from services.learner import checkpoints
from services.learner.config import LearnerConfig
from services.learner.coordinator import SD_ACTORS_PATH, TaskCoordinator
from services.learner.guard import UpdateGuard
from services.learner.ingest import Ingest
from services.learner.publisher import ParamsPublisher
from services.learner.ratelimit import StallReport, UpdateToData
from services.learner.resume import refuse_earlier_attempt
from services.learner.schedule import Schedule
from services.learner.settings import ACT_DIM, OBS_DIM, check, make_replay

log = logging.getLogger("mintrl.learner")
_rate_limited = RateLimited(log)
CONTROL_PERIOD_S = 0.1
PARAMS_REFRESH_S = 2.0  # params are re-sent this often without updates, for late joiners
PARAMS_DRAIN_S = 2.0  # on close, wait this long at most for params still being sent
FINISH_LINGER_S = 3.0  # keep announcing "stop" this long after the budget is spent
DRAIN_QUIET_S = 0.6  # on stopping, take chunks until none came this long (actors: 0.5 s in flight)
DRAIN_MAX_S = 3.0  # ... or this long at most

class LearnerService:
    def __init__(self, cfg: LearnerConfig, bus: Bus, sac: SACConfig | None = None) -> None:
        self.cfg = cfg
        self.bus = bus
        self.run_dir = Path(cfg.runs_dir) / cfg.run
        settings = check(cfg, sac)
        self.suite, self.sac_cfg = settings.suite, settings.sac
        names = self.suite.names
        self.num_tasks = len(names)
        self.goal_dim, self.device = settings.goal_dim, settings.device
        self.metrics = LearnerMetrics()
        run_info(self.metrics.registry, "learner", cfg.run)
        self.lock = threading.Lock()
        self.replay = make_replay(cfg, settings)
        # a host replay's samples go to the device through the Stager; a device replay draws there
        self.stager = None if settings.replay_on_device else Stager(self.device)
        torch.manual_seed(cfg.seed)  # the update's policy noise (networks: seeded in init_state)
        self.state: SACState = init_state(self.sac_cfg, obs_dim=OBS_DIM, act_dim=ACT_DIM,
                                          num_tasks=self.num_tasks, goal_dim=self.goal_dim,
                                          device=self.device)
        self.version = 0
        for k, name in enumerate(names):  # read at scrape time: never staler than replay itself
            self.metrics.replay_size.labels(name).set_function(
                lambda k=k: float(self.replay.size[k]))
        self.metrics.run_updates.set_function(lambda: float(self.state.updates))
        self.metrics.env_steps.set_function(lambda: float(self.ingest.received.sum()))
        self.metrics.compiled.set_function(  # as read at scrape time, like replay
            lambda: float(bool(self.state.phases and self.state.phases.compiled)))
        self.metrics.compile_seconds.set_function(
            lambda: self.state.phases.compile_seconds if self.state.phases else 0.0)
        self.ingest = Ingest(cfg.run, names, self.replay, self.lock, self.metrics,
                             lambda: self.version,
                             goals=push.bucket_goals(names) if self.goal_dim else None)
        self.coordinator = TaskCoordinator(names, max_actors_per_task=cfg.max_actors_per_task)
        self.schedule = Schedule(self.num_tasks, goal_conditioned=bool(self.goal_dim),
                                 goals_per_update=cfg.goals_per_update,
                                 pooled_steps=cfg.pooled_steps, seed=cfg.seed)
        self.pace = UpdateToData(cfg.updates_per_step, cfg.warmup_steps, cfg.lead_steps,
                                 self.schedule.budget(cfg.env_steps))
        self.stall = StallReport(log)
        self.stop_event, self.guard = threading.Event(), UpdateGuard()
        self.finished, self.ident = False, f"learner-{uuid.uuid4().hex[:8]}"
        self._handles: list[object] = []
        self.run_lock: RunLock | None = None  # build() takes it: in-process tests need none
        self._transitions: Any = None  # the transitions subscription (wire_up), closed by _drain
        self.publisher: ParamsPublisher | None = None  # by wire_up
        self.tuner: ThreadTuner | None = None  # by build, when cfg.threads is 0
        self._params_sent = 0.0

    @property
    def replay_on_device(self) -> bool:
        """Whether replay lives on the update's device (batches drawn there, no Stager)."""
        return self.stager is None

    # -- wiring ---------------------------------------------------------------------------------
    def wire_up(self) -> None:
        run = self.cfg.run
        b = self.bus
        self._transitions = b.subscribe(wire.transitions_wildcard(run), self.ingest.handle)
        self._handles += [
            self._transitions,
            b.queryable(wire.assign_key(run), self._on_assign),
            b.watch_liveliness(wire.alive_wildcard(run, "actor"), self._on_actor_liveliness),
            b.declare_token(wire.alive_key(run, "learner", self.ident)),
        ]
        self.params_pub = b.publisher(wire.params_key(run), block=False)
        self.publisher = ParamsPublisher(self.params_pub.put, on_sent=self._on_params_sent)
        # ahead of the params on a link: actors stop stepping on a control 3 s old
        self.control_pub = b.publisher(wire.control_key(run), block=False, urgent=True)
        self._handles.append(serve(self.metrics.registry, self.cfg.metrics_port, self.cfg.metrics_addr,
                                   {SD_ACTORS_PATH: self.coordinator.sd_groups}))
        self.metrics.utd_target.set(self.cfg.updates_per_step)
        self.metrics.threads.set(torch.get_num_threads())

    def _on_assign(self, _key: str, payload: bytes) -> bytes:
        try:
            req = wire.decode_assign_request(payload)
        except wire.WireError as e:
            self.ingest._reject(e.reason, f"assign request: {e}")
            tasks: list[int] = []
            reason = f"bad request: {e}"
        else:
            if req.metrics_error:  # counted; the actor still gets its tasks, unlisted
                self.ingest._reject("field", f"assign request of {req.actor}: {req.metrics_error}")
            tasks = self.coordinator.request(req.actor, req.slots, req.current, req.metrics)
            reason = "" if tasks else "every task already has its actors; standing by"
        return wire.Assign(suite=self.suite.name, tasks=self.coordinator.refs(tasks),
                           obs_dim=OBS_DIM, act_dim=ACT_DIM,
                           max_path_length=self.cfg.max_path_length, seed=self.cfg.seed,
                           reason=reason, goal_dim=self.goal_dim or None,
                           reward_version=self.cfg.reward_version).encode()

    def _on_actor_liveliness(self, key: str, alive: bool) -> None:
        try:
            _role, actor = wire.parse_alive_key(self.cfg.run, key)
        except wire.WireError:
            return
        if alive:
            self.coordinator.alive(actor)
        else:
            freed = self.coordinator.release(actor)
            if freed:
                log.info("actor %s gone; tasks %s free again", actor, freed)
        self.metrics.actors.set(self.coordinator.alive_count())

    # -- checkpoints ----------------------------------------------------------------------------
    @property
    def checkpoint_dir(self) -> Path:
        return self.run_dir / "checkpoints"

    def save_checkpoint(self) -> Path:
        return checkpoints.save(self)

    def restore(self) -> bool:
        return checkpoints.restore(self)

    # -- the loop -------------------------------------------------------------------------------
    def publish_params(self) -> None:
        """Export the actor here; encoding and ``put`` happen on the publisher's thread."""
        assert self.publisher is not None, "wire_up first"
        self.settle()  # never a non-finite actor: a bad window goes back to the last good state
        self._params_sent = time.monotonic()
        if self.publisher.payload is not None and self.version == self.state.updates:
            self.publisher.resend()  # for late joiners
            return
        nets = self.state.nets
        msg = wire.Params(run=self.cfg.run, version=self.state.updates,
                          net=nets.actor_message_spec(), tensors=nets.actor.export(),
                          env_steps=int(self.ingest.received.sum()),
                          run_info={"suite": self.suite.name, "tasks": self.suite.names,
                                    "seed": self.cfg.seed, "reward_version": self.cfg.reward_version,
                                    "max_path_length": self.cfg.max_path_length})
        self.publisher.submit(msg)

    def _on_params_sent(self, version: int) -> None:  # on the publisher's thread
        self.version = version
        self.metrics.params_version.set(version)

    def publish_control(self, hold: bool = False) -> None:
        """``hold``: allow nothing beyond what was received (actors send what they buffered
        and step no further)."""
        acks = self.ingest.acks.snapshot()  # first: each chunk acked is in the received after it
        received = self.ingest.received.copy()
        idle = self.coordinator.uncovered() if self.schedule.pooled else []
        allowance = self.schedule.allowances(self.pace.allowance(self.state.updates), received, idle)
        state = "stop" if self.finished else "run"
        try:
            self.control_pub.put(wire.Control(
                run=self.cfg.run, state=state,
                allowance=tuple(received.tolist()) if hold else allowance,
                version=self.version, updates=self.state.updates, received=tuple(received.tolist()),
                warmup=self.schedule.per_task(self.cfg.warmup_steps, self.num_tasks - len(idle)),
                acks=acks).encode())
        except BusError as e:  # latest wins: the next period's control replaces this one
            _rate_limited.warning("control", "control not published (%s)", e)
        self.metrics.utd.set(self.pace.measured(self.state.updates, self.schedule.paced(received)))

    def _waiting_for(self, paced: Any) -> tuple[list[str], list[str]]:
        short = self.pace.starved_tasks(paced, self.state.updates)
        if self.schedule.pooled:
            return [], ["the pool of goal buckets"] if short else []
        names = self.suite.names
        return [names[t] for t in self.coordinator.uncovered()], [names[k] for k in short]

    def step(self) -> bool:
        """One update if the pacing allows; False when it had to wait."""
        if not self.pace.can_update(self.state.updates, self.schedule.paced(self.ingest.received)):
            return False
        per_task = self.sac_cfg.batch_per_task
        with self.lock:
            tasks = self.schedule.tasks(self.replay.size)
            if self.stager is None:  # drawn on the device: no batch crosses over
                batch = self.replay.sample_batch(per_task, tasks)
            else:
                sample = self.replay.sample(per_task, tasks)
        if self.stager is not None:
            batch = self.stager.batch(sample, tasks)  # on CUDA: one non-blocking copy
        t0 = time.perf_counter()
        self.state, losses = update_on_device(self.state, batch)  # no host read of the result
        dt = time.perf_counter() - t0
        self.metrics.update_seconds.observe(dt)
        if self.state.phases is not None:
            self.state.phases.log_change(self.device)
        if self.tuner is not None:  # may change torch's thread count before the next update
            self.tuner.observe(dt)
            self.metrics.threads.set(self.tuner.threads)
        self.metrics.updates.inc()
        self.guard.observe(losses)
        if self.state.updates % self.cfg.param_period == 0:
            keep = self.guard.due()  # a copy to keep: check the whole state first
            if not self.settle(whole=keep):
                return True
            if keep:
                self.guard.remember(self.state)
            self.publish_params()
            for name, a in zip(self.suite.names, per_task_alpha(self.state), strict=True):
                self.metrics.alpha.labels(name).set(float(a))
        return True

    def settle(self, whole: bool = False) -> bool:
        """Check the updates since the last check (one host read, :class:`UpdateGuard`; with
        ``whole``, all of the state); roll a bad window back to the last good state. Runs before
        anything leaves the learner."""
        if self.guard.settle(self.state, whole):
            for name, value in self.guard.losses.items():
                self.metrics.loss.labels(name).set(value)
            return True
        discarded = self.guard.rollback(self.state)
        self.metrics.updates_skipped.inc(discarded)
        log.warning("update %d: rolled back %d updates to the last good state",
                    self.state.updates, discarded)
        return False

    def _write_status(self, state: str) -> None:
        write_learner_status(self.run_dir, state, self.state.updates,
                             int(self.ingest.received.sum()))

    def run(self) -> None:
        self._write_status("running")
        self.guard.start(self.state)
        self.publish_params()
        try:
            self._loop()
        except Exception:
            # its exception goes on (exit 1, and a restart resumes). An update that raised may
            # have left the state half-changed: the last good state (the guard's copy, at most
            # ~2 s of updates old) is saved, with every transition taken
            log.exception("the learner's loop failed at update %d: saving the last good state",
                          self.state.updates)
            try:
                self.metrics.updates_skipped.inc(self.guard.rollback(self.state))
                self._finish("failed")
            except Exception:  # the original failure is the one to report
                log.exception("no checkpoint after the failure")
            raise
        self._finish("finished" if self.finished else "stopped")

    def _finish(self, status: str) -> None:
        """Drain ingest, write the last checkpoint, hold the actors (nothing more to step for a
        learner that takes nothing) and write ``learner.json`` (``failed`` when that
        checkpoint could not be written: its error goes on)."""
        self._drain()
        try:
            self.save_checkpoint()
        except BaseException:
            status = "failed"
            raise
        finally:
            self.publish_control(hold=True)
            try:
                self._write_status(status)
            except OSError as e:  # a full disk: the checkpoint's error is the one to see
                log.error("learner.json not written (%s): %s", status, e)

    def _loop(self) -> None:
        last_ckpt = last_control = time.monotonic()
        period = self.cfg.checkpoint_minutes * 60
        finished_at = 0.0
        while not self.stop_event.is_set():
            now = time.monotonic()
            if now - last_control >= CONTROL_PERIOD_S:
                self.publish_control()
                last_control = now
            if now - self._params_sent >= PARAMS_REFRESH_S:
                self.publish_params()
            if period and now - last_ckpt >= period:
                written = checkpoints.periodic(self, CONTROL_PERIOD_S)
                last_ckpt = time.monotonic() - (0 if written else max(0, period - checkpoints.RETRY_S))
            if self.step():
                self.stall.updated()
                continue
            paced = self.schedule.paced(self.ingest.received)
            self.stall.waiting(now, lambda p=paced: self._waiting_for(p))  # without an actor, short
            if not self.finished and self.pace.finished(self.state.updates, paced):
                self.finished, finished_at = True, now
                self.publish_params()
                log.info("env step budget reached after %d updates", self.state.updates)
            if self.finished and now - finished_at > FINISH_LINGER_S:
                break
            t0 = time.perf_counter()
            self.stop_event.wait(0.005)
            self.metrics.waiting.inc(time.perf_counter() - t0)

    def _drain(self) -> None:
        """Before the last checkpoint: tell the actors to step no further (allowance = what was
        received), take the chunks they still send (their partial chunks, those in flight)
        until none came for :data:`DRAIN_QUIET_S` (:data:`DRAIN_MAX_S` at most), then stop
        ingest. The checkpoint then holds every transition this learner took; without this,
        the chunks that came while it was written were in replay but not in the checkpoint."""
        if self._transitions is None:
            return
        start = quiet = time.monotonic()
        total = int(self.ingest.received.sum())
        while (now := time.monotonic()) - start < DRAIN_MAX_S and now - quiet < DRAIN_QUIET_S:
            self.publish_control(hold=True)
            time.sleep(CONTROL_PERIOD_S)
            if (seen := int(self.ingest.received.sum())) != total:
                total, quiet = seen, time.monotonic()
        self._transitions.close()  # type: ignore[attr-defined]
        self._handles.remove(self._transitions)
        self._transitions = None

    def close(self) -> None:
        if self.publisher is not None:  # the last params out before the bus goes
            self.publisher.close(timeout=PARAMS_DRAIN_S)
        for h in self._handles:
            h.close()  # type: ignore[attr-defined]
        self.bus.close()
        if self.run_lock is not None:
            self.run_lock.release()


def build(cfg: LearnerConfig) -> LearnerService:
    """The learner with its Zenoh bus, wired and ready to ``run`` (this process's learner: it
    also keeps freed memory in the C heap, as every update reuses its memory; mintrl.heap)."""
    run_lock = RunLock(Path(cfg.runs_dir) / cfg.run, "learner")  # one learner per run
    if not cfg.resume:
        refuse_earlier_attempt(Path(cfg.runs_dir) / cfg.run / "checkpoints", cfg.run)
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    heap.keep_freed()
    security = Security.load(cfg.security).zenoh_settings(listening=True)
    try:
        bus = ZenohBus(BusConfig(mode="peer", listen=cfg.listen, zenoh_json5=security))
    except AddressInUseError as e:  # a restart cannot free it
        raise SettingError(f"cannot listen on {', '.join(cfg.listen)}: the address is in use "
                           "(another learner on that port? --listen, or mintrl up --port)") from e
    svc = LearnerService(cfg, bus)
    svc.run_lock = run_lock
    if not cfg.threads and svc.device.type == "cpu":  # auto: re-measure 1 vs all cores
        svc.tuner = ThreadTuner()
    if cfg.resume:  # before wiring: nothing is served or accepted until the state is back
        svc.restore()
    svc.wire_up()
    log.info("learner %s: run %s, suite %s (%d tasks), %s %dx%d on %s, replay on %s (%.2f GiB), "
             "listening on %s, pid %d", svc.ident, cfg.run, svc.suite.name, svc.num_tasks,
             svc.sac_cfg.method, svc.sac_cfg.depth, svc.sac_cfg.hidden, svc.device,
             svc.device if svc.replay_on_device else "the host", svc.replay.nbytes() / 2**30,
             ",".join(cfg.listen), os.getpid())
    return svc
