"""Message classes of protocol v1 and their decoders (each decoder fully checks its payload)."""

from __future__ import annotations

import ipaddress
import re
from dataclasses import dataclass, field
from typing import Any, ClassVar, NamedTuple

import numpy as np

from mintrl.wire.arrays import _chunk_limit, _fixed, _rows, decode_array, encode_array
from mintrl.wire.base import (
    _IDENT_RE,
    _MAX_STR,
    _RUN_RE,
    MAX_CHUNK,
    MAX_DIM,
    MAX_MESSAGE_BYTES,
    MAX_PARAMS_BYTES,
    MAX_TASKS,
    MAX_TRANSITIONS_BYTES,
    MAX_TRANSITIONS_CONTAINER,
    MAX_VALUE,
    PROTOCOL_VERSION,
    REWARD_VERSIONS,
    WireError,
    _short,
)
from mintrl.wire.codec import (
    _check_run_field,
    _counts,
    _entries,
    _finite,
    _get,
    _number_map,
    _pack,
    _str_map,
    _text,
    _uint,
    _unpack,
)
from mintrl.wire.keys import _check_index, check_ident, check_run

_LABEL = r"[A-Za-z0-9](?:[A-Za-z0-9-]{0,61}[A-Za-z0-9])?"
_HOST_PORT_RE = re.compile(rf"(?:(?P<name>{_LABEL}(?:\.{_LABEL})*)|\[(?P<v6>[0-9A-Fa-f:.]{{2,45}})\])"
                           r":(?P<port>[0-9]{1,5})")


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
    epoch: int = 0  # the sending process's random id: acks name it (0: none, not sent)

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
        if self.epoch:
            body["epoch"] = _check_index(self.epoch, "epoch")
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
    m = _unpack(payload, Transitions.KIND, MAX_TRANSITIONS_BYTES,  # decode, too_large, version,
                MAX_TRANSITIONS_CONTAINER)                         # kind
    _chunk_limit(m)  # too_large
    task, run_ = _uint(m, "task"), _text(m, "run", _RUN_RE)  # field
    actor, seq, version = _text(m, "actor", _IDENT_RE), _uint(m, "seq"), _uint(m, "policy_version")
    epoch = _uint(m, "epoch") if m.get("epoch") is not None else 0
    if goal_dim is None and m.get("goal") is not None:
        raise WireError("field", "goal sent but this run is not goal-conditioned")
    if task >= num_tasks:
        raise WireError("unknown_task", f"task={task}, suite has {num_tasks}")
    if key_task is not None and task != key_task:
        raise WireError("key_mismatch", f"payload task={task} on key task {key_task}")
    if run is not None and run_ != run:
        raise WireError("key_mismatch", f"payload run={run_!r} on run {run!r}")
    try:
        n = _rows(m)  # shape, then each array: field (missing), shape, dtype, nonfinite, range
        vec, obs_shape = [n], [n, obs_dim]
        obs = _fixed(m, "obs", "float32", obs_shape, MAX_VALUE)
        goal = None if goal_dim is None else _fixed(m, "goal", "float32", [n, goal_dim], MAX_VALUE)
        return Transitions(
            run_, actor, task, seq, version, obs,
            _fixed(m, "action", "float32", [n, act_dim], 1.0),
            _fixed(m, "reward", "float32", vec, MAX_VALUE),
            _fixed(m, "next_obs", "float32", obs_shape, MAX_VALUE),
            _fixed(m, "terminated", "bool", vec), _fixed(m, "truncated", "bool", vec),
            _fixed(m, "success", "bool", vec), goal, epoch)
    except WireError as e:  # the chunk's stream is known: its ack may move past it
        e.stream = (actor, task, seq, epoch)
        raise


@dataclass(frozen=True, eq=False, slots=True)
class Params:
    """The actor network at learner update ``version`` (``params``; also ``snapshots/<v>``)."""

    KIND: ClassVar[str] = "params"
    run: str
    version: int
    net: dict[str, Any]               # make_net arguments + what the numpy policy needs
    tensors: dict[str, np.ndarray]    # parameter name -> array
    env_steps: int = 0                # env steps received (all tasks) when published
    run_info: dict[str, Any] = field(default_factory=dict)
    """What evaluators need of the run: ``suite``, ``tasks`` (names in task order), ``seed``."""

    def encode(self) -> bytes:
        if not isinstance(self.net, dict) or not all(isinstance(k, str) for k in self.net):
            raise ValueError("Params.net must be a dict with str keys")
        tensors = {check_ident(k, "tensor name"): encode_array(v) for k, v in self.tensors.items()}
        return _pack({"v": PROTOCOL_VERSION, "kind": self.KIND, "run": check_run(self.run),
                      "version": _check_index(self.version, "version"), "net": self.net,
                      "tensors": tensors, "env_steps": _check_index(self.env_steps, "env_steps"),
                      "run_info": self.run_info})


def decode_params(payload: bytes, *, run: str | None = None) -> Params:
    m = _unpack(payload, Params.KIND, MAX_PARAMS_BYTES)
    run_, version, net = _check_run_field(m, run), _uint(m, "version"), _str_map(m, "net")
    raw = _str_map(m, "tensors")
    tensors = {}
    for name, spec in raw.items():
        if not _IDENT_RE.fullmatch(name):
            raise WireError("field", f"tensor name {_short(name)}: must match {_IDENT_RE.pattern}")
        tensors[name] = decode_array(spec, f"tensors[{name!r}]")
    env_steps = _uint(m, "env_steps") if "env_steps" in m else 0
    run_info = _str_map(m, "run_info") if "run_info" in m else {}
    return Params(run_, version, net, tensors, env_steps, run_info)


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
    current: tuple[int, ...] = ()  # task indices this actor hosts now (empty when it starts)
    metrics: str = ""  # HOST:PORT of the actor's /metrics, for the learner's discovery; "" none
    # set by the decoder when the payload's ``metrics`` was malformed (dropped, the rest served)
    metrics_error: str = field(default="", compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "current", tuple(self.current))

    def encode(self) -> bytes:
        if type(self.slots) is not int or not 1 <= self.slots <= MAX_TASKS:
            raise ValueError(f"AssignRequest.slots {self.slots!r} not in [1, {MAX_TASKS}]")
        body: dict[str, Any] = {"v": PROTOCOL_VERSION, "kind": self.KIND,
                                "actor": check_ident(self.actor, "actor"), "slots": self.slots,
                                "current": [_check_index(t, "task") for t in self.current]}
        if self.metrics:
            body["metrics"] = check_host_port(self.metrics)
        return _pack(body)


def check_host_port(value: str) -> str:
    """``value`` if it is ``HOST:PORT`` (a host name, an IPv4 address or a bracketed IPv6 one,
    and a port in [1, 65535]), else :class:`ValueError`."""
    m = _HOST_PORT_RE.fullmatch(value) if type(value) is str and len(value) <= 261 else None
    ok = m is not None and 1 <= int(m["port"]) <= 65535
    try:
        if ok and m["v6"] is not None:
            ipaddress.IPv6Address(m["v6"])
        elif ok and all(p.isdigit() for p in m["name"].split(".")):  # digits only: an IPv4
            ipaddress.IPv4Address(m["name"])
    except ValueError:
        ok = False
    if not ok:
        raise ValueError(f"{_short(value)} is not HOST:PORT (a host name or address and a port "
                         "in [1, 65535])")
    return value


def decode_assign_request(payload: bytes) -> AssignRequest:
    m = _unpack(payload, AssignRequest.KIND, MAX_MESSAGE_BYTES)
    current = _counts(m, "current") if m.get("current") is not None else ()
    metrics, error = m.get("metrics"), ""
    if metrics is not None:  # a discovery hint: a bad one is dropped, not the whole request
        try:
            metrics = check_host_port(metrics)
        except ValueError as e:
            metrics, error = "", f"metrics={e}"
    return AssignRequest(_text(m, "actor", _IDENT_RE), _uint(m, "slots", 1, MAX_TASKS), current,
                         metrics or "", error)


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
    reward_version: str = "v2"    # Meta-World reward function the actors' envs compute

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
        if self.reward_version not in REWARD_VERSIONS:
            raise WireError("field", f"reward_version must be one of {REWARD_VERSIONS}")
        body["reward_version"] = self.reward_version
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
    _entries(tasks, "tasks")
    reason = _text(m, "reason", max_len=_MAX_STR) if "reason" in m else ""
    goal_dim = _uint(m, "goal_dim", 1, MAX_DIM) if m.get("goal_dim") is not None else None
    reward = _text(m, "reward_version") if "reward_version" in m else "v2"
    if reward not in REWARD_VERSIONS:
        raise WireError("field", f"reward_version: must be one of {REWARD_VERSIONS}, got "
                        f"{_short(reward)}")
    return Assign(_text(m, "suite"), tuple(_task_ref(t) for t in tasks),
                  _uint(m, "obs_dim", 1, MAX_DIM), _uint(m, "act_dim", 1, MAX_DIM),
                  _uint(m, "max_path_length", 1), _uint(m, "seed"), reason, goal_dim, reward)
