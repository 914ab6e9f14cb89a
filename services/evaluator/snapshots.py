"""Parameter snapshots: one file per evaluated params version, served on ``snapshots/<version>``.

Files are the params message bytes exactly as received (``runs/<run>/snapshots/<v>.msgpack``),
written atomically, so a snapshot is a valid ``params`` payload for any client.
"""

from __future__ import annotations

import os
import re
import time
from pathlib import Path

from mintrl import wire
from mintrl.rundir import write_atomic

_NAME = re.compile(r"^(\d{12}|[1-9]\d{12,})\.msgpack$")  # as path() names them


class SnapshotStore:
    def __init__(self, directory: str | Path, run: str, keep: int = 0) -> None:
        self.dir = Path(directory)
        self.dir.mkdir(parents=True, exist_ok=True)
        self.run = run
        self.keep = keep

    def path(self, version: int) -> Path:
        return self.dir / f"{version:012d}.msgpack"

    def save(self, version: int, payload: bytes) -> Path:
        final = self.path(version)
        write_atomic(final, payload, final.with_suffix(".tmp").name)
        if self.keep:
            for old in self.versions()[:-self.keep]:
                self.path(old).unlink(missing_ok=True)
        return final

    def set_aside_above(self, version: int) -> int:
        """Move the snapshots above ``version`` to ``abandoned-<time>/`` (kept, no longer
        served): a learner resumed from an older checkpoint abandoned them. Returns how many."""
        above = [v for v in self.versions() if v > version]
        if above:
            aside = self.dir / f"abandoned-{time.time_ns()}"
            aside.mkdir()
            for v in above:
                os.replace(self.path(v), aside / self.path(v).name)
        return len(above)

    def versions(self) -> list[int]:
        return sorted(int(m.group(1)) for p in self.dir.iterdir() if (m := _NAME.match(p.name)))

    def load(self, version: int) -> bytes | None:
        p = self.path(version)
        return p.read_bytes() if p.is_file() else None

    def serve(self, key: str, _payload: bytes) -> bytes | tuple[str, bytes | None] | None:
        """Queryable handler: ``snapshots/<version>`` gets that snapshot, ``snapshots/*`` the
        newest (replied on its concrete key); no reply when there is none."""
        if key == wire.snapshots_wildcard(self.run):
            versions = self.versions()
            if not versions:
                return None
            return wire.snapshot_key(self.run, versions[-1]), self.load(versions[-1])
        try:
            version = wire.parse_snapshot_key(self.run, key)
        except wire.WireError:
            return None
        return self.load(version)
