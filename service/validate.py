"""Fast request validation: JSON dicts and protobuf messages -> ValidatedSegment in one pass.

The rules are the API's (service/schemas.py, which also serves the OpenAPI schema), checked on
whole numpy arrays instead of a pydantic model per agent: the numeric histories of all agents of
a segment are converted to one (5, N, T) float64 array and range-checked at once, the protobuf
repeated doubles are read straight into numpy with `np.fromiter` (upb's repeated containers
expose no buffer, so `np.frombuffer` cannot take them; `np.fromiter` with the count is 2.5x
faster than `np.asarray` on them: 1.8 vs 4.6 us for 10 values). A segment that passes is a
`model.features.ValidatedSegment` (normalised exactly as `validate_segment` would, so
`build_features` does not check it again). gRPC segments are first read straight from their
bytes (`from_wire`, service/wire_read.py: no message objects at all); what that reader does not
take goes through protobuf and `from_proto`. JSON bodies likewise (`from_json_body`,
service/json_read.py), else orjson and `from_json`.

Anything these checks do not accept with certainty (a bad value, an unexpected type, an unknown
map_id, ...) returns None, and the caller runs the reference path (pydantic, then
`validate_segment`) on it, which accepts it or raises the InputError naming the field and index
(e.g. `agents[3].vx[7]`). So error answers are the reference path's, word for word, and valid
input never meets pydantic.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np

from model.features import POLYLINE_TYPES, Polyline, PolylineSet, ValidatedSegment, scene_origin
from risk_labels.types import normalise_agent_type
from service import json_read, wire_read
from service.schemas import MAX_ID_CHARS, MAX_SIZE_M, MAX_SPEED_MS, InputLimits

ARRAY_FIELDS = ("x", "y", "vx", "vy", "heading")
MAX_ANGLE = 1e3  # rad, as schemas.Angle
_SEGMENT_KEYS = frozenset({"id", "dt", "agents", "map", "map_id"})
_AGENT_KEYS = frozenset({"id", "type", "length", "width", *ARRAY_FIELDS, "valid"})
_AGENT_REQUIRED = frozenset({"id", "type", "length", "width", *ARRAY_FIELDS})
_POLYLINE_KEYS = frozenset({"type", "points"})
_NUMBER_TYPES = frozenset({float, int, np.float64})  # strict float: int is accepted, bool and str are not
_POLYLINE_TYPE_SET = frozenset(POLYLINE_TYPES)
_SEQUENCE_TYPES = frozenset({list, tuple})
_NO_POINTS = np.zeros((0, 2))


class _Reject(Exception):
    """Not certainly valid: the reference path decides (and names the error)."""


_NOT_CERTAIN = (_Reject, TypeError, ValueError, OverflowError, KeyError, AttributeError)  # -> reference path


def _numbers(values: Any) -> bool:
    return type(values) is list and set(map(type, values)) <= _NUMBER_TYPES


def _id_ok(value: Any) -> bool:
    return type(value) is str and 0 < len(value) <= MAX_ID_CHARS


class FastValidator:
    """Validates one server's segments against its limits; `maps` as ScoringCore's (MapIndex)."""

    def __init__(self, limits: InputLimits, maps: Mapping[str, Any], map_radius_m: float) -> None:
        self.limits = limits
        self.maps = maps
        self.map_radius_m = map_radius_m
        self._types: dict[str, str] = {}  # agent type as sent -> canonical (cache of normalise)
        self.accepted = 0  # segments validated here
        self.deferred = 0  # segments left to the reference path

    # -- entry points ----------------------------------------------------------------------

    def from_json(self, d: Any) -> ValidatedSegment | None:
        """A JSON segment (dict from orjson) -> ValidatedSegment, or None (use the reference path)."""
        return self._attempt(self._json, d)

    def from_proto(self, m: Any) -> ValidatedSegment | None:
        """A riskscreen.v1.Segment message -> ValidatedSegment, or None (use the reference path)."""
        return self._attempt(self._proto, m)

    def from_wire(self, raw: bytes, start: int = 0, length: int | None = None) -> ValidatedSegment | None:
        """Segment message bytes raw[start:start + length] -> ValidatedSegment, read without a
        message object (service.wire_read), or None: then parse the bytes with protobuf and call
        `from_proto` (which takes the reference path for anything it does not accept). Not
        counted as deferred: the message path that follows counts."""
        lim = self.limits
        w = wire_read.read_segment(raw, start, len(raw) - start if length is None else length, lim.max_agents,
                                   lim.max_polylines, lim.dt)
        if w is None:
            return None
        try:
            seg = self._finish_read(w)
        except _NOT_CERTAIN:
            return None
        self.accepted += 1
        return seg

    def from_json_body(self, body: bytes) -> tuple[bool, list[ValidatedSegment]] | None:
        """A POST /score body read straight from its bytes (service.json_read, no Python objects
        per number): (whether it is a list, its segments), or None: then parse the body and call
        `from_json` per segment (which takes the reference path for anything it does not accept).
        All segments or none, as `ScoringCore.prepare_request`. Not counted as deferred: the
        parsed path that follows counts."""
        lim = self.limits
        read = json_read.read_body(body, lim.max_segments_per_request, lim.max_agents, lim.dt)
        if read is None:
            return None
        listed, segments = read
        try:
            out = [self._finish_read(w) for w in segments]
        except _NOT_CERTAIN:
            return None
        self.accepted += len(out)
        return listed, out

    def _attempt(self, fn: Callable[[Any], ValidatedSegment], value: Any) -> ValidatedSegment | None:
        try:
            seg = fn(value)
        except _NOT_CERTAIN:
            self.deferred += 1
            return None
        self.accepted += 1
        return seg

    # -- the two input shapes --------------------------------------------------------------

    def _json(self, d: Any) -> ValidatedSegment:
        lim = self.limits
        if type(d) is not dict or not d.keys() <= _SEGMENT_KEYS:
            raise _Reject
        agents = d.get("agents")
        if type(agents) is not list or not 1 <= len(agents) <= lim.max_agents:
            raise _Reject
        for a in agents:
            if type(a) is not dict or not _AGENT_REQUIRED <= a.keys() <= _AGENT_KEYS:
                raise _Reject
        sizes = [a["length"] for a in agents]
        widths = [a["width"] for a in agents]
        if not (_numbers(sizes) and _numbers(widths)):
            raise _Reject
        rows = [a[name] for a in agents for name in ARRAY_FIELDS]
        if not all(map(_numbers, rows)):
            raise _Reject
        n, t = len(agents), len(rows[0])
        if set(map(len, rows)) != {t}:
            raise _Reject
        # one (5, N, T) array for all histories, read in one pass
        flat = np.fromiter(itertools.chain.from_iterable(rows), np.float64, len(rows) * t)
        stacked = flat.reshape(n, len(ARRAY_FIELDS), t).transpose(1, 0, 2)
        valid = None
        flags = [a.get("valid") for a in agents]
        if any(f is not None for f in flags):
            vrows = []
            for f in flags:
                if f is None:
                    vrows.append([True] * t)
                elif type(f) is list and set(map(type, f)) <= {bool}:
                    vrows.append(f)
                else:
                    raise _Reject
            valid = np.array(vrows, dtype=bool)
        poly_types: list[Any] = []
        counts: list[int] = []
        points = _NO_POINTS
        map_id = d.get("map_id")
        if d.get("map") is not None:
            if map_id is not None:
                raise _Reject
            m = d["map"]
            if type(m) is not dict or not m.keys() <= {"polylines"}:
                raise _Reject
            plist = m.get("polylines", [])
            if type(plist) is not list:
                raise _Reject
            lists = []
            for p in plist:
                if type(p) is not dict or p.keys() != _POLYLINE_KEYS or type(p["points"]) is not list:
                    raise _Reject
                lists.append(p["points"])
            poly_types = [p["type"] for p in plist]
            counts = list(map(len, lists))
            every = list(itertools.chain.from_iterable(lists))
            if not set(map(type, every)) <= _SEQUENCE_TYPES:
                raise _Reject
            if not set(map(type, itertools.chain.from_iterable(every))) <= _NUMBER_TYPES:
                raise _Reject
            if every:
                if set(map(len, every)) != {2}:
                    raise _Reject
                flat = np.fromiter(itertools.chain.from_iterable(every), np.float64, 2 * len(every))
                points = flat.reshape(-1, 2)
        dt = d.get("dt", lim.dt)
        if type(dt) not in _NUMBER_TYPES:
            raise _Reject
        return self._finish(
            d.get("id"),
            float(dt),
            [a["id"] for a in agents],
            [a["type"] for a in agents],
            np.array(sizes, dtype=np.float64),
            np.array(widths, dtype=np.float64),
            stacked,
            valid,
            poly_types,
            counts,
            points,
            map_id,
        )

    def _proto(self, m: Any) -> ValidatedSegment:
        lim = self.limits
        agents = m.agents
        n = len(agents)
        if not 1 <= n <= lim.max_agents:
            raise _Reject
        t = len(agents[0].x)
        stacked = np.empty((len(ARRAY_FIELDS), n, t), dtype=np.float64)
        for i, a in enumerate(agents):
            for k, name in enumerate(ARRAY_FIELDS):
                field = getattr(a, name)
                if len(field) != t:
                    raise _Reject
                stacked[k, i] = np.fromiter(field, np.float64, t)  # packed doubles straight in
        valid = None
        if any(len(a.valid) for a in agents):
            valid = np.ones((n, t), dtype=bool)
            for i, a in enumerate(agents):
                if len(a.valid):
                    if len(a.valid) != t:
                        raise _Reject
                    valid[i] = np.fromiter(a.valid, bool, t)
        poly_types: list[Any] = []
        counts: list[int] = []
        points = _NO_POINTS
        which = m.WhichOneof("map_source")
        map_id = m.map_id if which == "map_id" else None
        if which == "map":
            polys = m.map.polylines
            poly_types = [p.type for p in polys]
            counts = [len(p.x) for p in polys]
            if counts != [len(p.y) for p in polys]:
                raise _Reject
            total = sum(counts)
            points = np.empty((total, 2), dtype=np.float64)
            points[:, 0] = np.fromiter(itertools.chain.from_iterable(p.x for p in polys), np.float64, total)
            points[:, 1] = np.fromiter(itertools.chain.from_iterable(p.y for p in polys), np.float64, total)
        return self._finish(
            m.id,
            m.dt if m.HasField("dt") else lim.dt,
            [a.id for a in agents],
            [a.type for a in agents],
            np.fromiter((a.length for a in agents), np.float64, n),
            np.fromiter((a.width for a in agents), np.float64, n),
            stacked,
            valid,
            poly_types,
            counts,
            points,
            map_id,
        )

    # -- the checks all share --------------------------------------------------------------

    def _finish_read(self, w: wire_read.WireSegment) -> ValidatedSegment:
        """A segment read from bytes (protobuf or JSON) -> ValidatedSegment, or _Reject."""
        return self._finish(w.id, w.dt, w.agent_ids, w.agent_types, w.length, w.width, w.stacked, w.valid,
                            w.poly_types, w.counts, w.points, w.map_id)

    def _canonical_type(self, name: Any) -> str:
        if type(name) is not str:
            raise _Reject
        known = self._types.get(name)
        if known is None:
            known = normalise_agent_type(name)  # ValueError for an unknown type
            if len(self._types) < 1024:
                self._types[name] = known
        return known

    def _finish(
        self,
        sid: Any,
        dt: float,
        ids: list[Any],
        types: list[Any],
        length: np.ndarray,
        width: np.ndarray,
        stacked: np.ndarray,
        valid: np.ndarray | None,
        poly_types: list[Any],
        counts: list[int],
        points: np.ndarray,
        map_id: Any,
    ) -> ValidatedSegment:
        """`stacked` (5, N, T): ARRAY_FIELDS in order; polylines as `counts` consecutive rows of
        `points` (K, 2) with their `poly_types`."""
        lim = self.limits
        _, n, t = stacked.shape
        h = lim.history
        if not _id_ok(sid) or not 1 <= t <= h or len(ids) != n:
            raise _Reject
        if not (math.isfinite(dt) and dt > 0 and abs(dt - lim.dt) <= lim.dt_tolerance):
            raise _Reject
        if not all(map(_id_ok, ids)) or len(set(ids)) != n:
            raise _Reject
        canonical = [self._canonical_type(x) for x in types]
        sizes = np.concatenate([length, width])
        if not ((sizes > 0) & (sizes <= MAX_SIZE_M)).all():  # NaN fails both
            raise _Reject
        c = lim.max_coordinate_m
        bounds = np.array([c, c, MAX_SPEED_MS, MAX_SPEED_MS, MAX_ANGLE])[:, None, None]
        if not (np.abs(stacked) <= bounds).all():  # NaN and inf fail
            raise _Reject
        if valid is not None and (valid.shape != (n, t) or not valid.any(axis=1).all()):
            raise _Reject
        if len(poly_types) > lim.max_polylines or not set(poly_types) <= _POLYLINE_TYPE_SET:
            raise _Reject
        if counts and not 2 <= min(counts) <= max(counts) <= lim.max_points_per_polyline:
            raise _Reject
        if points.shape != (sum(counts), 2) or not (np.abs(points) <= c).all():
            raise _Reject
        kept: Sequence[Polyline] = PolylineSet(poly_types, points, counts)
        raw_valid = np.ones((n, t), dtype=bool) if valid is None else valid
        if map_id is not None:
            index = self.maps.get(map_id) if _id_ok(map_id) else None
            if index is None or not index.types_ok or not index.max_abs <= c:
                raise _Reject
            last = np.argmax(np.cumsum(raw_valid, axis=1), axis=1)  # as ScoringCore.to_segment
            rows = np.arange(n)
            x, y = stacked[0], stacked[1]
            origin = scene_origin(x[rows, last], y[rows, last], raw_valid[:, -1])
            kept = index.near(origin, self.map_radius_m)  # a PolylineSet: the map's types are ok
        # normalise as validate_segment does: left-pad to H as unobserved, zeros where not valid
        pad = h - t
        full_valid = np.zeros((n, h), dtype=bool)
        full_valid[:, pad:] = raw_valid
        full = np.zeros((len(ARRAY_FIELDS), n, h))
        full[:, :, pad:] = stacked
        full = np.where(full_valid, full, 0.0)
        return ValidatedSegment(
            id=sid,
            dt=float(dt),
            agent_ids=[str(i) for i in ids],
            agent_types=canonical,
            length=length,
            width=width,
            valid=full_valid,
            polylines=kept,
            **{name: full[k] for k, name in enumerate(ARRAY_FIELDS)},
        )
