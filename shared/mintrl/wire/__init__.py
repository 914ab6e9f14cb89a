"""Wire protocol v1 (a contract; see ``docs/protocol.md``): keys, messages, encode/decode, checks.

Every payload is a msgpack map with ``"v": 1`` and ``"kind"``. Decoders check sizes *before*
anything is allocated in proportion to a size the sender claims, and raise only :class:`WireError`
whose ``reason`` (a fixed vocabulary, :data:`REASONS`) is the ``reason`` label of
``mintrl_messages_rejected_total``. Decoded arrays are read-only numpy views over the payload's
bytes: whoever keeps them (replay ingest) copies them into its own storage.

The package splits into :mod:`~mintrl.wire.base` (constants, limits, :class:`WireError`),
:mod:`~mintrl.wire.keys` (key expressions), :mod:`~mintrl.wire.codec` (msgpack framing and field
checks), :mod:`~mintrl.wire.arrays` (the array codec) and :mod:`~mintrl.wire.messages` (message
classes and decoders; ``control``'s in :mod:`~mintrl.wire.control`); import everything from
``mintrl.wire`` itself.
"""

from __future__ import annotations

from mintrl.wire.arrays import (
    decode_array,
    encode_array,
)
from mintrl.wire.base import (
    DTYPES,
    MAX_CHUNK,
    MAX_DIM,
    MAX_MESSAGE_BYTES,
    MAX_NAME_LEN,
    MAX_NDIM,
    MAX_OBJECTS,
    MAX_PARAMS_BYTES,
    MAX_TASKS,
    MAX_TRANSITIONS_BYTES,
    MAX_TRANSITIONS_CONTAINER,
    MAX_VALUE,
    PROTOCOL_VERSION,
    REASONS,
    STATES,
    WireError,
)
from mintrl.wire.control import Control, decode_control
from mintrl.wire.keys import (
    alive_key,
    alive_wildcard,
    assign_key,
    check_ident,
    check_run,
    control_key,
    eval_key,
    params_key,
    parse_alive_key,
    parse_snapshot_key,
    parse_transitions_key,
    run_prefix,
    snapshot_key,
    snapshots_wildcard,
    transitions_key,
    transitions_wildcard,
)
from mintrl.wire.messages import (
    Assign,
    AssignRequest,
    Eval,
    Params,
    TaskRef,
    Transitions,
    check_host_port,
    decode_assign,
    decode_assign_request,
    decode_eval,
    decode_params,
    decode_transitions,
)

__all__ = [
    "PROTOCOL_VERSION", "MAX_CHUNK", "MAX_DIM", "MAX_OBJECTS", "MAX_TASKS", "MAX_NDIM", "MAX_NAME_LEN",
    "MAX_VALUE", "MAX_TRANSITIONS_CONTAINER",
    "MAX_TRANSITIONS_BYTES", "MAX_PARAMS_BYTES", "MAX_MESSAGE_BYTES", "REASONS", "DTYPES", "STATES",
    "WireError", "check_run", "check_ident", "run_prefix", "transitions_key",
    "transitions_wildcard", "params_key", "control_key", "eval_key", "assign_key", "snapshot_key",
    "snapshots_wildcard", "alive_key", "alive_wildcard", "parse_transitions_key",
    "parse_snapshot_key", "parse_alive_key", "encode_array", "decode_array", "Transitions",
    "decode_transitions", "Params", "decode_params", "Control", "decode_control", "Eval",
    "decode_eval", "AssignRequest", "decode_assign_request", "check_host_port", "TaskRef", "Assign",
    "decode_assign",
]
