"""What both protocols share: parse and check segments, queue them, wait, format results.

HTTP and gRPC turn their own request shapes into plain dicts of the JSON segment format, then
call `ScoringCore`; so both protocols validate with the same rules and report the same errors.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import ValidationError

from model.features import (
    POLYLINE_TYPES,
    Polyline,
    PolylineSet,
    Segment,
    SegmentError,
    scene_origin,
    validate_segment,
)
from service.batcher import Batcher, BatchPolicy
from service.config import ServiceConfig, decode_overlap_on
from service.errors import ComputeFailed, DeadlineExceeded, Draining, QueueFull, ServiceError
from service.metrics import Metrics
from service.runtime import ModelRuntime
from service.schemas import EXPLANATION_FIELDS, InputLimits, Schemas, build_schemas, error_list
from service.validate import FastValidator

log = logging.getLogger("riskscreen.service")

__all__ = [
    "ComputeFailed",
    "DeadlineExceeded",
    "Draining",
    "InputError",
    "MapIndex",
    "QueueFull",
    "ScoringCore",
]


class InputError(ServiceError):
    """Invalid request content (422 / INVALID_ARGUMENT); `errors` = [{"field", "msg", "type"}],
    the first one in `str()`."""

    http_status, code, rejected_reason = 422, "INVALID_ARGUMENT", "invalid"

    def __init__(self, errors: list[dict[str, Any]]) -> None:
        self.errors = self.detail = errors
        first = errors[0] if errors else {"field": "body", "msg": "invalid request"}
        super().__init__(f"{first['field']}: {first['msg']}")

    @property
    def field(self) -> str:
        return self.errors[0]["field"] if self.errors else "body"

    @classmethod
    def one(cls, field: str, msg: str, kind: str = "value_error") -> InputError:
        return cls([{"field": field, "loc": field.split("."), "msg": msg, "type": kind}])


class MapIndex:
    """A map loaded at start, indexed once: polyline bounding boxes (so a segment's crop is one
    vector test), and whether its types and coordinates pass the segment rules (so the fast
    validator need not check the map's polylines per request)."""

    def __init__(self, polylines: list[Polyline]) -> None:
        self.polylines = polylines
        if polylines:
            self.lo = np.array([np.asarray(p.points).min(axis=0) for p in polylines])
            self.hi = np.array([np.asarray(p.points).max(axis=0) for p in polylines])
            both = np.concatenate([self.lo, self.hi])
            self.max_abs = float(np.abs(both).max()) if np.isfinite(both).all() else math.inf
        else:
            self.lo = self.hi = np.zeros((0, 2))
            self.max_abs = 0.0
        self.types_ok = all(  # types and shapes validate_segment accepts
            p.type in POLYLINE_TYPES and np.ndim(p.points) == 2 and np.shape(p.points)[1] == 2
            and len(p.points) >= 2
            for p in polylines
        )

        # the whole map as one float64 set, where its polylines are ones a segment may carry, so
        # that a segment's crop is one gather of points (else `near` lists them for validation)
        self.packed = PolylineSet.of([Polyline(p.type, np.asarray(p.points, dtype=np.float64))
                                      for p in polylines]) if self.types_ok else None

    def near(self, center: np.ndarray, radius: float) -> Sequence[Polyline]:
        """The polylines whose bounding box comes within `radius` of `center`, in map order."""
        nearest = np.clip(center[None, :], self.lo, self.hi)
        keep = np.flatnonzero(np.hypot(*(nearest - center[None, :]).T) <= radius)
        if self.packed is not None:
            return self.packed.take(keep)
        return [self.polylines[i] for i in keep]


def load_maps(folder: str) -> dict[str, MapIndex]:
    """Every `<name>.osm` in `folder`, keyed by name (the segment's map_id)."""
    if not folder:
        return {}
    from model.maps import MAP_SUFFIX, load_map

    path = Path(folder)
    if not path.is_dir():
        raise FileNotFoundError(f"--maps {path}: not a folder")
    maps = {}
    for f in sorted(path.glob(f"*{MAP_SUFFIX}")):
        m = load_map(f)
        maps[m.name] = MapIndex(list(m.polylines))
    log.info(json.dumps({"event": "maps_loaded", "folder": str(path), "maps": sorted(maps)}))
    return maps


@dataclasses.dataclass
class ScoredSegment:
    """One answer: the decoded result plus its timings."""

    result: dict[str, Any]
    queue_ms: float
    compute_ms: float


class ScoringCore:
    """Model, batcher and validation of one server. Build it inside the running event loop."""

    def __init__(
        self,
        cfg: ServiceConfig,
        runtime: ModelRuntime,
        metrics: Metrics,
        maps: dict[str, MapIndex] | None = None,
        scorer: Callable[[Sequence[Segment], int], Any] | None = None,
    ) -> None:
        """`scorer(segments, top_k)`: what the model thread calls per batch, returning the results
        or a second stage (service.batcher); with `--model-process`
        service.model_process.ModelProcess.scorer's. Without one, `runtime.score_in_stages` when
        cfg.decode_overlap resolves on (service.config.decode_overlap_on), else
        `runtime.score` (looked up per batch: a test may replace it)."""
        self.cfg = cfg
        self.runtime = runtime
        self.metrics = metrics
        self.maps = maps or {}
        fc = runtime.feature_config
        self.limits = InputLimits(
            history=fc.history,
            max_agents=runtime.max_agents,
            dt=fc.dt,
            dt_tolerance=fc.dt_tolerance,
            max_coordinate_m=fc.max_coordinate_m,
            max_segments_per_request=cfg.max_segments_per_request,
            max_polylines=cfg.max_polylines_per_segment,
            max_points_per_polyline=cfg.max_points_per_polyline,
            max_payload_bytes=cfg.max_payload_bytes,
        )
        self.schemas: Schemas = build_schemas(self.limits)
        self.validator = FastValidator(self.limits, self.maps, fc.map_radius_m)
        self.top_k = cfg.top_k
        self.scorer = scorer
        self.decode_overlap = scorer is None and decode_overlap_on(cfg.decode_overlap, cfg.workers)
        self.batcher = Batcher(
            self._score_batch,
            BatchPolicy(
                cfg.max_batch_segments,
                cfg.max_batch_agents,
                cfg.max_queue_delay_ms / 1000.0,
                cfg.max_queue_segments,
                batch_sizes=runtime.buckets.batch,
                agent_buckets=runtime.buckets.agents,
                half_backlog=cfg.half_backlog,
                split_for_overlap=scorer is not None and not cfg.whole_batches,
                split_idle_backlog=scorer is None,
            ),
            metrics,
        )
        self.ready = False
        self.draining = False
        self.sink: Any = None  # service.sink.ResultSink with --sink: gets every scored result

    def _score_batch(self, segments: Sequence[Segment]) -> Any:
        """(model thread) One batch: its results, or its second stage (service.batcher)."""
        if self.scorer is not None:
            return self.scorer(segments, self.top_k)
        if self.decode_overlap:
            return self.runtime.score_in_stages(segments, self.top_k)
        return self.runtime.score(segments, self.top_k)

    # -- validation --------------------------------------------------------------------------

    def parse(self, payload: Any, prefix: tuple[Any, ...] = ()) -> list[Any]:
        """A JSON value (one segment or a list) -> validated pydantic segments; InputError if bad."""
        try:
            if isinstance(payload, list):
                return list(self.schemas.segment_list.validate_python(payload))
            return [self.schemas.segment_one.validate_python(payload)]
        except ValidationError as exc:
            errors = error_list(exc)
            if prefix:
                from service.schemas import format_loc

                for e in errors:
                    e["loc"] = list(prefix) + list(e["loc"])
                    e["field"] = format_loc(e["loc"])
            raise InputError(errors) from None

    def prepare(self, payload: Any, field_prefix: str = "") -> tuple[Segment, int]:
        """One JSON segment (a dict) -> (ValidatedSegment, number of agents); InputError if bad.

        The fast validator (service/validate.py) takes what it can accept; anything else goes
        through the reference path (pydantic, then validate_segment), which names the error."""
        seg = self.validator.from_json(payload)
        if seg is not None:
            return seg, seg.num_agents
        return self.to_segment(self.parse(payload)[0], field_prefix)

    def prepare_request(self, payload: Any) -> list[tuple[Segment, int]]:
        """A POST /score body (one segment or a list) -> [(ValidatedSegment, agents)]; InputError.

        All fast or all reference path, so a bad list gets the reference path's full error list."""
        items = payload if isinstance(payload, list) else [payload]
        if 1 <= len(items) <= self.limits.max_segments_per_request:
            fast = []
            for item in items:
                seg = self.validator.from_json(item)
                if seg is None:
                    break
                fast.append((seg, seg.num_agents))
            else:
                return fast
        parsed = self.parse(payload)
        prefix = (lambda i: f"[{i}].") if isinstance(payload, list) else (lambda i: "")
        return [self.to_segment(s, prefix(i)) for i, s in enumerate(parsed)]

    def prepare_body(self, body: bytes) -> tuple[bool, list[tuple[Segment, int]]] | None:
        """A POST /score body read straight from its bytes -> (whether it is a list, [(segment,
        agents)]), or None: then parse it and call `prepare_request`, which answers (or names the
        error). service.json_read says which bodies it reads."""
        read = self.validator.from_json_body(body)
        if read is None:
            return None
        listed, segments = read
        return listed, [(seg, seg.num_agents) for seg in segments]

    def prepare_wire(self, raw: bytes, start: int = 0,
                     length: int | None = None) -> tuple[Segment, int] | None:
        """Segment message bytes raw[start:start + length] -> (ValidatedSegment, agents) read
        straight from the bytes, or None: then decode them and call `prepare_message`, which
        answers (or names the error). A buffer over max_payload_bytes is always left to that path,
        which refuses it."""
        if len(raw) > self.cfg.max_payload_bytes:
            return None
        seg = self.validator.from_wire(raw, start, length)
        return None if seg is None else (seg, seg.num_agents)

    def prepare_message(self, message: Any, index: int | None = None) -> tuple[Segment, int]:
        """A riskscreen.v1.Segment message -> (ValidatedSegment, agents); InputError naming the
        field (prefixed `segments[index].` inside a unary request)."""
        seg = self.validator.from_proto(message)
        if seg is not None:
            return seg, seg.num_agents
        from service.convert import segment_to_dict

        prefix = f"segments[{index}]." if index is not None else ""
        loc = ("segments", index) if index is not None else ()
        parsed = self.parse(segment_to_dict(message, prefix), prefix=loc)[0]
        return self.to_segment(parsed, prefix)

    def to_segment(self, seg: Any, field_prefix: str = "") -> tuple[Segment, int]:
        """A validated pydantic segment -> (normalised model Segment, number of agents)."""
        n, t = len(seg.agents), len(seg.agents[0].x)

        def arr(name: str) -> np.ndarray:
            return np.array([getattr(a, name) for a in seg.agents], dtype=np.float64).reshape(n, t)

        valid = np.array([a.valid if a.valid is not None else [True] * t for a in seg.agents], bool).reshape(
            n, t
        )
        if seg.map is not None:
            polylines = [Polyline(p.type, np.asarray(p.points, dtype=np.float64)) for p in seg.map.polylines]
        else:
            polylines = []
        x, y = arr("x"), arr("y")
        if seg.map_id is not None:
            index = self.maps.get(seg.map_id)
            if index is None:
                hint = "see GET /v1/model for the loaded maps" if self.maps else "this server loaded no maps"
                raise InputError.one(field_prefix + "map_id", f"unknown map {seg.map_id!r} ({hint})")
            last = np.argmax(np.cumsum(valid, axis=1), axis=1)  # last observed frame per agent
            rows = np.arange(n)
            origin = scene_origin(x[rows, last], y[rows, last], valid[:, -1])
            polylines = index.near(origin, self.runtime.feature_config.map_radius_m)
        raw = Segment(
            id=seg.id,
            dt=seg.dt,
            agent_ids=[a.id for a in seg.agents],
            agent_types=[a.type for a in seg.agents],
            length=np.array([a.length for a in seg.agents]),
            width=np.array([a.width for a in seg.agents]),
            x=x,
            y=y,
            vx=arr("vx"),
            vy=arr("vy"),
            heading=arr("heading"),
            valid=valid,
            polylines=polylines,
        )
        try:
            return validate_segment(raw, self.runtime.feature_config), n
        except SegmentError as exc:
            raise InputError.one(field_prefix + exc.field, exc.reason) from None
        except ValueError as exc:  # not from a named check: the segment as a whole
            raise InputError.one(field_prefix + "segment", str(exc)) from None

    # -- scoring -----------------------------------------------------------------------------

    def deadline_from_timeout(self, timeout_s: float | None) -> float:
        if timeout_s is None:
            timeout_s = self.cfg.default_deadline_ms / 1000.0
        return time.perf_counter() + max(0.0, timeout_s)

    async def score(self, prepared: list[tuple[Segment, int]], deadline: float) -> list[ScoredSegment]:
        """Queue the segments (all or none) and wait for every answer.

        Raises QueueFull, Draining, DeadlineExceeded or ComputeFailed (the first error among the
        segments; every job is still awaited so none is left unanswered)."""
        if self.draining:
            self.metrics.rejections.labels("draining").inc(len(prepared))
            raise Draining("the server is shutting down and accepts no new work")
        if not self.ready:
            self.metrics.rejections.labels("not_ready").inc(len(prepared))
            raise Draining("the server is warming up and not ready yet; retry shortly")
        jobs = self.batcher.submit(prepared, deadline)
        outcomes = await self.batcher.results(jobs)
        if self.sink is not None:  # never blocks: a bounded queue in front of the sink's thread
            self.sink.submit([o for o in outcomes if not isinstance(o, BaseException)])
        for o in outcomes:
            if isinstance(o, BaseException):
                raise o
        return [
            ScoredSegment(o, 1000.0 * j.queue_s, 1000.0 * j.compute_s)
            for o, j in zip(outcomes, jobs, strict=True)
        ]

    async def score_one(self, prepared: tuple[Segment, int], deadline: float) -> ScoredSegment:
        return (await self.score([prepared], deadline))[0]

    # -- formatting --------------------------------------------------------------------------

    def result_json(self, scored: ScoredSegment) -> dict[str, Any]:
        """The JSON result (numpy arrays inside: serialise with `service.http_app.dump_json`)."""
        r = scored.result
        return {
            "id": r["id"],
            "scenario_score": float(r["score"]),
            **{name: kind(r[name]) for name, kind in EXPLANATION_FIELDS.items()},
            "agents": [
                {
                    "id": a["id"],
                    "valid": bool(a["valid"]),
                    "risk": np.ascontiguousarray(a["risk"], dtype=np.float64),
                    "trajectories": [
                        {"probability": float(p), "points": np.ascontiguousarray(tr, dtype=np.float64)}
                        for p, tr in zip(a["probabilities"], a["trajectories"], strict=True)
                    ],
                    "conflict_probability": float(a["conflict_probability"]),
                }
                for a in r["agents"]
            ],
            "model_version": self.runtime.version,
            "queue_ms": round(scored.queue_ms, 3),
            "compute_ms": round(scored.compute_ms, 3),
        }

    def model_info(self) -> dict[str, Any]:
        info = self.runtime.describe()
        info.pop("path", None)  # no file system paths in answers (the start-up log has it)
        info["limits"] = self.limits.as_dict()
        info["top_k"] = self.top_k
        info["maps"] = sorted(self.maps)
        info["batching"] = {
            "max_batch_segments": self.cfg.max_batch_segments,
            "max_batch_agents": self.cfg.max_batch_agents,
            "max_queue_delay_ms": self.cfg.max_queue_delay_ms,
            "max_queue_segments": self.cfg.max_queue_segments,
            "default_deadline_ms": self.cfg.default_deadline_ms,
            "decode_overlap": self.decode_overlap,  # resolved: whether this worker overlaps decoding
        }
        return info
