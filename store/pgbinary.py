"""PostgreSQL binary COPY encoding for `agent_risk` rows, with float arrays encoded by numpy.

psycopg dumps Python lists element by element; an agent's top-K trajectories are hundreds of
floats, so the rows are encoded here instead: the COPY BINARY stream (signature, flags, one
tuple per row: field count, then each field as int32 length + bytes, -1 for NULL) with `real[]`
values in PostgreSQL's array wire format (ndim, has-nulls flag, element type oid, per dimension
size and lower bound 1, then int32 length + big-endian float4 per element), the element block
built as one numpy structured array. NaN elements are NULL.
"""

from __future__ import annotations

import struct
from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np

SIGNATURE = b"PGCOPY\n\xff\r\n\x00" + struct.pack(">ii", 0, 0)
TRAILER = struct.pack(">h", -1)
FLOAT4_OID = 700
_NULL = struct.pack(">i", -1)
_ELEMENT = np.dtype([("len", ">i4"), ("val", ">f4")])


def _field(payload: bytes | None) -> bytes:
    return _NULL if payload is None else struct.pack(">i", len(payload)) + payload


def float4_array(value: Any) -> bytes | None:
    """The binary `real[]` value of an n-dimensional float array (None -> NULL)."""
    if value is None:
        return None
    a = np.asarray(value, dtype=np.float64)
    if a.size == 0:
        return struct.pack(">iii", 0, 0, FLOAT4_OID)
    nulls = np.isnan(a).ravel()
    dims = [x for d in a.shape for x in (d, 1)]
    header = struct.pack(f">iii{len(dims)}i", a.ndim, int(nulls.any()), FLOAT4_OID, *dims)
    body = np.empty(a.size, dtype=_ELEMENT)
    body["len"] = 4
    body["val"] = a.ravel()
    if not nulls.any():
        return header + body.tobytes()
    parts = [_NULL if n else e.tobytes() for e, n in zip(body, nulls, strict=True)]
    return header + b"".join(parts)


def encode(kind: str, value: Any) -> bytes | None:
    """One field: kind is int8, text, bool, float8 or float4[]."""
    if value is None:
        return None
    if kind == "int8":
        return struct.pack(">q", int(value))
    if kind == "text":
        return str(value).encode()
    if kind == "bool":
        return b"\x01" if value else b"\x00"
    if kind == "float8":
        return struct.pack(">d", float(value))
    if kind == "float4[]":
        return float4_array(value)
    raise ValueError(f"no binary encoding for {kind}")


def copy_stream(kinds: Sequence[str], rows: Iterable[Sequence[Any]]) -> bytes:
    """The whole COPY ... FROM STDIN (FORMAT binary) payload of `rows`."""
    count = struct.pack(">h", len(kinds))
    parts = [SIGNATURE]
    for row in rows:
        parts.append(count)
        parts.extend(_field(encode(k, v)) for k, v in zip(kinds, row, strict=True))
    parts.append(TRAILER)
    return b"".join(parts)
