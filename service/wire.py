"""Result messages written straight to protobuf wire bytes, without building message objects.

Why: a scored segment carries, per agent, its risk sequence and top-k trajectories; building
them as protobuf objects (an `add()` per trajectory, a Python float per number) took about half
a millisecond of the event loop per segment, which is the thread every request waits on. The
arrays are float64 already, so their packed encoding is their little-endian bytes.

The bytes equal `SerializeToString()` of the message `convert.scored_to_result` builds (proto3:
fields in number order, scalars at their default (+0.0, "", false) and empty repeated fields
left out, -0.0 and NaN written), which `tests/test_service_unit.py` checks byte for byte on
real results. Field numbers come from the generated descriptors, so the .proto stays the one
place they are defined.
"""

from __future__ import annotations

import functools
import math
import struct
from typing import Any

import numpy as np

from service import grpc_stubs
from service.core import ScoredSegment
from service.schemas import EXPLANATION_FIELDS

pb2, _ = grpc_stubs.load()

_DOUBLE = struct.Struct("<d")
_LE_DOUBLES = np.dtype("<f8")


def _numbers(message: Any) -> dict[str, int]:
    return {f.name: f.number for f in message.DESCRIPTOR.fields}


_RESULT, _AGENT, _TRAJ = _numbers(pb2.Result), _numbers(pb2.AgentResult), _numbers(pb2.Trajectory)
_RESPONSE_RESULTS = _numbers(pb2.ScoreResponse)["results"]


def _encode_varint(n: int) -> bytes:
    out = bytearray()
    while n > 0x7F:
        out.append((n & 0x7F) | 0x80)
        n >>= 7
    out.append(n)
    return bytes(out)


# the lengths a result writes (ids, trajectories, agents) are nearly all below 2**14: their
# encodings are looked up instead of built byte by byte, 60-odd times per result
_SMALL_VARINTS = tuple(_encode_varint(n) for n in range(1 << 14))


def _varint(n: int) -> bytes:
    return _SMALL_VARINTS[n] if 0 <= n < len(_SMALL_VARINTS) else _encode_varint(n)


@functools.cache
def _key(field: int, wire_type: int) -> bytes:
    return _varint(field << 3 | wire_type)


def _len_key(field: int) -> bytes:
    return _key(field, 2)


def _double_field(field: int, value: float, out: list[bytes]) -> None:
    value = float(value)
    if value != 0.0 or math.copysign(1.0, value) < 0:  # +0.0 alone is the default (NaN != 0.0)
        out += (_key(field, 1), _DOUBLE.pack(value))


def _string_field(field: int, value: str, out: list[bytes]) -> None:
    if value:
        data = value.encode("utf-8")
        out += (_len_key(field), _varint(len(data)), data)


def _bool_field(field: int, value: bool, out: list[bytes]) -> None:
    if value:
        out += (_key(field, 0), b"\x01")


def _message_field(field: int, parts: list[bytes], out: list[bytes]) -> None:
    body = b"".join(parts)
    out += (_len_key(field), _varint(len(body)), body)


def _packed_doubles(field: int, data: bytes, out: list[bytes]) -> None:
    if data:
        out += (_len_key(field), _varint(len(data)), data)


def _agent(a: dict[str, Any]) -> list[bytes]:
    out: list[bytes] = []
    _string_field(_AGENT["id"], a["id"], out)
    _packed_doubles(_AGENT["risk"], np.ascontiguousarray(a["risk"], dtype=_LE_DOUBLES).tobytes(), out)
    traj = np.asarray(a["trajectories"], dtype=_LE_DOUBLES)  # (k, F, 2)
    xs, ys = np.ascontiguousarray(traj[..., 0]).tobytes(), np.ascontiguousarray(traj[..., 1]).tobytes()
    step = 8 * traj.shape[1] if traj.ndim == 3 else 0
    for m, p in enumerate(np.asarray(a["probabilities"], dtype=np.float64).tolist()):
        t: list[bytes] = []
        _double_field(_TRAJ["probability"], p, t)
        _packed_doubles(_TRAJ["x"], xs[m * step:(m + 1) * step], t)
        _packed_doubles(_TRAJ["y"], ys[m * step:(m + 1) * step], t)
        _message_field(_AGENT["trajectories"], t, out)
    _bool_field(_AGENT["valid"], bool(a["valid"]), out)
    _double_field(_AGENT["conflict_probability"], a["conflict_probability"], out)
    return out


def _agents_fast(agents: list[dict[str, Any]]) -> list[bytes] | None:
    """Every agent's AgentResult field bytes, the repeated parts (risk, trajectories) laid out by
    numpy in one structured array per segment; None when a value needs a rule of the general path
    (a probability of +0.0 is left out of its Trajectory, an empty risk or trajectory likewise)."""
    traj = np.stack([np.asarray(a["trajectories"], dtype=_LE_DOUBLES) for a in agents])  # (n, k, F, 2)
    risk = np.stack([np.asarray(a["risk"], dtype=_LE_DOUBLES) for a in agents])  # (n, F)
    probs = np.stack([np.asarray(a["probabilities"], dtype=_LE_DOUBLES) for a in agents])  # (n, k)
    n, k, f = traj.shape[:3]
    if f == 0 or k == 0 or risk.shape[1] == 0 or ((probs == 0.0) & ~np.signbit(probs)).any():
        return None
    rec, template = _trajectory_record(f)
    block = np.repeat(template, n * k).reshape(n, k)  # keys and lengths in place
    block["p"], block["x"], block["y"] = probs, traj[..., 0], traj[..., 1]
    trajectories = block.tobytes()
    step = k * rec.itemsize
    risk_bytes, risk_step = risk.tobytes(), 8 * risk.shape[1]
    risk_head = _RISK_KEY + _varint(risk_step)
    out = []
    for i, a in enumerate(agents):
        parts: list[bytes] = []
        _string_field(_AGENT["id"], a["id"], parts)
        parts += (risk_head, risk_bytes[i * risk_step:(i + 1) * risk_step],
                  trajectories[i * step:(i + 1) * step])
        _bool_field(_AGENT["valid"], bool(a["valid"]), parts)
        _double_field(_AGENT["conflict_probability"], a["conflict_probability"], parts)
        out.append(b"".join(parts))
    return out


_RECORDS: dict[int, tuple[np.dtype, np.ndarray]] = {}


def _trajectory_record(f: int) -> tuple[np.dtype, np.ndarray]:
    """The packed layout of one AgentResult.trajectories field with F-point trajectories (key,
    length, then the Trajectory: probability, x, y), and one record with its keys and lengths."""
    if f not in _RECORDS:
        arr_len = _varint(8 * f)
        body = 1 + 8 + 2 * (1 + len(arr_len) + 8 * f)  # probability, x, y
        rec = np.dtype([("key", "u1", (len(_TRAJ_KEY),)), ("len", "u1", (len(_varint(body)),)), ("pk", "u1"),
                        ("p", _LE_DOUBLES), ("xk", "u1"), ("xl", "u1", (len(arr_len),)),
                        ("x", _LE_DOUBLES, (f,)), ("yk", "u1"), ("yl", "u1", (len(arr_len),)),
                        ("y", _LE_DOUBLES, (f,))])
        template = np.zeros(1, dtype=rec)
        template["key"], template["len"] = np.frombuffer(_TRAJ_KEY, "u1"), np.frombuffer(_varint(body), "u1")
        template["pk"], template["xk"], template["yk"] = _P_KEY[0], _X_KEY[0], _Y_KEY[0]
        template["xl"] = template["yl"] = np.frombuffer(arr_len, "u1")
        _RECORDS[f] = (rec, template)
    return _RECORDS[f]


_TRAJ_KEY, _RISK_KEY = _len_key(_AGENT["trajectories"]), _len_key(_AGENT["risk"])
_P_KEY, _X_KEY, _Y_KEY = _key(_TRAJ["probability"], 1), _len_key(_TRAJ["x"]), _len_key(_TRAJ["y"])
if any(len(key) != 1 for key in (_P_KEY, _X_KEY, _Y_KEY)):  # the record layout has one byte for each
    raise RuntimeError("service.wire: Trajectory field numbers must stay below 16")


def result_bytes(scored: ScoredSegment, model_version: str) -> bytes:
    """The serialized `pb2.Result` of a scored segment (what `scored_to_result` builds)."""
    r = scored.result
    values: dict[str, Any] = {
        "id": str(r["id"]), "scenario_score": float(r["score"]), "model_version": model_version,
        "queue_ms": scored.queue_ms, "compute_ms": scored.compute_ms,
        **{name: kind(r[name]) for name, kind in EXPLANATION_FIELDS.items()},
    }
    agents = r["agents"]
    bodies = _agents_fast(agents) if agents else []
    if bodies is None:
        bodies = [b"".join(_agent(a)) for a in agents]
    out: list[bytes] = []
    for number, name, write in _RESULT_PLAN:
        if name == "agents":
            key = _len_key(number)
            for body in bodies:
                out += (key, _varint(len(body)), body)
        else:
            write(number, values[name], out)
    return b"".join(out)


_WRITERS = {1: _double_field, 8: _bool_field, 9: _string_field}  # FieldDescriptor.TYPE_DOUBLE, _BOOL, _STRING
_RESULT_PLAN = sorted(
    (f.number, f.name, _WRITERS.get(f.type)) for f in pb2.Result.DESCRIPTOR.fields if f.name != "error"
)  # field number order, as protobuf writes; the error field is for error results only


def response_bytes(results: list[bytes]) -> bytes:
    """A serialized `pb2.ScoreResponse` of serialized Results."""
    key = _len_key(_RESPONSE_RESULTS)
    return b"".join(b"".join((key, _varint(len(r)), r)) for r in results)


def serialize(message: Any) -> bytes:
    """gRPC response serializer: bytes pass as they are (written here), messages are serialized."""
    return message if isinstance(message, bytes) else message.SerializeToString()
