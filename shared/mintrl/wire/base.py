"""Protocol constants, limits, :class:`WireError` and the name patterns shared by the wire modules."""

from __future__ import annotations

import re
from typing import Any

import numpy as np

PROTOCOL_VERSION = 1
MAX_CHUNK = 10_000                      # rows per transitions message
MAX_DIM = 4096                          # obs_dim, act_dim, goal_dim
MAX_TASKS = 65_536                      # entries of allowance / assign tasks / eval maps
MAX_VALUE = 1e6                         # |obs|, |next_obs|, |reward|, |goal| of a transition
MAX_NDIM = 8                            # dimensions of one array
MAX_NAME_LEN = 256                      # suite, task, tensor and extras names
MAX_TRANSITIONS_BYTES = 64 * 1024**2    # one transitions payload
MAX_PARAMS_BYTES = 512 * 1024**2        # one params (or snapshot) payload
MAX_MESSAGE_BYTES = 4 * 1024**2         # control, eval, assign_request, assign
_MAX_STR = 65_536                       # any msgpack string
_MAX_CONTAINER = 2 * MAX_TASKS          # any msgpack array or map
MAX_OBJECTS = 8 * MAX_TASKS             # msgpack objects in one payload (a map's entry: two)
MAX_TRANSITIONS_CONTAINER = 1024        # entries of any array or map in a transitions payload

REASONS = frozenset({"decode", "version", "kind", "field", "dtype", "shape", "nonfinite", "range",
                     "unknown_task", "key_mismatch", "too_large"})
DTYPES: dict[str, np.dtype[Any]] = {
    "float32": np.dtype("<f4"), "bool": np.dtype("|b1"), "int64": np.dtype("<i8"),
}
_F32, _BOOL = DTYPES["float32"], DTYPES["bool"]
_RUN_RE = re.compile(r"[A-Za-z0-9_-]{1,64}")
_IDENT_RE = re.compile(r"[A-Za-z0-9_.-]{1,128}")
_INT_RE = re.compile(r"0|[1-9][0-9]{0,17}")
STATES = ("run", "stop")
REWARD_VERSIONS = ("v1", "v2")  # Meta-World reward functions (assign.reward_version)


class WireError(ValueError):
    """A message or key that breaks the protocol. ``reason`` is one of :data:`REASONS`.
    ``stream``: a transitions chunk refused past its header (its run, task and key checked),
    its ``(actor, task, seq, epoch)``."""

    stream: tuple[str, int, int, int] | None = None

    def __init__(self, reason: str, detail: str) -> None:
        if reason not in REASONS:
            raise ValueError(f"unknown WireError reason {reason!r}")
        super().__init__(reason, detail)
        self.reason = reason
        self.detail = detail

    def __str__(self) -> str:
        return f"{self.reason}: {self.detail}"


def _short(value: object) -> str:
    """A bounded description of an untrusted value (never the repr of a huge payload)."""
    if isinstance(value, (bytes, bytearray, list, dict)):
        return f"<{type(value).__name__} of length {len(value)}>"
    text = repr(value[:80] if isinstance(value, str) else value)
    return text if len(text) <= 80 else text[:77] + "..."
