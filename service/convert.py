"""Protobuf <-> the JSON segment/result format (used by the gRPC server and the client).

The server converts each incoming message to the JSON format first, so that gRPC input is
checked by exactly the same pydantic rules as HTTP input.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from service.core import InputError, ScoredSegment
from service.schemas import EXPLANATION_FIELDS


def agent_to_dict(a: Any) -> dict[str, Any]:
    return {
        "id": a.id,
        "type": a.type,
        "length": a.length,
        "width": a.width,
        "x": list(a.x),
        "y": list(a.y),
        "vx": list(a.vx),
        "vy": list(a.vy),
        "heading": list(a.heading),
        "valid": list(a.valid) if len(a.valid) else None,
    }


def segment_to_dict(m: Any, field_prefix: str = "") -> dict[str, Any]:
    """A Segment message -> the JSON segment dict (unset optional fields left out)."""
    d: dict[str, Any] = {"id": m.id, "agents": [agent_to_dict(a) for a in m.agents]}
    if m.HasField("dt"):
        d["dt"] = m.dt
    which = m.WhichOneof("map_source")
    if which == "map":
        polylines = []
        for j, p in enumerate(m.map.polylines):
            if len(p.x) != len(p.y):
                raise InputError.one(
                    f"{field_prefix}map.polylines[{j}].y", f"has {len(p.y)} entries but x has {len(p.x)}"
                )
            polylines.append({"type": p.type, "points": [[x, y] for x, y in zip(p.x, p.y, strict=True)]})
        d["map"] = {"polylines": polylines}
    elif which == "map_id":
        d["map_id"] = m.map_id
    return d


def dict_to_segment(pb2: Any, d: dict[str, Any]) -> Any:
    """The JSON segment dict -> a Segment message (for clients)."""
    seg = pb2.Segment(id=str(d.get("id", "")))
    if d.get("dt") is not None:
        seg.dt = float(d["dt"])
    for a in d.get("agents", []):
        agent = seg.agents.add(
            id=str(a.get("id", "")),
            type=str(a.get("type", "")),
            length=float(a.get("length", 0.0)),
            width=float(a.get("width", 0.0)),
        )
        for name in ("x", "y", "vx", "vy", "heading"):
            getattr(agent, name).extend(float(v) for v in a.get(name, []))
        if a.get("valid") is not None:
            agent.valid.extend(bool(v) for v in a["valid"])
    if d.get("map") is not None:
        seg.map.SetInParent()
        for p in d["map"].get("polylines", []):
            pts = np.asarray(p.get("points", []), dtype=np.float64).reshape(-1, 2)
            seg.map.polylines.add(type=str(p.get("type", "")), x=pts[:, 0].tolist(), y=pts[:, 1].tolist())
    elif d.get("map_id") is not None:
        seg.map_id = str(d["map_id"])
    return seg


def scored_to_result(pb2: Any, scored: ScoredSegment, model_version: str) -> Any:
    """A decoded result -> a Result message."""
    r = scored.result
    out = pb2.Result(
        id=r["id"],
        scenario_score=float(r["score"]),
        model_version=model_version,
        queue_ms=scored.queue_ms,
        compute_ms=scored.compute_ms,
        **{name: kind(r[name]) for name, kind in EXPLANATION_FIELDS.items()},
    )
    for a in r["agents"]:
        ar = out.agents.add(id=a["id"], valid=bool(a["valid"]),
                            conflict_probability=float(a["conflict_probability"]))
        ar.risk.extend(np.asarray(a["risk"], dtype=np.float64).tolist())
        tr = np.asarray(a["trajectories"], dtype=np.float64)  # (k, F, 2): one conversion per agent
        xs, ys = tr[..., 0].tolist(), tr[..., 1].tolist()
        probs = np.asarray(a["probabilities"], dtype=np.float64).tolist()
        for p, x, y in zip(probs, xs, ys, strict=True):
            ar.trajectories.add(probability=p, x=x, y=y)
    return out


def error_result(pb2: Any, segment_id: str, code: str, message: str, field: str = "") -> Any:
    return pb2.Result(id=segment_id, error=pb2.Error(code=code, message=message, field=field))


def result_to_dict(r: Any) -> dict[str, Any]:
    """A Result message -> the HTTP JSON result dict (or {"id", "error": {...}} for an error result)."""
    if r.HasField("error"):
        return {
            "id": r.id,
            "error": {"code": r.error.code, "message": r.error.message, "field": r.error.field},
        }
    return {
        "id": r.id,
        "scenario_score": r.scenario_score,
        **{name: getattr(r, name) for name in EXPLANATION_FIELDS},
        "agents": [
            {
                "id": a.id,
                "valid": a.valid,
                "risk": list(a.risk),
                "trajectories": [
                    {"probability": t.probability, "points": [[x, y] for x, y in zip(t.x, t.y, strict=True)]}
                    for t in a.trajectories
                ],
                "conflict_probability": a.conflict_probability,
            }
            for a in r.agents
        ],
        "model_version": r.model_version,
        "queue_ms": r.queue_ms,
        "compute_ms": r.compute_ms,
    }
