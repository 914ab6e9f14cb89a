"""Atomic learner checkpoints: networks, optimisers, temperatures, replay, counters and RNG state.

A checkpoint is one file ``ckpt-<updates>.pt`` in ``runs/<run>/checkpoints/``, written to a
temporary file in the same directory, flushed and fsync'ed, then renamed over (``os.replace`` is
atomic on POSIX), and the directory fsync'ed. A crash mid-write leaves at most a ``*.tmp`` file,
which is ignored and cleaned; the newest complete checkpoint always loads. ``keep`` bounds how many
are kept.
"""

from __future__ import annotations

import errno
import os
import random
import re
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import torch

from mintrl.rundir import fsync_dir

_NAME = re.compile(r"^ckpt-(\d{12})\.pt$")


def rng_state() -> dict[str, Any]:
    """The global generators: torch's (and every CUDA device's, where the learner draws its
    update noise on a GPU), numpy's, Python's."""
    state = {"torch": torch.get_rng_state(), "numpy": np.random.get_state(),
             "python": random.getstate()}
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict[str, Any]) -> None:
    torch.set_rng_state(state["torch"])
    np.random.set_state(state["numpy"])
    random.setstate(state["python"])
    cuda = state.get("cuda")
    if cuda is not None and torch.cuda.is_available() and len(cuda) == torch.cuda.device_count():
        torch.cuda.set_rng_state_all(cuda)


def streamed(arrays: dict[str, np.ndarray]) -> dict[str, torch.Tensor]:
    """``arrays`` as tensors sharing their memory, for a payload: ``torch.save`` writes a
    tensor's storage straight to the file, while it pickles a numpy array into memory first
    (a full MT10 replay, 318 MB, took 2.4 GB more at the save's peak; ``bench checkpoint``).
    Loaded back they are tensors; ``np.asarray`` views them as arrays again."""
    return {k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in arrays.items()}


def save(directory: str | Path, updates: int, payload: dict[str, Any], keep: int = 3) -> Path:
    """Write ``payload`` (plus the global RNG states) atomically; returns the final path."""
    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    final = d / f"ckpt-{updates:012d}.pt"
    tmp = d / f".{final.name}.{os.getpid()}.tmp"
    try:
        with open(tmp, "wb") as f:
            sink = _Sink(f)
            try:
                torch.save({**payload, "rng": rng_state(), "format": 1}, sink)
            except RuntimeError as e:  # torch's writer turns the file's OSError into this
                if sink.error is None:
                    raise
                raise sink.error from e
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, final)
    except BaseException:  # a full disk: what was written goes, the earlier checkpoints stay
        tmp.unlink(missing_ok=True)
        raise
    fsync_dir(d)
    for old in list_checkpoints(d)[:-keep] if keep > 0 else []:
        old.unlink(missing_ok=True)
    return final


class _Sink:
    """A file for ``torch.save`` that keeps the ``OSError`` a write raised (a full disk):
    torch reports it as a ``RuntimeError`` about a zip position."""

    def __init__(self, f: Any) -> None:
        self.f, self.error = f, None

    def write(self, data: bytes) -> int:
        try:
            return self.f.write(data)
        except OSError as e:
            self.error = e
            raise

    def flush(self) -> None:
        self.f.flush()


def list_checkpoints(directory: str | Path) -> list[Path]:
    """Complete checkpoints, oldest first (temporary files excluded)."""
    d = Path(directory)
    if not d.is_dir():
        return []
    return sorted(p for p in d.iterdir() if _NAME.match(p.name))


def latest(directory: str | Path) -> Path | None:
    found = list_checkpoints(directory)
    return found[-1] if found else None


def load(path: str | Path, restore_rng: bool = True, mmap: bool = False) -> dict[str, Any]:
    """Load a checkpoint (restoring the global RNG states unless told not to). ``mmap``: its
    tensors map the file's pages (copy-on-write) instead of being read into memory first, so
    a caller that copies them where they go (the learner's replay) holds them once, not twice
    (``bench checkpoint``); keep nothing of such a payload but :func:`owned` copies."""
    try:
        check_records(path)
        payload = torch.load(path, map_location="cpu", weights_only=False, mmap=mmap)
    except UnreadableCheckpoint:
        raise
    except OSError as e:
        if e.errno in _PASSING:  # the file may be fine: no reason to set it aside
            raise
        raise UnreadableCheckpoint(f"{path}: cannot be read: {e}") from e
    except MemoryError:
        raise
    except Exception as e:  # torn, empty or foreign: torch raises many types, some without the path
        raise UnreadableCheckpoint(f"{path}: cannot be read: {type(e).__name__}: {e}") from e
    if not isinstance(payload, dict) or payload.get("format") != 1:
        raise UnreadableCheckpoint(f"{path}: not a mintrl checkpoint")
    if restore_rng:
        set_rng_state(payload["rng"])
    return payload


def check_records(path: str | Path) -> None:
    """Every record of the file against the CRC-32 written with it: ``torch.load`` checks none,
    so a byte flipped after the write (a failing disk, a copy gone wrong) loaded silently into
    replay or the networks. A damaged file is :class:`UnreadableCheckpoint` (set aside; the
    learner resumes from the one before). Reads the file once more (~2 GB/s from the page
    cache, ``bench checkpoint``)."""
    with zipfile.ZipFile(path) as z:
        bad = z.testzip()
    if bad is not None:
        raise UnreadableCheckpoint(f"{path}: its record {bad} fails its CRC-32: the file was "
                                   "damaged after it was written")


_PASSING = frozenset({errno.EIO, errno.EACCES, errno.EPERM, errno.EMFILE, errno.ENFILE,
                      errno.ENOMEM, errno.EAGAIN, errno.EINTR, errno.ESTALE, errno.ETIMEDOUT})
"""Errors of reading a file, not of its contents: a load failing so goes on as an OSError."""


class UnreadableCheckpoint(ValueError):  # noqa: N818 - it names the file, not an event
    """A checkpoint file that does not load: torn, empty, or not one of ours."""


def set_aside_names(directory: str | Path) -> list[str]:
    """The checkpoints :func:`set_aside` renamed in ``directory``."""
    d = Path(directory)
    return sorted(p.name for p in d.glob("unreadable-ckpt-*.pt")) if d.is_dir() else []


def set_aside(path: Path) -> Path:
    """Rename an unreadable checkpoint out of the listing (kept, for a look or to move back):
    left in place, it would stay the newest, and pruning would delete the good ones first."""
    aside = path.with_name(f"unreadable-{path.name}")
    os.replace(path, aside)
    fsync_dir(path.parent)
    return aside


def owned(tree: Any) -> Any:
    """``tree`` (dicts, lists, tuples) with each tensor copied into this process's memory: what
    to keep of a payload loaded with ``mmap``. A mapped tensor kept (an optimiser's moments:
    ``load_state_dict`` keeps those it is given) would hold the file's disk space after the
    checkpoint is pruned, until the process ends."""
    from torch.utils._pytree import tree_map

    return tree_map(lambda t: t.clone() if isinstance(t, torch.Tensor) else t, tree)


def clean_temporaries(directory: str | Path) -> int:
    """Remove leftovers of interrupted writes; returns how many."""
    d = Path(directory)
    n = 0
    for p in d.glob(".ckpt-*.tmp") if d.is_dir() else []:
        p.unlink(missing_ok=True)
        n += 1
    return n
