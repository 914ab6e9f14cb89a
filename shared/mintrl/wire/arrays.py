"""The array codec: ``{"dtype", "shape", "data"}`` maps, decoded as checked read-only views."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any, NoReturn

import numpy as np

from mintrl.wire.base import _BOOL, _F32, DTYPES, MAX_CHUNK, MAX_NDIM, WireError, _short
from mintrl.wire.codec import _get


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


def _view(data: bytes, dt: np.dtype[Any], shape: Sequence[int], name: str,
          bound: float | None = None) -> np.ndarray:
    """A read-only array over ``data`` after checking its length and values (float arrays:
    finite, and within ``[-bound, bound]`` where a bound is given)."""
    count = math.prod(shape)
    if len(data) != count * dt.itemsize:
        raise WireError("shape", f"{name}: {len(data)} data bytes for shape {list(shape)}")
    try:  # an empty array can still name dimensions numpy cannot hold ([0, 2**63])
        arr = np.frombuffer(data, dtype=dt).reshape(shape)
    except ValueError as e:
        raise WireError("shape", f"{name}: shape {_short(shape)}: {e}") from None
    if dt is _F32:
        if bound is not None and arr.size:
            lo, hi = arr.min(), arr.max()  # NaN propagates: one test covers both checks
            if -bound <= lo and hi <= bound:
                return arr
        if not np.isfinite(arr).all():
            raise WireError("nonfinite", f"{name} contains NaN or infinity")
        if bound is not None and arr.size:
            raise WireError("range", f"{name} has values in [{lo:.4g}, {hi:.4g}], outside "
                            f"[-{bound:g}, {bound:g}]")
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


def _fixed(m: dict[str, Any], name: str, dtype: str, shape: list[int],
           bound: float | None = None) -> np.ndarray:
    """Decode field ``name`` that must have exactly ``dtype`` and a 1-d or 2-d ``shape``
    (float values within ``[-bound, bound]`` where a bound is given)."""
    obj = m.get(name)
    if type(obj) is dict:  # the fast path: one test per property; _reject explains failures
        data, wshape = obj.get("data"), obj.get("shape")
        if (type(data) is bytes and obj.get("dtype") == dtype and type(wshape) is list
                and wshape == shape and type(wshape[0]) is int and type(wshape[-1]) is int):
            return _view(data, DTYPES[dtype], shape, name, bound)
    _reject(obj, name, dtype, shape)


def _reject(obj: Any, name: str, dtype: str, shape: list[int]) -> NoReturn:
    if obj is None:
        raise WireError("field", f"missing field {name!r}")
    wdtype, wshape, _ = _spec(obj, name)
    if wdtype != dtype:
        raise WireError("dtype", f"{name}.dtype={_short(wdtype)}, expected {dtype!r}")
    raise WireError("shape", f"{name}.shape={_short(wshape)}, expected {shape}")


def _chunk_limit(m: dict[str, Any]) -> None:
    """``too_large`` when ``obs`` names more than ``MAX_CHUNK`` rows (checked before the other
    fields; a malformed ``obs`` is left to :func:`_rows`)."""
    obs = m.get("obs")
    shape = obs.get("shape") if type(obs) is dict else None
    if type(shape) is list and shape and type(shape[0]) is int and shape[0] > MAX_CHUNK:
        raise WireError("too_large", f"n={shape[0]} rows > {MAX_CHUNK}")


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
