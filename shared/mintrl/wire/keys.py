"""Key expressions of the wire protocol: run and identifier checks, key builders and parsers."""

from __future__ import annotations

from mintrl.wire.base import _IDENT_RE, _INT_RE, _RUN_RE, WireError, _short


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
