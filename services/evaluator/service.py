"""The evaluator service: its wiring (``build``) and its one loop (``EvaluatorService.run``).

Wiring, in one place:
- subscribes ``params`` (newest only) and ``control`` (to see the run finish)
- publishes ``eval``; appends ``runs/<run>/eval.jsonl``
- stores a snapshot per evaluation and serves ``snapshots/<version>`` (queryable)
- declares ``alive/evaluator/<id>``
It imports no torch.
"""

from __future__ import annotations

import json
import logging
import threading
import time
import uuid
from pathlib import Path

from mintrl import wire
from mintrl.bus import Bus
from mintrl.metrics import EvaluatorMetrics, run_info, serve
from mintrl.policy import NumpyPolicy, PolicyError
from mintrl.rundir import EVAL_LOG, RunLock, append_line, last_eval
from mintrl.security import Security
from mintrl.service_main import check_common, open_client_bus
from services.evaluator.config import EvaluatorConfig
from services.evaluator.evaluation import Evaluation, EvaluationStopped
from services.evaluator.snapshots import SnapshotStore

FINAL_PARAMS_WAIT_S = 30.0  # after the learner's stop, for the params version it names

log = logging.getLogger("mintrl.evaluator")



class EvaluatorService:
    def __init__(self, cfg: EvaluatorConfig, bus: Bus) -> None:
        self.cfg = cfg
        self.bus = bus
        self.ident = f"evaluator-{uuid.uuid4().hex[:8]}"
        self.run_dir = Path(cfg.runs_dir) / wire.check_run(cfg.run)
        self.snapshots = SnapshotStore(self.run_dir / "snapshots", cfg.run, cfg.keep_snapshots)
        self.evaluation = Evaluation(cfg.episodes, cfg.max_steps)
        self.metrics = EvaluatorMetrics()
        run_info(self.metrics.registry, "evaluator", cfg.run)
        self.stop_event = threading.Event()
        self.run_finished = threading.Event()
        self.final_version = 0  # the params version the learner's "stop" control names
        self.last_version: int | None = None
        self.last_env_steps = 0
        if (last := last_eval(self.run_dir / EVAL_LOG)) is not None:
            self._show(last)  # a restarted evaluator shows its run's newest results, not zeros
            # and goes on from them: no version evaluated twice, and a learner resumed while
            # it was down is seen as one (the abandoned snapshots above the resumed version
            # are set aside; if the learner has passed the last one evaluated, only that one)
            if isinstance(last.get("version"), int):
                self.last_version = last["version"]
                self.last_env_steps = int(last.get("env_steps") or 0)
        self._handles: list[object] = []
        self.run_lock: RunLock | None = None  # build() takes it: in-process tests need none

    def wire_up(self) -> None:
        run, b = self.cfg.run, self.bus
        self.latest = b.subscribe_latest(wire.params_key(run))
        self._handles += [
            self.latest,
            b.subscribe(wire.control_key(run), self._on_control),
            b.queryable(wire.snapshots_wildcard(run), self.snapshots.serve),
            b.declare_token(wire.alive_key(run, "evaluator", self.ident)),
        ]
        self.eval_pub = b.publisher(wire.eval_key(run), block=True)
        self._handles.append(serve(self.metrics.registry, self.cfg.metrics_port, self.cfg.metrics_addr))

    def _on_control(self, _key: str, payload: bytes) -> None:
        try:
            control = wire.decode_control(payload, run=self.cfg.run, actor=self.ident)  # no acks
            if control.state == "stop":
                self.final_version = max(self.final_version, control.version)
                self.run_finished.set()
        except wire.WireError as e:
            log.warning("ignoring bad control message: %s", e)

    def _restarted(self, msg: wire.Params) -> bool:
        """Params below the last evaluated version (or its env steps) come from a learner resumed
        from an older checkpoint (it counts from there again): evaluate its versions as they come, as after
        a start, so its new params (and its final ones) are not taken as already evaluated; the
        snapshots of the abandoned versions are set aside, so ``snapshots/*`` serves the
        resumed learner's. Only params whose network builds are taken as such a restart
        (returns False for the others: ignored, the snapshots kept)."""
        version = msg.version
        # a resumed learner counts versions and env steps from its checkpoint again: it may
        # have passed the last evaluated version already (a long evaluation, a restart of
        # this evaluator), but not that version's env steps
        if self.last_version is not None and (version < self.last_version
                                              or msg.env_steps < self.last_env_steps):
            try:
                NumpyPolicy(msg.net, msg.tensors)
            except PolicyError as e:
                log.warning("ignoring params version %d (below the last evaluated, %d): %s",
                            version, self.last_version, e)
                self.metrics.params_rejected.labels("unusable").inc()
                return False
            # above the new version all is abandoned; the last evaluated one is, in any case
            aside = self.snapshots.set_aside_above(min(version, self.last_version - 1))
            log.info("params version %d (%d env steps) after evaluating %d (%d env steps): the "
                     "learner restarted (%d snapshots of the abandoned versions set aside)",
                     version, msg.env_steps, self.last_version, self.last_env_steps, aside)
            self.last_version, self.last_env_steps = None, 0
        return True

    def due(self, msg: wire.Params, final: bool) -> bool:
        if self.last_version is None:
            return msg.version >= self.cfg.eval_period or final
        if final:
            return msg.version > self.last_version
        return msg.version - self.last_version >= self.cfg.eval_period

    def evaluate(self, payload: bytes, msg: wire.Params) -> wire.Eval:
        t0 = time.perf_counter()
        report = self.evaluation.run(msg, stop=self.stop_event.is_set)
        self.metrics.eval_seconds.observe(time.perf_counter() - t0)
        append_line(self.run_dir / EVAL_LOG, json.dumps(report.to_dict()))  # on disk first:
        try:  # the evaluation is kept even when its snapshot (megabytes) cannot be
            self.snapshots.save(msg.version, payload)
        except OSError as e:
            log.error("snapshot of params version %d not written: %s", msg.version, e)
        self.eval_pub.put(report.encode())  # whoever hears of it can read it there
        self._show(report.to_dict())
        self.metrics.evaluations.inc()
        self.last_version, self.last_env_steps = msg.version, msg.env_steps
        log.info("eval of version %d (%d env steps): mean success %.3f%s", msg.version,
                 report.env_steps, report.mean_success,
                 f", final distance {report.extras['final_distance']:.3f}"
                 if "final_distance" in report.extras else "")
        return report

    def _evaluate_pending(self, payload: bytes, msg: wire.Params) -> bool:
        """:meth:`evaluate`, a failure logged and counted (params from the wire never end the
        loop); False when the service was stopped during it (nothing of it kept)."""
        try:
            self.evaluate(payload, msg)
        except EvaluationStopped:
            log.info("stopped during the evaluation of params version %d: not kept", msg.version)
            return False
        except Exception as e:  # noqa: BLE001 - params from the wire: never end the loop
            log.warning("cannot evaluate params version %d: %s: %s", msg.version,
                        type(e).__name__, e, exc_info=not isinstance(
                            e, (KeyError, TypeError, ValueError, IndexError)))
            self.metrics.params_rejected.labels("unusable").inc()
            self.last_version, self.last_env_steps = msg.version, msg.env_steps
        return True

    def _show(self, entry: dict) -> None:
        """An evaluation's figures (an ``eval.jsonl`` line) in the gauges."""
        m = self.metrics
        try:
            for name, rate in entry["success"].items():
                m.success_rate.labels(name).set(float(rate))
                m.returns.labels(name).set(float(entry["returns"][name]))
            m.mean_success.set(float(entry["mean_success"]))
            if "final_distance" in entry:
                m.final_distance.set(float(entry["final_distance"]))
            m.version.set(int(entry["version"]))
        except (KeyError, TypeError, ValueError, AttributeError) as e:
            log.warning("not shown: an evaluation line without its figures (%s)", e)

    def _done(self, finished_at: float) -> bool:
        """The run is over and its final params are evaluated (or never came in time)."""
        if (self.last_version or 0) >= self.final_version:
            return True
        if time.monotonic() - finished_at > FINAL_PARAMS_WAIT_S:
            log.warning("final params version %d never arrived; last evaluated %s",
                        self.final_version, self.last_version)
            return True
        return False

    def run(self) -> None:
        pending: tuple[bytes, wire.Params] | None = None
        finished_at: float | None = None
        while not self.stop_event.is_set():
            got = self.latest.take()
            if got is not None:
                try:
                    msg = wire.decode_params(got[1], run=self.cfg.run)
                except wire.WireError as e:
                    log.warning("ignoring bad params message: %s", e)
                    self.metrics.params_rejected.labels(e.reason).inc()
                else:
                    if self._restarted(msg):
                        pending = (got[1], msg)
            final = self.run_finished.is_set()
            if final and finished_at is None:
                finished_at = time.monotonic()
            if pending is not None and self.due(pending[1], final):
                if not self._evaluate_pending(*pending):
                    return  # stopped during the evaluation
                pending = None
            elif final and got is None and self._done(finished_at or time.monotonic()):
                # the stop control can overtake the learner's last params (they are put from
                # its publisher thread): wait for the version it names, re-sent every 2 s
                log.info("run finished; last evaluated version %s", self.last_version)
                return
            self.stop_event.wait(0.05 if got is None else 0.0)

    def close(self) -> None:
        self.evaluation.close()
        for h in self._handles:
            h.close()  # type: ignore[attr-defined]
        self.bus.close()
        if self.run_lock is not None:
            self.run_lock.release()


check = check_common
"""The evaluator's settings check before its bus opens (a ValueError is a bad setting:
``python -m services.evaluator`` exits 2 with its message): only the common ones."""


def build(cfg: EvaluatorConfig) -> EvaluatorService:
    run_lock = RunLock(Path(cfg.runs_dir) / cfg.run, "evaluator")  # one evaluator per run
    bus = open_client_bus(cfg.connect, Security.load(cfg.security))
    svc = EvaluatorService(cfg, bus)
    svc.run_lock = run_lock
    svc.wire_up()
    log.info("evaluator %s: run %s, every %d updates, %d episodes per task", svc.ident, cfg.run,
             cfg.eval_period, cfg.episodes)
    return svc
