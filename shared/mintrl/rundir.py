"""What a run directory (``runs/<run>/``) holds, by name, and the learner's exit status.

``checkpoints/`` (learner), ``eval.jsonl`` (evaluator, one line per evaluation), ``run.json``
(the manifest ``mintrl experiment`` writes), ``logs/`` (``mintrl up``), and ``learner.json``: the
learner's state, written when it starts (``running``) and when it exits: ``finished`` (its env
step budget was reached) or ``stopped`` (a signal ended it first). A learner exits 0 either way,
as services do on SIGINT/SIGTERM; launchers read this file to tell the two apart. ``failed``: its
loop raised, and it saved its last good state before exiting 1.
"""

from __future__ import annotations

import errno
import json
import os
import time
from pathlib import Path
from typing import Any

MANIFEST = "run.json"
EVAL_LOG = "eval.jsonl"
LEARNER_STATUS = "learner.json"
STATES = ("running", "finished", "stopped", "failed")


def write_json(path: Path, data: dict[str, Any]) -> None:
    """Replace ``path`` atomically and durably (a reader never sees half a file, and after a
    power loss the file is the old one or the new one, never empty)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    write_atomic(path, (json.dumps(data, indent=1) + "\n").encode(), path.name + ".tmp")
    fsync_dir(path.parent)


def write_atomic(path: Path, data: bytes, tmp_name: str) -> None:
    """Write ``data`` to ``tmp_name`` beside ``path``, fsync, rename over ``path``; on failure
    (a full disk) the temporary file is removed and ``path`` is as it was."""
    tmp = path.with_name(tmp_name)
    try:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def fsync_dir(path: Path) -> None:
    """Make a rename or a new file in ``path`` durable."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def append_line(path: Path, line: str) -> None:
    """Append one line with a single O_APPEND write, so a crash never leaves half a line; a
    write cut short (a full disk) raises ``OSError``, and the next append starts on a new line
    after what it left, so one torn line never swallows the good line after it."""
    fd = os.open(path, os.O_RDWR | os.O_APPEND | os.O_CREAT, 0o644)
    try:
        data = (line + "\n").encode()
        size = os.fstat(fd).st_size
        if size and os.pread(fd, 1, size - 1) != b"\n":
            data = b"\n" + data
        written = os.write(fd, data)
        if written != len(data):
            raise OSError(f"{path}: {written} of {len(data)} bytes written")
    finally:
        os.close(fd)


class RunLock:
    """An exclusive lock on ``runs/<run>/`` for one role (``.learner.lock``): a second learner
    of the same run, started with other ports or on a fresh run twice, would write the same
    checkpoints and prune the other's. Released when the process ends, however it ends."""

    def __init__(self, run_dir: Path, role: str) -> None:
        import fcntl

        from mintrl.config import SettingError

        run_dir.mkdir(parents=True, exist_ok=True)
        self.path = run_dir / f".{role}.lock"
        self._fd: int | None = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(self._fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as e:
            if e.errno not in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                import logging  # a filesystem without locks (some network ones): run unlocked

                logging.getLogger("mintrl").warning("%s: no lock on this filesystem (%s): one "
                                                    "%s per run is not enforced", run_dir, e, role)
                return
            holder = os.pread(self._fd, 64, 0).decode(errors="replace").strip() or "?"
            os.close(self._fd)
            self._fd = None
            raise SettingError(f"{run_dir} is in use by another {role} (pid {holder}): one "
                               f"{role} per run; stop it first, or use another --run") from None
        os.ftruncate(self._fd, 0)
        os.pwrite(self._fd, f"{os.getpid()}\n".encode(), 0)

    def release(self) -> None:
        if self._fd is not None:
            os.close(self._fd)  # closing the descriptor drops the lock
            self._fd = None


def write_learner_status(run_dir: Path, state: str, updates: int, env_steps: int) -> None:
    if state not in STATES:
        raise ValueError(f"learner state must be one of {STATES}, got {state!r}")
    write_json(Path(run_dir) / LEARNER_STATUS, {"state": state, "updates": int(updates),
                                                "env_steps": int(env_steps), "time": time.time()})


def learner_state(run_dir: Path) -> str | None:
    """The learner's last written state, or None (no file, or not readable)."""
    try:
        state = json.loads((Path(run_dir) / LEARNER_STATUS).read_text()).get("state")
    except (OSError, ValueError, AttributeError):
        return None
    return state if state in STATES else None


def last_eval(path: Path) -> dict[str, Any] | None:
    """The newest complete line of an ``eval.jsonl`` (a line being appended is skipped), or
    None (no file, nothing complete yet)."""
    try:
        lines = Path(path).read_text().strip().splitlines()
    except OSError:
        return None
    for line in reversed(lines[-2:]):
        try:
            entry = json.loads(line)
        except ValueError:  # being appended right now
            continue
        return entry if isinstance(entry, dict) else None
    return None
