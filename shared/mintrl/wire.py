"""Wire protocol v1 (a contract; see ``docs/protocol.md``): keys, messages, encode/decode, checks.

Every payload is a msgpack map with ``"v": 1`` and ``"kind"``. Decoders check sizes *before*
anything is allocated in proportion to a size the sender claims, and raise only :class:`WireError`
whose ``reason`` (a fixed vocabulary, :data:`REASONS`) is the ``reason`` label of
``mintrl_messages_rejected_total``. Decoded arrays are read-only numpy views over the payload's
bytes: whoever keeps them (replay ingest) copies them into its own storage.
"""

from __future__ import annotations

import math
import re
import threading
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, ClassVar, NamedTuple, NoReturn

import msgpack
import numpy as np

PROTOCOL_VERSION = 1
MAX_CHUNK = 10_000                      # rows per transitions message
MAX_DIM = 4096                          # obs_dim, act_dim, goal_dim
MAX_TASKS = 65_536                      # entries of allowance / assign tasks / eval maps
MAX_NDIM = 8                            # dimensions of one array
MAX_NAME_LEN = 256                      # suite, task, tensor and extras names
MAX_TRANSITIONS_BYTES = 64 * 1024**2    # one transitions payload
MAX_PARAMS_BYTES = 512 * 1024**2        # one params (or snapshot) payload
MAX_MESSAGE_BYTES = 4 * 1024**2         # control, eval, assign_request, assign
_MAX_STR = 65_536                       # any msgpack string
_MAX_CONTAINER = 2 * MAX_TASKS          # any msgpack array or map

REASONS = frozenset({"decode", "version", "kind", "field", "dtype", "shape", "nonfinite",
                     "unknown_task", "key_mismatch", "too_large"})
DTYPES: dict[str, np.dtype[Any]] = {
    "float32": np.dtype("<f4"), "bool": np.dtype("|b1"), "int64": np.dtype("<i8"),
}
_F32, _BOOL = DTYPES["float32"], DTYPES["bool"]
_RUN_RE = re.compile(r"[A-Za-z0-9_-]{1,64}")
_IDENT_RE = re.compile(r"[A-Za-z0-9_.-]{1,128}")
_INT_RE = re.compile(r"0|[1-9][0-9]{0,17}")
STATES = ("run", "stop")


class WireError(ValueError):
    """A message or key that breaks the protocol. ``reason`` is one of :data:`REASONS`."""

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


# ---------------------------------------------------------------------------- key expressions

def check_run(run: str) -> str:
    """Return ``run`` if it matches ``[A-Za-z0-9_-]{1,64}``, else raise ValueError naming it."""
    if not isinstance(run, str) or not _RUN_RE.fullmatch(run):
        raise ValueError(f"invalid run name {_short(run)}: must match [A-Za-z0-9_-]{{1,64}}")
    return run


def check_ident(ident: str, what: str = "identifier") -> str:
    """Return ``ident`` if it matches ``[A-Za-z0-9_.-]{1,128}`` (roles, actor ids)."""
    if not isinstance(ident, str) or not _IDENT_RE.fullmatch(ident):
        raise ValueError(f"invalid {what} {_short(ident)}: must match [A-Za-z0-9_.-]{{1,128}}")
    return ident


def _check_index(value: int, what: str) -> int:
    if type(value) is not int or value < 0:
        raise ValueError(f"invalid {what} {_short(value)}: must be a non-negative int")
    return value


def run_prefix(run: str) -> str:
    return f"mintrl/{check_run(run)}"


def transitions_key(run: str, task: int) -> str:
    return f"{run_prefix(run)}/transitions/{_check_index(task, 'task')}"


def transitions_wildcard(run: str) -> str:
    return f"{run_prefix(run)}/transitions/*"


def params_key(run: str) -> str:
    return f"{run_prefix(run)}/params"


def control_key(run: str) -> str:
    return f"{run_prefix(run)}/control"


def eval_key(run: str) -> str:
    return f"{run_prefix(run)}/eval"


def assign_key(run: str) -> str:
    return f"{run_prefix(run)}/assign"


def snapshot_key(run: str, version: int) -> str:
    return f"{run_prefix(run)}/snapshots/{_check_index(version, 'version')}"


def snapshots_wildcard(run: str) -> str:
    return f"{run_prefix(run)}/snapshots/*"


def alive_key(run: str, role: str, ident: str) -> str:
    return f"{run_prefix(run)}/alive/{check_ident(role, 'role')}/{check_ident(ident)}"


def alive_wildcard(run: str, role: str | None = None) -> str:
    if role is None:
        return f"{run_prefix(run)}/alive/**"
    return f"{run_prefix(run)}/alive/{check_ident(role, 'role')}/*"


def _parse_tail(run: str, key: str, middle: str) -> str:
    prefix = f"{run_prefix(run)}/{middle}/"
    if not isinstance(key, str) or not key.startswith(prefix):
        raise WireError("key_mismatch", f"key {_short(key)} is not under {prefix}")
    return key[len(prefix):]


def _parse_int_tail(run: str, key: str, middle: str) -> int:
    tail = _parse_tail(run, key, middle)
    if not _INT_RE.fullmatch(tail):
        raise WireError("key_mismatch", f"key {_short(key)} does not end in an integer")
    return int(tail)


def parse_transitions_key(run: str, key: str) -> int:
    """The ``<task>`` of ``mintrl/<run>/transitions/<task>``; WireError("key_mismatch") if not."""
    return _parse_int_tail(run, key, "transitions")


def parse_snapshot_key(run: str, key: str) -> int:
    """The ``<version>`` of ``mintrl/<run>/snapshots/<version>``."""
    return _parse_int_tail(run, key, "snapshots")


def parse_alive_key(run: str, key: str) -> tuple[str, str]:
    """``(role, ident)`` of ``mintrl/<run>/alive/<role>/<ident>``."""
    parts = _parse_tail(run, key, "alive").split("/")
    if len(parts) != 2 or not all(_IDENT_RE.fullmatch(p) for p in parts):
        raise WireError("key_mismatch", f"key {_short(key)} is not alive/<role>/<id>")
    return parts[0], parts[1]


# ---------------------------------------------------------------------------- decoding helpers

def _unpack(payload: bytes, kind: str, limit: int) -> dict[str, Any]:
    """msgpack-decode a v1 map of ``kind``, bounded by ``limit`` bytes."""
    if not isinstance(payload, (bytes, bytearray, memoryview)):
        raise WireError("decode", f"payload is {type(payload).__name__}, not bytes")
    if len(payload) > limit:
        raise WireError("too_large", f"{len(payload)} bytes > {limit}")
    try:
        m = msgpack.unpackb(payload, max_bin_len=limit, max_str_len=_MAX_STR,
                            max_array_len=_MAX_CONTAINER, max_map_len=_MAX_CONTAINER,
                            max_ext_len=0)
    except Exception as exc:  # msgpack raises several types (ValueError, StackError, ...)
        raise WireError("decode", f"{type(exc).__name__}: {_short(str(exc))}") from None
    if type(m) is not dict:
        raise WireError("decode", f"payload is a {type(m).__name__}, not a map")
    v = m.get("v")
    if type(v) is not int or v != PROTOCOL_VERSION:
        raise WireError("version", f"v={_short(v)}, expected {PROTOCOL_VERSION}")
    if m.get("kind") != kind:
        raise WireError("kind", f"kind={_short(m.get('kind'))}, expected {kind!r}")
    return m


def _get(m: dict[str, Any], name: str) -> Any:
    try:
        return m[name]
    except KeyError:
        raise WireError("field", f"missing field {name!r}") from None


def _uint(m: dict[str, Any], name: str, lo: int = 0, hi: int | None = None) -> int:
    v = _get(m, name)
    if type(v) is not int or v < lo or (hi is not None and v > hi):
        bound = f"[{lo}, {hi}]" if hi is not None else f">= {lo}"
        raise WireError("field", f"{name}={_short(v)}: must be an integer {bound}")
    return v


def _text(m: dict[str, Any], name: str, pattern: re.Pattern[str] | None = None,
          max_len: int = MAX_NAME_LEN) -> str:
    v = _get(m, name)
    if type(v) is not str or len(v) > max_len or (pattern is not None and not pattern.fullmatch(v)):
        raise WireError("field", f"{name}={_short(v)}: must be a string" +
                        (f" matching {pattern.pattern}" if pattern else f" of <= {max_len} chars"))
    return v


def _finite(v: Any, name: str) -> float:
    if type(v) is not float and type(v) is not int:
        raise WireError("field", f"{name}={_short(v)}: must be a number")
    if not math.isfinite(v):
        raise WireError("nonfinite", f"{name}={v!r}")
    return float(v)


def _str_map(m: dict[str, Any], name: str) -> dict[str, Any]:
    v = _get(m, name)
    if type(v) is not dict or not all(type(k) is str and len(k) <= MAX_NAME_LEN for k in v):
        raise WireError("field", f"{name}: must be a map with string keys")
    return v


def _number_map(m: dict[str, Any], name: str, unit_interval: bool = False) -> dict[str, float]:
    out = {k: _finite(x, f"{name}[{k!r}]") for k, x in _str_map(m, name).items()}
    if unit_interval and not all(0.0 <= x <= 1.0 for x in out.values()):
        raise WireError("field", f"{name}: values must lie in [0, 1]")
    return out


# ---------------------------------------------------------------------------- array codec

def encode_array(a: Any, dtype: str | None = None) -> dict[str, Any]:
    """``{"dtype", "shape", "data"}`` of ``a`` (C order, little-endian). Without ``dtype``,
    floats become float32, integers int64, bools bool."""
    arr = np.asarray(a)
    if dtype is None:
        kind = arr.dtype.kind
        dtype = "bool" if kind == "b" else "int64" if kind in "iu" else "float32"
        if kind not in "biuf":
            raise ValueError(f"cannot encode dtype {arr.dtype} (float32, bool, int64 only)")
    arr = np.asarray(arr, dtype=DTYPES[dtype], order="C")  # keeps 0-d (ascontiguousarray won't)
    return {"dtype": dtype, "shape": list(arr.shape), "data": arr.tobytes()}


def _spec(obj: Any, name: str) -> tuple[Any, Any, bytes]:
    if type(obj) is not dict:
        raise WireError("field", f"{name}: must be an array map")
    data = obj.get("data")
    if type(data) is not bytes:
        raise WireError("field", f"{name}.data: must be bytes")
    shape = obj.get("shape")
    if type(shape) is not list or len(shape) > MAX_NDIM or any(type(d) is not int for d in shape):
        raise WireError("field", f"{name}.shape: must be a list of <= {MAX_NDIM} integers")
    return obj.get("dtype"), shape, data


def _view(data: bytes, dt: np.dtype[Any], shape: Sequence[int], name: str) -> np.ndarray:
    """A read-only array over ``data`` after checking its length and values."""
    count = math.prod(shape)
    if len(data) != count * dt.itemsize:
        raise WireError("shape", f"{name}: {len(data)} data bytes for shape {list(shape)}")
    arr = np.frombuffer(data, dtype=dt).reshape(shape)
    if dt is _F32:
        if not np.isfinite(arr).all():
            raise WireError("nonfinite", f"{name} contains NaN or infinity")
    elif dt is _BOOL and data.translate(None, b"\x00\x01"):
        raise WireError("dtype", f"{name}: bool bytes must be 0 or 1")
    return arr


def decode_array(obj: Any, name: str = "array") -> np.ndarray:
    """Decode an array map of any shape (float arrays must be finite); read-only."""
    dtype, shape, data = _spec(obj, name)
    dt = DTYPES.get(dtype) if type(dtype) is str else None
    if dt is None:
        raise WireError("dtype", f"{name}.dtype={_short(dtype)}: one of {sorted(DTYPES)}")
    if any(d < 0 for d in shape):
        raise WireError("shape", f"{name}.shape={_short(shape)}: negative dimension")
    return _view(data, dt, tuple(shape), name)


def _fixed(m: dict[str, Any], name: str, dtype: str, shape: list[int]) -> np.ndarray:
    """Decode field ``name`` that must have exactly ``dtype`` and a 1-d or 2-d ``shape``."""
    obj = m.get(name)
    if type(obj) is dict:  # the fast path: one test per property; _reject explains failures
        data, wshape = obj.get("data"), obj.get("shape")
        if (type(data) is bytes and obj.get("dtype") == dtype and type(wshape) is list
                and wshape == shape and type(wshape[0]) is int and type(wshape[-1]) is int):
            return _view(data, DTYPES[dtype], shape, name)
    _reject(obj, name, dtype, shape)


def _reject(obj: Any, name: str, dtype: str, shape: list[int]) -> NoReturn:
    if obj is None:
        raise WireError("field", f"missing field {name!r}")
    wdtype, wshape, _ = _spec(obj, name)
    if wdtype != dtype:
        raise WireError("dtype", f"{name}.dtype={_short(wdtype)}, expected {dtype!r}")
    raise WireError("shape", f"{name}.shape={_short(wshape)}, expected {shape}")


def _rows(m: dict[str, Any]) -> int:
    """The chunk length ``n``: the first dimension of ``obs``, checked against the limits."""
    _, shape, _ = _spec(_get(m, "obs"), "obs")
    if len(shape) != 2:
        raise WireError("shape", f"obs.shape={_short(shape)}: must be [n, obs_dim]")
    n = shape[0]
    if n > MAX_CHUNK:
        raise WireError("too_large", f"n={n} rows > {MAX_CHUNK}")
    if n < 1:
        raise WireError("shape", f"n={n} rows: at least 1")
    return n


# ---------------------------------------------------------------------------- messages

_local = threading.local()


def _pack(body: dict[str, Any]) -> bytes:
    """msgpack with one reused Packer per thread (10x faster than packb for big payloads)."""
    packer = getattr(_local, "packer", None)
    if packer is None:
        packer = _local.packer = msgpack.Packer(use_bin_type=True)
    try:
        return packer.pack(body)
    except BaseException:
        packer.reset()
        raise


@dataclass(frozen=True, eq=False, slots=True)
class Transitions:
    """A chunk of ``n`` consecutive env steps of one task by one actor (``transitions/<task>``)."""

    KIND: ClassVar[str] = "transitions"
    ARRAYS: ClassVar[tuple[str, ...]] = ("obs", "action", "reward", "next_obs", "terminated",
                                         "truncated", "success", "goal")
    run: str
    actor: str
    task: int
    seq: int              # per (actor, task): +1 per message, starting anywhere >= 0
    policy_version: int   # params version the actions were sampled with
    obs: np.ndarray       # [n, obs_dim] float32
    action: np.ndarray    # [n, act_dim] float32
    reward: np.ndarray    # [n] float32
    next_obs: np.ndarray  # [n, obs_dim] float32
    terminated: np.ndarray  # [n] bool
    truncated: np.ndarray   # [n] bool
    success: np.ndarray     # [n] bool
    goal: np.ndarray | None = None  # [n, goal_dim] float32

    @property
    def n(self) -> int:
        return int(self.obs.shape[0])

    def encode(self) -> bytes:
        body: dict[str, Any] = {
            "v": PROTOCOL_VERSION, "kind": self.KIND, "run": check_run(self.run),
            "actor": check_ident(self.actor, "actor"), "task": _check_index(self.task, "task"),
            "seq": _check_index(self.seq, "seq"),
            "policy_version": _check_index(self.policy_version, "policy_version"),
        }
        for name in self.ARRAYS:
            value = getattr(self, name)
            if value is not None:
                flag = name in ("terminated", "truncated", "success")
                body[name] = encode_array(value, "bool" if flag else "float32")
        n = body["obs"]["shape"][0] if len(body["obs"]["shape"]) == 2 else -1
        for name in (a for a in self.ARRAYS if a in body):
            shape = body[name]["shape"]
            if not 1 <= n <= MAX_CHUNK or len(shape) != 1 + (name in _MATRICES) or shape[0] != n:
                raise ValueError(f"Transitions.{name}: shape {shape} inconsistent with n={n}")
        return _pack(body)


_MATRICES = frozenset({"obs", "action", "next_obs", "goal"})


def decode_transitions(payload: bytes, *, key_task: int | None, num_tasks: int, obs_dim: int,
                       act_dim: int, goal_dim: int | None = None,
                       run: str | None = None) -> Transitions:
    """Decode and fully check a ``transitions`` payload received on ``transitions/<key_task>``."""
    m = _unpack(payload, Transitions.KIND, MAX_TRANSITIONS_BYTES)
    task = _uint(m, "task")
    if task >= num_tasks:
        raise WireError("unknown_task", f"task={task}, suite has {num_tasks}")
    if key_task is not None and task != key_task:
        raise WireError("key_mismatch", f"payload task={task} on key task {key_task}")
    run_ = _check_run_field(m, run)
    actor, seq, version = _text(m, "actor", _IDENT_RE), _uint(m, "seq"), _uint(m, "policy_version")
    n = _rows(m)
    vec, obs_shape = [n], [n, obs_dim]
    goal = None
    if goal_dim is not None:
        goal = _fixed(m, "goal", "float32", [n, goal_dim])
    elif m.get("goal") is not None:
        raise WireError("field", "goal sent but this run is not goal-conditioned")
    return Transitions(
        run_, actor, task, seq, version,
        _fixed(m, "obs", "float32", obs_shape), _fixed(m, "action", "float32", [n, act_dim]),
        _fixed(m, "reward", "float32", vec), _fixed(m, "next_obs", "float32", obs_shape),
        _fixed(m, "terminated", "bool", vec), _fixed(m, "truncated", "bool", vec),
        _fixed(m, "success", "bool", vec), goal)


@dataclass(frozen=True, eq=False, slots=True)
class Params:
    """The actor network at learner update ``version`` (``params``; also ``snapshots/<v>``)."""

    KIND: ClassVar[str] = "params"
    run: str
    version: int
    net: dict[str, Any]               # make_net arguments + what the numpy policy needs
    tensors: dict[str, np.ndarray]    # parameter name -> array

    def encode(self) -> bytes:
        if not isinstance(self.net, dict) or not all(isinstance(k, str) for k in self.net):
            raise ValueError("Params.net must be a dict with str keys")
        tensors = {check_ident(k, "tensor name"): encode_array(v) for k, v in self.tensors.items()}
        return _pack({"v": PROTOCOL_VERSION, "kind": self.KIND, "run": check_run(self.run),
                      "version": _check_index(self.version, "version"), "net": self.net,
                      "tensors": tensors})


def _check_run_field(m: dict[str, Any], run: str | None) -> str:
    value = _text(m, "run", _RUN_RE)
    if run is not None and value != run:
        raise WireError("key_mismatch", f"payload run={value!r} on run {run!r}")
    return value


def decode_params(payload: bytes, *, run: str | None = None) -> Params:
    m = _unpack(payload, Params.KIND, MAX_PARAMS_BYTES)
    run_, version, net = _check_run_field(m, run), _uint(m, "version"), _str_map(m, "net")
    raw = _str_map(m, "tensors")
    tensors = {}
    for name, spec in raw.items():
        if not _IDENT_RE.fullmatch(name):
            raise WireError("field", f"tensor name {_short(name)}: must match {_IDENT_RE.pattern}")
        tensors[name] = decode_array(spec, f"tensors[{name!r}]")
    return Params(run_, version, net, tensors)


@dataclass(frozen=True, slots=True)
class Control:
    """Run state and cumulative env steps allowed per task index (``control``)."""

    KIND: ClassVar[str] = "control"
    run: str
    state: str                  # "run" | "stop"
    allowance: tuple[int, ...]  # allowance[i]: total env steps task i may have taken so far
    version: int = 0            # newest params version published
    updates: int = 0            # learner updates so far

    def __post_init__(self) -> None:
        object.__setattr__(self, "allowance", tuple(self.allowance))

    def encode(self) -> bytes:
        if self.state not in STATES:
            raise ValueError(f"Control.state {self.state!r} not in {STATES}")
        allowance = [_check_index(a, "allowance") for a in self.allowance]
        return _pack({"v": PROTOCOL_VERSION, "kind": self.KIND, "run": check_run(self.run),
                      "state": self.state, "allowance": allowance,
                      "version": _check_index(self.version, "version"),
                      "updates": _check_index(self.updates, "updates")})


def decode_control(payload: bytes, *, num_tasks: int | None = None,
                   run: str | None = None) -> Control:
    m = _unpack(payload, Control.KIND, MAX_MESSAGE_BYTES)
    run_, state = _check_run_field(m, run), _get(m, "state")
    if state not in STATES:
        raise WireError("field", f"state={_short(state)}: one of {STATES}")
    allowance = _get(m, "allowance")
    if type(allowance) is not list or any(type(a) is not int or a < 0 for a in allowance):
        raise WireError("field", "allowance: must be a list of non-negative integers")
    if num_tasks is not None and len(allowance) != num_tasks:
        raise WireError("shape", f"allowance has {len(allowance)} entries, suite has {num_tasks}")
    return Control(run_, state, tuple(allowance), _uint(m, "version"), _uint(m, "updates"))


@dataclass(frozen=True, slots=True)
class Eval:
    """One evaluation of params ``version`` (``eval``; one line of ``eval.jsonl``)."""

    KIND: ClassVar[str] = "eval"
    FIELDS: ClassVar[frozenset[str]] = frozenset({
        "v", "kind", "run", "version", "env_steps", "episodes_per_task", "success", "returns",
        "mean_success", "time"})
    run: str
    version: int
    env_steps: int
    episodes_per_task: int
    success: dict[str, float]   # task name -> success rate in [0, 1]
    returns: dict[str, float]   # task name -> mean undiscounted return
    mean_success: float
    time: float                 # unix seconds
    extras: dict[str, Any] = field(default_factory=dict)  # more top-level keys, kept as-is

    def to_dict(self) -> dict[str, Any]:
        """The message map (also the JSON of one ``eval.jsonl`` line)."""
        clash = self.FIELDS.intersection(self.extras)
        if clash:
            raise ValueError(f"Eval.extras must not use standard keys {sorted(clash)}")
        return {"v": PROTOCOL_VERSION, "kind": self.KIND, "run": check_run(self.run),
                "version": _check_index(self.version, "version"),
                "env_steps": _check_index(self.env_steps, "env_steps"),
                "episodes_per_task": _check_index(self.episodes_per_task, "episodes_per_task"),
                "success": {k: float(v) for k, v in self.success.items()},
                "returns": {k: float(v) for k, v in self.returns.items()},
                "mean_success": float(self.mean_success), "time": float(self.time),
                **self.extras}

    def encode(self) -> bytes:
        return _pack(self.to_dict())

    @classmethod
    def from_dict(cls, m: dict[str, Any], run: str | None = None) -> Eval:
        """Check and build from a decoded map (a payload or an ``eval.jsonl`` line)."""
        return cls(_check_run_field(m, run), _uint(m, "version"), _uint(m, "env_steps"),
                   _uint(m, "episodes_per_task"), _number_map(m, "success", unit_interval=True),
                   _number_map(m, "returns"), _finite(_get(m, "mean_success"), "mean_success"),
                   _finite(_get(m, "time"), "time"),
                   {k: v for k, v in m.items() if k not in cls.FIELDS})


def decode_eval(payload: bytes, *, run: str | None = None) -> Eval:
    return Eval.from_dict(_unpack(payload, Eval.KIND, MAX_MESSAGE_BYTES), run)


@dataclass(frozen=True, slots=True)
class AssignRequest:
    """An actor asking the ``assign`` queryable for up to ``slots`` tasks."""

    KIND: ClassVar[str] = "assign_request"
    actor: str
    slots: int

    def encode(self) -> bytes:
        if type(self.slots) is not int or not 1 <= self.slots <= MAX_TASKS:
            raise ValueError(f"AssignRequest.slots {self.slots!r} not in [1, {MAX_TASKS}]")
        return _pack({"v": PROTOCOL_VERSION, "kind": self.KIND,
                      "actor": check_ident(self.actor, "actor"), "slots": self.slots})


def decode_assign_request(payload: bytes) -> AssignRequest:
    m = _unpack(payload, AssignRequest.KIND, MAX_MESSAGE_BYTES)
    return AssignRequest(_text(m, "actor", _IDENT_RE), _uint(m, "slots", 1, MAX_TASKS))


class TaskRef(NamedTuple):
    """One assigned task: its index (the ``<task>`` of the key) and its name (``reach-v3``)."""

    task: int
    name: str


@dataclass(frozen=True, slots=True)
class Assign:
    """The learner's answer to an :class:`AssignRequest`; ``tasks`` may be empty (``reason``)."""

    KIND: ClassVar[str] = "assign"
    suite: str
    tasks: tuple[TaskRef, ...]
    obs_dim: int
    act_dim: int
    max_path_length: int
    seed: int
    reason: str = ""              # why ``tasks`` is empty or short, free text
    goal_dim: int | None = None   # set for goal-conditioned runs

    def __post_init__(self) -> None:
        refs = tuple(TaskRef(**t) if isinstance(t, dict) else TaskRef(*t) for t in self.tasks)
        object.__setattr__(self, "tasks", refs)

    def encode(self) -> bytes:
        body: dict[str, Any] = {
            "v": PROTOCOL_VERSION, "kind": self.KIND, "suite": self.suite,
            "tasks": [{"task": _check_index(t.task, "task"), "name": t.name} for t in self.tasks],
            "obs_dim": self.obs_dim, "act_dim": self.act_dim,
            "max_path_length": self.max_path_length, "seed": _check_index(self.seed, "seed"),
            "reason": self.reason}
        if self.goal_dim is not None:
            body["goal_dim"] = self.goal_dim
        return _pack(body)


def _task_ref(t: Any) -> TaskRef:
    if type(t) is not dict:
        raise WireError("field", f"tasks entry {_short(t)}: must be a map")
    return TaskRef(_uint(t, "task", 0, MAX_TASKS - 1), _text(t, "name"))


def decode_assign(payload: bytes) -> Assign:
    m = _unpack(payload, Assign.KIND, MAX_MESSAGE_BYTES)
    tasks = _get(m, "tasks")
    if type(tasks) is not list:
        raise WireError("field", "tasks: must be a list")
    reason = _text(m, "reason", max_len=_MAX_STR) if "reason" in m else ""
    goal_dim = _uint(m, "goal_dim", 1, MAX_DIM) if m.get("goal_dim") is not None else None
    return Assign(_text(m, "suite"), tuple(_task_ref(t) for t in tasks),
                  _uint(m, "obs_dim", 1, MAX_DIM), _uint(m, "act_dim", 1, MAX_DIM),
                  _uint(m, "max_path_length", 1), _uint(m, "seed"), reason, goal_dim)
