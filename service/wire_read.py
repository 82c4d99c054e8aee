"""Segment messages read straight from protobuf wire bytes into numpy, without message objects.

Why: reading a parsed Segment field by field from Python (an `np.fromiter` per agent and field,
a generator over every polyline's points) took about half a millisecond of the event loop per
segment. A compiled scan finds where every field lies in the bytes, and packed doubles are
copied into their arrays as bytes (they are little-endian float64 on the wire already).

Only the form protobuf serializers write is read here: known fields, each at most once (agents
and polylines repeated), repeated numbers packed, the oneof map source set at most once. Any
other input, valid or not (unpacked or split repeated fields, unknown fields, truncated bytes,
bad UTF-8, ...), returns None, and the caller parses it with protobuf and takes the validator's
path for messages, so that accepted input, answers and error messages are the same either way
(`tests/test_service_fast.py` compares the two on real and edited messages).
"""

from __future__ import annotations

import struct

import numpy as np

from risk_labels.jit import compiled

_DOUBLE = struct.Struct("<d")  # a double field's value on the wire

# Segment fields (riskscreen/v1/scoring.proto); tests check them against the generated descriptors
SEG_ID, SEG_DT, SEG_AGENTS, SEG_MAP, SEG_MAP_ID = 1, 2, 3, 4, 5
AGENT_ID, AGENT_TYPE, AGENT_LENGTH, AGENT_WIDTH = 1, 2, 3, 4
AGENT_ARRAYS = (5, 6, 7, 8, 9)  # x, y, vx, vy, heading
AGENT_VALID = 10
MAP_POLYLINES = 1
POLY_TYPE, POLY_X, POLY_Y = 1, 2, 3
REQUEST_SEGMENTS = 1  # ScoreRequest.segments

# span tables: (start, length) in bytes, start -1 where the field is absent
A_ID, A_TYPE, A_LENGTH, A_WIDTH, A_ARRAYS, A_VALID = 0, 2, 4, 6, 8, 18  # column of each field's start
AGENT_COLUMNS = 20
P_TYPE, P_X, P_Y = 0, 2, 4
POLY_COLUMNS = 6
# per segment: id, dt, map, map_id spans, then counts
S_ID, S_DT, S_MAP, S_MAP_ID, S_AGENTS, S_POLYS = 0, 2, 4, 6, 8, 9
SEG_COLUMNS = 10


@compiled
def _varint(buf, pos, end):
    """(value, next position), or (-1, -1) when truncated or longer than 63 bits."""
    value = 0
    shift = 0
    while pos < end:
        b = np.int64(buf[pos])
        pos += 1
        if shift > 56:
            return -1, -1
        value |= (b & 0x7F) << shift
        if b < 0x80:
            return value, pos
        shift += 7
    return -1, -1


@compiled
def _next_field(buf, pos, end):
    """(field number, wire type, value start, value length) of the field at pos: fixed64 and
    length-delimited values only (all this reader takes); number -1 when the bytes are cut short
    or the wire type is another."""
    key, pos = _varint(buf, pos, end)
    if pos < 0:
        return -1, -1, -1, -1
    number, wire = key >> 3, key & 7
    if wire == 1 and pos + 8 <= end:
        return number, wire, pos, 8
    if wire == 2:
        length, pos = _varint(buf, pos, end)
        if pos >= 0 and length <= end - pos:
            return number, wire, pos, length
    return -1, -1, -1, -1


@compiled
def _record(table, row, columns, kinds, number, wire, start, length):
    """Put a field's span into table[row, 2 c : 2 c + 2], c = columns[number]; False for a field
    not read here, of another wire type, or seen before (last-one-wins or merging: protobuf's)."""
    if number <= 0 or number >= len(columns) or columns[number] < 0 or kinds[number] != wire:
        return False
    c = 2 * columns[number]
    if table[row, c] >= 0:
        return False
    table[row, c], table[row, c + 1] = start, length
    return True


@compiled
def _fields(buf, start, end, table, row, columns, kinds):
    """Record where each field of one message lies (`_record`, one row of `table`); False for
    anything not read here."""
    pos = start
    while pos < end:
        number, wire, s, length = _next_field(buf, pos, end)
        if number < 0 or not _record(table, row, columns, kinds, number, wire, s, length):
            return False
        pos = s + length
    return pos == end


@compiled
def _messages(buf, start, end, number, table, columns, kinds):
    """The repeated message field `number` filling consecutive rows of `table` (its own fields
    by `_fields`); the rows written, or -1 for anything else in the bytes or more rows than fit."""
    pos, n = start, 0
    while pos < end:
        got, wire, s, length = _next_field(buf, pos, end)
        if got != number or wire != 2 or n >= table.shape[0]:
            return -1
        table[n, :] = -1
        if not _fields(buf, s, s + length, table, n, columns, kinds):
            return -1
        n += 1
        pos = s + length
    return n


@compiled
def _scan(buf, start, end, seg, agents, polys, seg_cols, seg_kinds, agent_cols, agent_kinds, poly_cols,
          poly_kinds):
    """One Segment message: its own fields into seg (one row), every agent's into agents, every
    polyline's into polys (rows in order). False when the message is not in the form read here
    (more agents or polylines than the tables hold included: the reference path says so)."""
    seg[0, :] = -1
    seg[0, S_AGENTS], seg[0, S_POLYS] = 0, 0
    pos = start
    while pos < end:
        number, wire, s, length = _next_field(buf, pos, end)
        if number < 0:
            return False
        if number == SEG_AGENTS:  # the one repeated field: agents, each its own message
            n = seg[0, S_AGENTS]
            if wire != 2 or n >= agents.shape[0]:
                return False
            agents[n, :] = -1
            if not _fields(buf, s, s + length, agents, n, agent_cols, agent_kinds):
                return False
            seg[0, S_AGENTS] = n + 1
        elif not _record(seg, 0, seg_cols, seg_kinds, number, wire, s, length):
            return False
        pos = s + length
    if pos != end or (seg[0, S_MAP] >= 0 and seg[0, S_MAP_ID] >= 0):
        return False
    if seg[0, S_MAP] >= 0:  # MapData: repeated Polyline messages
        k = _messages(buf, seg[0, S_MAP], seg[0, S_MAP] + seg[0, S_MAP + 1], MAP_POLYLINES, polys,
                      poly_cols, poly_kinds)
        if k < 0:
            return False
        seg[0, S_POLYS] = k
    return True


@compiled
def _copy_doubles(buf, start, count, out, first, stride):
    """count little-endian doubles from buf[start:] into out (a flat uint8 view of a float64
    array) at elements first, first + stride, ... (byte copies: the wire is unaligned)."""
    for i in range(count):
        src, dst = start + 8 * i, 8 * (first + i * stride)
        for b in range(8):
            out[dst + b] = buf[src + b]


@compiled
def _fill(buf, agents, n, t, stacked_u8, polys, k, points_u8, valid):
    """The agents' five histories into stacked (5, n, t), their valid flags into valid (n, t)
    (False where a flag byte is not 0 or 1, which the caller then refuses), and the polylines'
    points into points (K, 2): x then y of each point."""
    for i in range(n):
        for f in range(5):
            _copy_doubles(buf, agents[i, A_ARRAYS + 2 * f], t, stacked_u8, (f * n + i) * t, 1)
        if agents[i, A_VALID] >= 0:
            s = agents[i, A_VALID]
            for j in range(t):
                b = buf[s + j]
                if b > 1:
                    return False
                valid[i, j] = b == 1
    row = 0
    for q in range(k):
        m = polys[q, P_X + 1] // 8
        if m:
            _copy_doubles(buf, polys[q, P_X], m, points_u8, 2 * row, 2)
            _copy_doubles(buf, polys[q, P_Y], m, points_u8, 2 * row + 1, 2)
        row += m
    return True


@compiled
def _split(buf, out):
    """ScoreRequest bytes -> the (start, length) of each Segment in out; the count, or -1."""
    pos, end, n = 0, len(buf), 0
    while pos < end:
        number, wire, s, length = _next_field(buf, pos, end)
        if number != REQUEST_SEGMENTS or wire != 2 or n >= out.shape[0]:
            return -1
        out[n, 0], out[n, 1] = s, length
        n += 1
        pos = s + length
    return n


def _table(entries: dict[int, tuple[int, int]], size: int) -> tuple[np.ndarray, np.ndarray]:
    """Per field number: its column in a span table and the wire type it must have (-1: not read)."""
    columns, kinds = np.full(size, -1, np.int64), np.full(size, -1, np.int64)
    for number, (column, kind) in entries.items():
        columns[number], kinds[number] = column, kind
    return columns, kinds


_SEG = _table({SEG_ID: (S_ID // 2, 2), SEG_DT: (S_DT // 2, 1), SEG_MAP: (S_MAP // 2, 2),
               SEG_MAP_ID: (S_MAP_ID // 2, 2)}, 6)
_AGENT = _table({AGENT_ID: (A_ID // 2, 2), AGENT_TYPE: (A_TYPE // 2, 2), AGENT_LENGTH: (A_LENGTH // 2, 1),
                 AGENT_WIDTH: (A_WIDTH // 2, 1), AGENT_VALID: (A_VALID // 2, 2),
                 **{f: (A_ARRAYS // 2 + i, 2) for i, f in enumerate(AGENT_ARRAYS)}}, 11)
_POLY = _table({POLY_TYPE: (P_TYPE // 2, 2), POLY_X: (P_X // 2, 2), POLY_Y: (P_Y // 2, 2)}, 4)


class WireSegment:
    """A Segment's fields as read from its bytes: what `FastValidator._finish` takes."""

    __slots__ = ("id", "dt", "agent_ids", "agent_types", "length", "width", "stacked", "valid",
                 "poly_types", "counts", "points", "map_id")


def split_request(raw: bytes, max_segments: int) -> list[tuple[int, int]] | None:
    """The (start, length) of every Segment of ScoreRequest bytes, None when not in plain form or
    when there are more than max_segments (the message path then answers)."""
    out = np.empty((max_segments + 1, 2), np.int64)
    n = _split(np.frombuffer(raw, np.uint8), out)
    return None if n < 0 or n > max_segments else [(int(s), int(k)) for s, k in out[:n]]


def read_segment(raw: bytes, start: int, length: int, max_agents: int, max_polylines: int,
                 default_dt: float) -> WireSegment | None:
    """One Segment message in raw[start:start + length], or None (see the module docstring)."""
    buf = np.frombuffer(raw, np.uint8)
    seg = np.empty((1, SEG_COLUMNS), np.int64)
    agents = np.empty((max_agents, AGENT_COLUMNS), np.int64)
    polys = np.empty((max_polylines, POLY_COLUMNS), np.int64)
    if not _scan(buf, start, start + length, seg, agents, polys, *_SEG, *_AGENT, *_POLY):
        return None
    n, k = int(seg[0, S_AGENTS]), int(seg[0, S_POLYS])
    agents, polys = agents[:n], polys[:k]
    if n == 0:
        return None
    arrays = agents[:, A_ARRAYS + 1:A_ARRAYS + 10:2]  # byte lengths of x, y, vx, vy, heading (-1: absent)
    t = int(arrays[0, 0]) // 8
    if t < 1 or (arrays != 8 * t).any():
        return None  # empty, uneven or odd lengths: the message path names the field
    has_valid = agents[:, A_VALID] >= 0
    if (agents[has_valid, A_VALID + 1] != t).any() or (polys[:, P_X + 1] != polys[:, P_Y + 1]).any() or (
            polys[:, P_X + 1] % 8).any():
        return None
    counts = (polys[:, P_X + 1] // 8).astype(np.int64)
    stacked = np.empty((5, n, t))
    points = np.empty((int(counts.sum()), 2))
    valid = np.ones((n, t), dtype=bool)
    if not _fill(buf, agents, n, t, stacked.reshape(-1).view(np.uint8), polys, k,
                 points.reshape(-1).view(np.uint8), valid):
        return None
    out = WireSegment()
    try:
        out.id = texts(raw, seg, S_ID)[0]
        out.map_id = texts(raw, seg, S_MAP_ID)[0] if seg[0, S_MAP_ID] >= 0 else None
        out.agent_ids, out.agent_types = texts(raw, agents, A_ID), texts(raw, agents, A_TYPE)
        out.poly_types = texts(raw, polys, P_TYPE)
    except UnicodeDecodeError:
        return None
    out.dt = _DOUBLE.unpack_from(raw, int(seg[0, S_DT]))[0] if seg[0, S_DT] >= 0 else default_dt
    out.length, out.width = _doubles(raw, agents, A_LENGTH), _doubles(raw, agents, A_WIDTH)
    out.stacked, out.counts, out.points = stacked, counts.tolist(), points
    out.valid = valid if has_valid.any() else None
    return out


def texts(raw: bytes, rows: np.ndarray, column: int) -> list[str]:
    """One string field of every row ("" where absent, proto3's default)."""
    spans = zip(rows[:, column].tolist(), rows[:, column + 1].tolist(), strict=True)
    return [raw[s:s + k].decode("utf-8") if s >= 0 else "" for s, k in spans]


def _doubles(raw: bytes, rows: np.ndarray, column: int) -> np.ndarray:
    """One double field of every row (0.0 where absent, proto3's default)."""
    return np.array([_DOUBLE.unpack_from(raw, s)[0] if s >= 0 else 0.0 for s in rows[:, column].tolist()])


def warm_up() -> None:
    """Compile (or load from the disk cache) every loop now, so that no request pays for it: a
    request of one whole segment (agent fields, valid flags, a polyline) runs through them all."""
    from service import grpc_stubs

    pb2, _ = grpc_stubs.load()
    one = [0.0, 1.0]
    agent = pb2.Agent(id="a", type="car", length=4.0, width=2.0, x=one, y=one, vx=one, vy=one, heading=one,
                      valid=[True, True])
    polyline = pb2.Polyline(type="other", x=one, y=one)
    seg = pb2.Segment(id="s", agents=[agent], map=pb2.MapData(polylines=[polyline]))
    raw = pb2.ScoreRequest(segments=[seg]).SerializeToString()
    (start, length), = split_request(raw, 1)
    if read_segment(raw, start, length, 1, 1, 0.1) is None:
        raise RuntimeError("wire_read.warm_up: the reader refused a plain segment")
