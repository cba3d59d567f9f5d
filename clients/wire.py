"""The binary wire format shared by the service and the SDK (numpy + msgpack; no torch, no fastapi).

Content type ``application/msgpack`` (``application/x-msgpack`` is accepted too). A body is one
msgpack map with exactly the field names of the JSON schema. Any array field may be sent either
as the nested list JSON would carry, or as an *ndarray map*::

    {"dtype": "<f4", "shape": [M, 4, 4], "data": <bin: C-order, little-endian bytes>}

``dtype`` is one of ``<f4 <f8 <i4 <i8 <u2``; ``len(data)`` must equal ``prod(shape) * itemsize``.
``<u2`` carries raw depth images as RGB-D drivers deliver them (uint16 in sensor units, e.g.
millimetres with ``depth_scale`` 0.001): half the bytes of float32 and no conversion on the robot.
Responses use ndarray maps of ``<f4`` (``<i4`` for indices) when the request's ``Accept`` header
names ``application/msgpack``. Raw float32 avoids both the decimal round-trip of JSON (which costs
more CPU than scoring a small batch) and any loss of precision.
"""
from __future__ import annotations

import math

from typing import Any

import numpy as np

__all__ = [
    "MSGPACK",
    "JSON",
    "BINARY_TYPES",
    "WireError",
    "is_msgpack",
    "pack",
    "unpack",
    "encode_array",
    "decode_arrays",
]

MSGPACK = "application/msgpack"
JSON = "application/json"
BINARY_TYPES = (MSGPACK, "application/x-msgpack")
_DTYPES = {"<f4": np.float32, "<f8": np.float64, "<i4": np.int32, "<i8": np.int64, "<u2": np.uint16}
_ND_KEYS = frozenset(("dtype", "shape", "data"))
#: Guard against a tiny header claiming a gigantic shape (the byte count check catches the rest).
_MAX_NDIM = 4


class WireError(ValueError):
    """A body that is not valid msgpack or holds a malformed ndarray map; ``field`` names where."""

    def __init__(self, field: str, message: str) -> None:
        super().__init__(f"{field}: {message}" if field else message)
        self.field = field


def is_msgpack(content_type: str | None) -> bool:
    """True when a Content-Type / Accept value names the binary form."""
    if not content_type:
        return False
    return any(t in content_type.lower() for t in BINARY_TYPES)


def encode_array(a: np.ndarray) -> dict[str, Any]:
    """numpy array -> ndarray map (float -> ``<f4``, uint16 -> ``<u2``, other integers -> ``<i4``/``<i8``)."""
    a = np.asarray(a)
    if a.dtype == np.uint16:
        a = a.astype("<u2", copy=False)
    elif a.dtype.kind == "f":
        a = a.astype("<f4", copy=False)
    elif a.dtype.kind in "iub":
        a = a.astype("<i8" if a.size and (a.max() > 2**31 - 1 or a.min() < -(2**31)) else "<i4", copy=False)
    else:
        raise TypeError(f"cannot encode dtype {a.dtype}")
    a = np.ascontiguousarray(a)
    return {"dtype": a.dtype.str, "shape": list(a.shape), "data": a.tobytes()}


def _default(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        return encode_array(obj)
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, tuple):
        return list(obj)
    raise TypeError(f"cannot serialise {type(obj).__name__}")


def pack(obj: Any) -> bytes:
    """Serialise a tree of dicts/lists/scalars/numpy arrays to msgpack (arrays as ndarray maps)."""
    import msgpack

    return msgpack.packb(obj, default=_default, use_bin_type=True)


def _decode_nd(field: str, m: dict) -> np.ndarray:
    dtype = _DTYPES.get(m["dtype"]) if isinstance(m["dtype"], str) else None
    if dtype is None:
        raise WireError(field, f"ndarray dtype must be one of {sorted(_DTYPES)}, got {m['dtype']!r}")
    shape = m["shape"]
    if (not isinstance(shape, list) or len(shape) > _MAX_NDIM
            or not all(isinstance(s, int) and not isinstance(s, bool) and s >= 0 for s in shape)):
        raise WireError(field, f"ndarray shape must be a list of at most {_MAX_NDIM} non-negative ints, got {shape!r}")
    data = m["data"]
    if not isinstance(data, (bytes, bytearray)):
        raise WireError(field, "ndarray data must be msgpack bin")
    # Python ints: a shape whose product overflows int64 must not wrap round to a "matching" size
    expect = math.prod(shape) * np.dtype(dtype).itemsize
    if len(data) != expect:
        raise WireError(field, f"ndarray data holds {len(data)} bytes, shape {shape} x {m['dtype']} needs {expect}")
    return np.frombuffer(data, dtype=np.dtype(m["dtype"])).reshape(shape)


#: Deepest nesting a body may have. The deepest legitimate field (poses: M x 4 x 4 lists inside the
#: top-level map) is 4 levels; 64 leaves room for any client while staying far from Python's
#: recursion limit, which a hostile body would otherwise hit (RecursionError, a 500).
MAX_DEPTH = 64


def decode_arrays(obj: Any, field: str = "", depth: int = 0) -> Any:
    """Replace every ndarray map inside ``obj`` by a numpy array (path-aware error messages)."""
    if depth > MAX_DEPTH:
        raise WireError(field or "body", f"nested deeper than {MAX_DEPTH} levels")
    if isinstance(obj, dict):
        if obj.keys() == _ND_KEYS:
            return _decode_nd(field, obj)
        return {k: decode_arrays(v, f"{field}.{k}" if field else str(k), depth + 1) for k, v in obj.items()}
    if isinstance(obj, list):
        return [decode_arrays(v, f"{field}[{i}]", depth + 1) for i, v in enumerate(obj)]
    return obj


def unpack(data: bytes) -> Any:
    """msgpack bytes -> tree with numpy arrays; ``WireError`` for anything malformed."""
    import msgpack

    try:
        obj = msgpack.unpackb(data, raw=False, strict_map_key=True)
    except Exception as e:  # msgpack raises several unrelated types for garbage input
        raise WireError("body", f"not valid msgpack ({type(e).__name__}: {e})") from None
    return decode_arrays(obj)
