"""Storage faults: a full disk at a checkpoint, an unreadable checkpoint, a torn eval line, a
second process on one run. Nothing stored may be lost, and the services keep going or stop
with one clear message."""

import errno
import json
import threading
import time

import pytest

from mintrl import checkpoint, rundir, wire
from mintrl.config import SettingError
from tests.helpers import random_transitions, small_learner

RUN = "faults"


def _full_disk(monkeypatch, room=4096):
    """The checkpoint's file as on a full disk: ``room`` bytes reach it, then every write
    raises ENOSPC (torch's writer reports that as a RuntimeError, which the save turns back)."""
    class Full:
        def __init__(self, f):
            self.f = f

        def write(self, data):
            if self.f.tell() + len(data) > room:
                raise OSError(errno.ENOSPC, "No space left on device")
            return self.f.write(data)

        def flush(self):
            self.f.flush()

    real = checkpoint._Sink.__init__
    monkeypatch.setattr(checkpoint._Sink, "__init__", lambda self, f: real(self, Full(f)))


def _fed(learner, updates=3):
    for task in (0, 1):
        assert learner.ingest.handle(wire.transitions_key(RUN, task),
                                     random_transitions(RUN, task, 0))
    for _ in range(updates):
        assert learner.step()
    return learner


def test_a_full_disk_at_a_periodic_checkpoint_is_counted_and_the_learner_goes_on(
        tmp_path, monkeypatch):
    learner = _fed(small_learner(tmp_path, RUN, checkpoint_minutes=0.005))  # every 0.3 s
    good = learner.save_checkpoint()
    _full_disk(monkeypatch)
    failure: list[BaseException] = []

    def run():
        try:
            learner.run()
        except BaseException as e:  # noqa: BLE001 - kept for the assertion below
            failure.append(e)

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    failures = "mintrl_checkpoint_failures_total"
    deadline = time.monotonic() + 30
    while not learner.metrics.registry.get_sample_value(failures) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert learner.metrics.registry.get_sample_value(failures) == 1  # retried a minute later
    time.sleep(0.5)
    assert thread.is_alive() and not failure  # it goes on
    ckpts = learner.checkpoint_dir
    assert checkpoint.list_checkpoints(ckpts) == [good]  # the earlier one kept
    assert not list(ckpts.glob(".*.tmp"))  # and nothing half-written left
    # the last checkpoint, on stop, fails too: that is a failure, and learner.json says so
    learner.stop_event.set()
    thread.join(30)
    learner.close()
    assert failure and isinstance(failure[0], OSError)
    assert rundir.learner_state(learner.run_dir) == "failed"
    assert checkpoint.list_checkpoints(ckpts) == [good]


def test_an_unreadable_newest_checkpoint_is_set_aside_and_the_one_before_resumes(tmp_path):
    learner = _fed(small_learner(tmp_path, RUN))
    learner.save_checkpoint()
    learner.close()
    ckpts = learner.checkpoint_dir
    (ckpts / "ckpt-000000000099.pt").write_bytes(b"torn")  # a newer file that does not load
    resumed = small_learner(tmp_path, RUN)
    assert resumed.restore() and resumed.state.updates == 3
    assert sorted(p.name for p in ckpts.iterdir()) == [
        "ckpt-000000000003.pt", "unreadable-ckpt-000000000099.pt"]
    resumed.close()
    # with nothing readable left: one message, and the files kept
    (ckpts / "ckpt-000000000003.pt").write_bytes(b"")
    with pytest.raises(SettingError, match="no checkpoint of run faults reads"):
        small_learner(tmp_path, RUN).restore()
    assert sorted(p.name for p in ckpts.iterdir()) == [
        "unreadable-ckpt-000000000003.pt", "unreadable-ckpt-000000000099.pt"]
    # and so on every later --resume: never a quiet start from nothing
    with pytest.raises(SettingError, match="unreadable-ckpt-000000000003.pt, unreadable-ckpt"):
        small_learner(tmp_path, RUN).restore()


@pytest.mark.parametrize("damage", ["no replay", "nan network", "bad positions", "no field"])
def test_a_checkpoint_that_reads_but_holds_no_run_is_set_aside(tmp_path, damage):
    """A file that loads but lacks a key, holds non-finite networks or a replay that is not
    the run's: before, the learner failed on it, was restarted on the same file eight times,
    and the run ended. Now it is set aside like an unreadable one and the one before resumes."""
    import torch

    learner = _fed(small_learner(tmp_path, RUN))
    learner.save_checkpoint()
    learner.close()
    payload = checkpoint.load(learner.checkpoint_dir / "ckpt-000000000003.pt")
    if damage == "no replay":
        del payload["replay"]
    elif damage == "nan network":
        name = next(k for k, v in payload["sac"]["nets"].items() if v.is_floating_point())
        payload["sac"]["nets"][name] = torch.full_like(payload["sac"]["nets"][name], float("nan"))
    elif damage == "bad positions":
        payload["replay"]["pos"] = payload["replay"]["pos"] + 10**9
    else:
        payload["replay"]["data"].pop("reward")
    checkpoint.save(learner.checkpoint_dir, 9, payload)
    resumed = small_learner(tmp_path, RUN)
    assert resumed.restore() and resumed.state.updates == 3
    assert sorted(p.name for p in learner.checkpoint_dir.iterdir()) == [
        "ckpt-000000000003.pt", "unreadable-ckpt-000000000009.pt"]
    assert resumed.replay.size.tolist() == learner.replay.size.tolist()
    resumed.close()


def _flip_a_byte_of_the_largest_record(path) -> str:
    """One bit of the largest record's data flipped in place (the zip's CRC-32 kept)."""
    import struct
    import zipfile

    with zipfile.ZipFile(path) as z:
        info = max(z.infolist(), key=lambda i: i.file_size)
    raw = bytearray(path.read_bytes())
    name_len, extra_len = struct.unpack("<HH", raw[info.header_offset + 26:info.header_offset + 30])
    raw[info.header_offset + 30 + name_len + extra_len + info.file_size // 2] ^= 0x04
    path.write_bytes(bytes(raw))
    return info.filename


def test_a_checkpoint_damaged_after_it_was_written_is_set_aside(tmp_path):
    """A bit flipped on disk in a replay row (or a network): torch.load checks no CRC, so it
    loaded silently. Every record is now checked against the CRC-32 written with it."""
    learner = _fed(small_learner(tmp_path, RUN))
    learner.save_checkpoint()
    learner.close()
    good = learner.checkpoint_dir / "ckpt-000000000003.pt"
    newer = learner.checkpoint_dir / "ckpt-000000000009.pt"
    newer.write_bytes(good.read_bytes())
    record = _flip_a_byte_of_the_largest_record(newer)
    with pytest.raises(checkpoint.UnreadableCheckpoint, match=f"{record} fails its CRC-32"):
        checkpoint.load(newer, restore_rng=False)
    resumed = small_learner(tmp_path, RUN)
    assert resumed.restore() and resumed.state.updates == 3
    assert sorted(p.name for p in learner.checkpoint_dir.iterdir()) == [
        "ckpt-000000000003.pt", "unreadable-ckpt-000000000009.pt"]
    resumed.close()


def test_a_good_checkpoint_whose_load_runs_out_of_memory_is_not_set_aside(tmp_path, monkeypatch):
    """Memory short while the state loads (a RuntimeError, as torch's allocators raise) is a
    passing reason: the error goes on (exit 1, restarted) and the checkpoint stays, where a
    rule catching every load error would have set aside every good checkpoint in turn."""
    from mintrl.replay import TaskReplay

    learner = _fed(small_learner(tmp_path, RUN))
    path = learner.save_checkpoint()
    learner.close()

    def short(*a, **k):
        raise RuntimeError("DefaultCPUAllocator: can't allocate memory")
    monkeypatch.setattr(TaskReplay, "load_state_dict", short)
    with pytest.raises(RuntimeError, match="allocate memory"):
        small_learner(tmp_path, RUN).restore()
    assert checkpoint.list_checkpoints(learner.checkpoint_dir) == [path]


def test_a_checkpoint_that_fails_to_read_for_a_passing_reason_is_not_set_aside(
        tmp_path, monkeypatch):
    """EIO, EACCES, too many open files: the file may be fine. The error goes on (the learner
    exits 1 and is restarted) and the file stays where it is."""
    learner = _fed(small_learner(tmp_path, RUN))
    path = learner.save_checkpoint()
    learner.close()

    def failing(*a, **k):
        raise OSError(errno.EIO, "Input/output error")
    monkeypatch.setattr(checkpoint.torch, "load", failing)
    with pytest.raises(OSError, match="Input/output error"):
        small_learner(tmp_path, RUN).restore()
    assert checkpoint.list_checkpoints(learner.checkpoint_dir) == [path]


def test_a_torn_eval_line_does_not_swallow_the_next(tmp_path, monkeypatch):
    path = tmp_path / "eval.jsonl"
    rundir.append_line(path, json.dumps({"version": 1}))
    with open(path, "ab") as f:
        f.write(b'{"versi')  # what a write cut short by a full disk leaves
    rundir.append_line(path, json.dumps({"version": 3}))
    assert rundir.last_eval(path) == {"version": 3}
    assert path.read_text().splitlines()[-1] == '{"version": 3}'
    monkeypatch.setattr(rundir.os, "write", lambda fd, data: len(data) - 4)
    with pytest.raises(OSError, match="of 15 bytes written"):
        rundir.append_line(path, json.dumps({"version": 4}))


def test_one_process_per_role_and_run(tmp_path):
    first = rundir.RunLock(tmp_path / "r", "learner")
    with pytest.raises(SettingError, match="is in use by another learner"):
        rundir.RunLock(tmp_path / "r", "learner")
    rundir.RunLock(tmp_path / "r", "evaluator").release()  # another role: its own lock
    first.release()
    rundir.RunLock(tmp_path / "r", "learner").release()  # free again


def test_an_evaluation_is_kept_when_its_snapshot_cannot_be_written(tmp_path, monkeypatch):
    from services.evaluator.snapshots import SnapshotStore
    from tests.test_evaluator import RUN as EVAL_RUN
    from tests.test_evaluator import _evaluated, _params, _running_evaluator

    def full(self, version, payload):
        raise OSError(errno.ENOSPC, "No space left on device")
    monkeypatch.setattr(SnapshotStore, "save", full)
    ev, _control, params, nets, thread = _running_evaluator(tmp_path, eval_period=5)
    try:
        params.put(_params(nets, 10))
        assert _evaluated(ev, 10) and thread.is_alive()
        assert rundir.last_eval(tmp_path / EVAL_RUN / rundir.EVAL_LOG)["version"] == 10
    finally:
        ev.stop_event.set()
        thread.join(10)
        ev.close()


def test_a_control_put_that_fails_is_skipped_and_the_last_checkpoint_still_written(tmp_path):
    """The bus refusing a control publish (a closing session) ended the learner's loop, and
    the same failure in the drain before the last checkpoint skipped that checkpoint: the
    updates and transitions since the one before were lost."""
    from mintrl.busapi import BusError

    learner = _fed(small_learner(tmp_path, RUN))
    real, calls = learner.control_pub.put, []

    def failing(payload):
        calls.append(len(payload))
        if len(calls) % 2:
            raise BusError("session closed")
        real(payload)

    learner.control_pub.put = failing
    thread = threading.Thread(target=learner.run, daemon=True)
    thread.start()
    time.sleep(1.0)
    assert thread.is_alive()
    learner.stop_event.set()
    thread.join(30)
    learner.close()
    assert len(calls) >= 2 and rundir.learner_state(learner.run_dir) == "stopped"
    assert checkpoint.list_checkpoints(learner.checkpoint_dir)  # the last one, on stop
