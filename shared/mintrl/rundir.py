"""What a run directory (``runs/<run>/``) holds, by name, and the learner's exit status.

``checkpoints/`` (learner), ``eval.jsonl`` (evaluator, one line per evaluation), ``run.json``
(the manifest ``mintrl experiment`` writes), ``logs/`` (``mintrl up``), and ``learner.json``: the
learner's state, written when it starts (``running``) and when it exits: ``finished`` (its env
step budget was reached) or ``stopped`` (a signal ended it first). A learner exits 0 either way,
as services do on SIGINT/SIGTERM; launchers read this file to tell the two apart. ``failed``: its
loop raised, and it saved its last good state before exiting 1.
"""

from __future__ import annotations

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
    """Replace ``path`` atomically (a reader never sees half a file)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(data, indent=1) + "\n")
    os.replace(tmp, path)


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
