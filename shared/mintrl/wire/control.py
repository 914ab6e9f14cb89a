"""The ``control`` message (learner -> actors): run state, step budgets and chunk acks."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, ClassVar

from mintrl.wire.base import _IDENT_RE, MAX_MESSAGE_BYTES, PROTOCOL_VERSION, STATES, WireError, _short
from mintrl.wire.codec import _check_run_field, _counts, _get, _pack, _str_map, _uint, _unpack
from mintrl.wire.keys import _check_index, check_ident, check_run


@dataclass(frozen=True, slots=True)
class Control:
    """Run state and per-task step budgets (``control``), indexed by task index."""

    KIND: ClassVar[str] = "control"
    run: str
    state: str                  # "run" | "stop"
    allowance: tuple[int, ...]  # allowance[i]: cumulative env steps of task i allowed so far
    version: int = 0            # newest params version published
    updates: int = 0            # learner updates so far
    received: tuple[int, ...] = ()  # received[i]: env steps of task i accepted so far
    warmup: int = 0             # per task: the first ``warmup`` steps use random actions
    acks: Mapping[str, Mapping[int, tuple[int, int]]] | None = None
    """``acks[actor][task]``: ``(seq, epoch)`` of that (actor, task) stream's last chunk the
    learner counted in ``received``, or refused since, and the ``epoch`` of the process that
    sent it (streams heard from lately only). None: the learner sends none, and actors fall
    back to timing their chunks (docs/protocol.md 4.3). A decoder asked for one actor's acks
    holds that actor's alone."""

    def __post_init__(self) -> None:
        object.__setattr__(self, "allowance", tuple(self.allowance))
        # optional on the wire (docs/protocol.md 4.3): none received reads as zeros
        object.__setattr__(self, "received", tuple(self.received) or (0,) * len(self.allowance))

    def encode(self) -> bytes:
        if self.state not in STATES:
            raise ValueError(f"Control.state {self.state!r} not in {STATES}")
        if self.received and len(self.received) != len(self.allowance):
            raise ValueError("Control.received must be empty or as long as allowance")
        body: dict[str, Any] = {
            "v": PROTOCOL_VERSION, "kind": self.KIND, "run": check_run(self.run),
            "state": self.state, "allowance": [_check_index(a, "allowance") for a in self.allowance],
            "version": _check_index(self.version, "version"),
            "updates": _check_index(self.updates, "updates"),
            "warmup": _check_index(self.warmup, "warmup")}
        if self.received:
            body["received"] = [_check_index(r, "received") for r in self.received]
        if self.acks is not None:
            body["acks"] = {check_ident(actor, "actor"): _flat(streams, len(self.allowance))
                            for actor, streams in self.acks.items()}
        return _pack(body)


def _flat(streams: Mapping[int, tuple[int, int]], num_tasks: int) -> list[int]:
    """``{task: (seq, epoch)}`` as the wire's ``[task, seq, epoch, task, seq, epoch, ...]``."""
    out: list[int] = []
    for task, (seq, epoch) in streams.items():
        if not 0 <= _check_index(task, "acks task") < num_tasks:
            raise ValueError(f"Control.acks: task {task} has no allowance ({num_tasks} tasks)")
        out += (task, _check_index(seq, "acks seq"), _check_index(epoch, "acks epoch"))
    return out


def _streams(v: Any, actor: str, num_tasks: int) -> dict[int, tuple[int, int]]:
    """One actor's ``[task, seq, epoch, ...]`` list, checked, as ``{task: (seq, epoch)}``."""
    name = f"acks[{_short(actor)}]"
    if type(v) is not list or len(v) % 3 or any(type(a) is not int or a < 0 for a in v):
        raise WireError("field", f"{name}: must be a list of non-negative integers, task, seq "
                                 "and epoch in turn")
    out = {t: (s, e) for t, s, e in zip(v[::3], v[1::3], v[2::3], strict=True)}
    if len(out) != len(v) // 3:
        raise WireError("field", f"{name}: a task given twice")
    if any(task >= num_tasks for task in out):
        raise WireError("field", f"{name}: a task without an allowance ({num_tasks} tasks)")
    return out


def decode_control(payload: bytes, *, num_tasks: int | None = None, run: str | None = None,
                   actor: str | None = None) -> Control:
    """``actor``: keep (and check) only this actor's acks, what an actor reads of a message
    every actor receives (the other actors' entries are not read)."""
    m = _unpack(payload, Control.KIND, MAX_MESSAGE_BYTES)
    run_, state = _check_run_field(m, run), _get(m, "state")
    if state not in STATES:
        raise WireError("field", f"state={_short(state)}: one of {STATES}")
    allowance = _counts(m, "allowance")
    sent = m.get("received") is not None
    received = _counts(m, "received") if sent else ()  # absent: zeros (Control)
    if num_tasks is not None and len(allowance) != num_tasks:
        raise WireError("shape", f"allowance has {len(allowance)} entries, suite has {num_tasks}")
    if sent and len(received) != len(allowance):
        raise WireError("shape", f"received has {len(received)} entries, not {len(allowance)}")
    warmup = _uint(m, "warmup") if "warmup" in m else 0
    acks = None
    if m.get("acks") is not None:
        raw = _str_map(m, "acks")
        if not all(_IDENT_RE.fullmatch(a) for a in raw):
            raise WireError("field", f"acks: keys must be actor ids matching {_IDENT_RE.pattern}")
        if actor is not None:
            raw = {actor: raw[actor]} if actor in raw else {}
        acks = {a: _streams(v, a, len(allowance)) for a, v in raw.items()}
    return Control(run_, state, allowance, _uint(m, "version"), _uint(m, "updates"), received,
                   warmup, acks)
