"""The learner's checkpoints: what one holds, writing it (periodic ones survive a full disk),
and resuming from the newest one that reads (an unreadable one is set aside, not retried)."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import TYPE_CHECKING

import torch

from mintrl import checkpoint, heap
from mintrl.config import SettingError, as_dict
from services.learner.publisher import repeating
from services.learner.resume import check_same_run

if TYPE_CHECKING:
    from services.learner.service import LearnerService

log = logging.getLogger("mintrl.learner")
RETRY_S = 60.0  # a periodic checkpoint that failed is tried again this soon


def save(svc: LearnerService) -> Path:
    svc.settle(whole=True)  # a checkpoint holds a state that passed the guard, all of it
    with svc.lock:
        replay_state = svc.replay.state_dict()
        ingest_state = svc.ingest.state_dict()
    replay_state["data"] = checkpoint.streamed(replay_state["data"])  # not pickled in memory
    path = checkpoint.save(svc.checkpoint_dir, svc.state.updates, {
        "sac": svc.state.state_dict(), "replay": replay_state, "ingest": ingest_state,
        "version": svc.version, "schedule": svc.schedule.rng.bit_generator.state,
        "config": as_dict(svc.cfg), "task_names": list(svc.suite.names),
        "sac_config": as_dict(svc.sac_cfg)}, keep=svc.cfg.checkpoint_keep)
    del replay_state
    heap.trim()  # the copy's memory back to the system (this learner keeps freed memory)
    svc.metrics.checkpoints.inc()
    log.info("checkpoint %s (%d updates, %d transitions)", path.name, svc.state.updates,
             int(svc.ingest.received.sum()))
    return path


def periodic(svc: LearnerService, control_period_s: float) -> bool:
    """A periodic checkpoint; False when it could not be written (a full disk, a lost
    mount): logged and counted, and the learner goes on with what it holds (the earlier
    checkpoints are kept; :data:`RETRY_S` later it tries again)."""
    try:
        # a full replay's checkpoint takes seconds; actors stop on a 3 s old control
        with repeating(svc.publish_control, control_period_s):
            save(svc)
        return True
    except OSError as e:
        svc.metrics.checkpoint_failures.inc()
        log.error("checkpoint at update %d not written (%s); the earlier ones are kept, "
                  "trying again in %.0f s", svc.state.updates, e, RETRY_S)
        return False


class NotARunError(ValueError):
    """A checkpoint that reads but does not hold a run: set aside like an unreadable one."""


def _check_form(payload: dict) -> None:
    """A :class:`NotARunError` unless ``payload`` has the parts a restore reads."""
    missing = [k for k in ("sac", "replay", "ingest", "version") if k not in payload]
    if missing:
        raise NotARunError(f"it has no {', '.join(missing)}")
    sac, replay, ingest = payload["sac"], payload["replay"], payload["ingest"]
    if not (isinstance(sac, dict) and isinstance(sac.get("nets"), dict)
            and isinstance(replay, dict) and isinstance(ingest, dict) and "received" in ingest):
        raise NotARunError("its state is not a learner's")


def _check_contents(svc: LearnerService, payload: dict) -> None:
    """A :class:`NotARunError` unless the networks of ``payload`` (of this run's settings) hold
    finite values and its replay this run's fields and sizes; nothing is changed. Checked
    before anything loads: a load that fails for a passing reason (memory short) must not set
    aside a good checkpoint, and a bad file must not leave half of itself in the learner.
    Before, such a file failed the learner, which was restarted on it eight times, and the
    run ended."""
    sac, replay = payload["sac"], payload["replay"]
    if not all(bool(torch.isfinite(t).all()) for t in sac["nets"].values()
               if isinstance(t, torch.Tensor) and t.is_floating_point()):
        raise NotARunError("its networks hold non-finite values")
    try:
        svc.replay.check_state(replay)
    except (KeyError, ValueError) as e:
        raise NotARunError(str(e)) from e


def restore(svc: LearnerService) -> bool:
    """Resume from the newest checkpoint that reads; False when there is none. One that does
    not read is set aside (``unreadable-ckpt-*.pt``) and the one before it tried; when none
    reads, a :class:`SettingError` (the run needs a person: restarting cannot mend it). A
    checkpoint of other settings is a ``ResumeError`` at once (resume.py)."""
    checkpoint.clean_temporaries(svc.checkpoint_dir)
    while (path := checkpoint.latest(svc.checkpoint_dir)) is not None:
        try:
            payload = checkpoint.load(path, mmap=True)  # replay rows copied from its pages
        except checkpoint.UnreadableCheckpoint as e:
            log.error("%s; set aside as %s, trying the one before it", e,
                      checkpoint.set_aside(path).name)
            continue
        try:
            _check_form(payload)
            # another run's (other settings): a ResumeError, and the file stays where it is
            check_same_run(path, payload, svc.cfg, svc.suite.names, svc.sac_cfg, svc.replay.spec)
            _check_contents(svc, payload)
        except NotARunError as e:  # it read, but holds no run: as unreadable
            log.error("%s does not hold a run (%s); set aside as %s, trying the one before it",
                      path.name, str(e)[:300], checkpoint.set_aside(path).name)
            continue
        svc.state.load_state_dict(checkpoint.owned(payload["sac"]))
        svc.replay.load_state_dict(payload["replay"])
        svc.ingest.load_state_dict(payload["ingest"])
        svc.version = int(payload["version"])
        if "schedule" in payload:  # which buckets the next updates sample (goal suites)
            svc.schedule.rng.bit_generator.state = payload["schedule"]
        log.info("resumed from %s: %d updates, replay %s", path.name, svc.state.updates,
                 svc.replay.size.tolist())
        return True
    aside = checkpoint.set_aside_names(svc.checkpoint_dir)  # now, or by an earlier start
    if aside:  # resuming must not quietly start the run again from nothing
        raise SettingError(f"no checkpoint of run {svc.cfg.run} reads ({', '.join(aside)} set "
                           f"aside in {svc.checkpoint_dir}): move one back, or start afresh "
                           "under another --run")
    log.info("no checkpoint in %s: starting fresh", svc.checkpoint_dir)
    return False
