"""Request and response models of the scoring API (HTTP JSON; gRPC messages are checked with the same).

The limits come from the served model (history length, agents per segment, dt) and from
ServiceConfig, so the classes are built per server by `build_schemas(limits)`; the OpenAPI
schema at /docs then shows the real limits. Validation errors name the field and the reason.
"""

from __future__ import annotations

import dataclasses
from typing import Annotated, Any

from pydantic import BaseModel, ConfigDict, Field, StrictBool, TypeAdapter, field_validator, model_validator

from model.features import POLYLINE_TYPES
from risk_labels.types import AGENT_TYPE_ALIASES, AGENT_TYPES, normalise_agent_type

EXPLANATION_FIELDS: dict[str, type] = {
    "conflict_probability": float, "calibrated": bool, "driver": str, "counterpart": str,
    "peak_t_s": float, "risk_peak": float, "conflict_max": float, "pred_conflict": float,
    "pred_inv_ttc": float,
}
"""Per-segment fields of a result beside `scenario_score` (decode_outputs' keys, the proto's and
the JSON's names): the calibrated probability, the explanation and the fusion's evidence."""


@dataclasses.dataclass(frozen=True)
class InputLimits:
    """What one request may contain (shown in /v1/model and the OpenAPI schema)."""

    history: int  # most history frames per agent (the model's H); fewer are left-padded as unobserved
    max_agents: int  # agents per segment
    dt: float  # s, the model's sampling period
    dt_tolerance: float  # s
    max_coordinate_m: float  # |x|, |y| bound
    max_segments_per_request: int
    max_polylines: int  # polylines a segment may send
    max_points_per_polyline: int
    max_payload_bytes: int
    agent_types: tuple[str, ...] = AGENT_TYPES
    polyline_types: tuple[str, ...] = POLYLINE_TYPES

    def as_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["agent_type_aliases"] = dict(AGENT_TYPE_ALIASES)
        return d


MAX_ID_CHARS = 256
MAX_SIZE_M = 100.0  # m, longest credible agent (articulated trucks are ~25 m)
MAX_SPEED_MS = 200.0  # m/s


@dataclasses.dataclass(frozen=True)
class Schemas:
    """The pydantic classes of one server, built for its limits."""

    limits: InputLimits
    Agent: type[BaseModel]
    Polyline: type[BaseModel]
    Map: type[BaseModel]
    Segment: type[BaseModel]
    AgentResult: type[BaseModel]
    Trajectory: type[BaseModel]
    Result: type[BaseModel]
    ErrorInfo: type[BaseModel]
    segment_list: TypeAdapter
    segment_one: TypeAdapter

    def request_schema(self) -> dict[str, Any]:
        """JSON schema of the POST /score body (one segment or a list), for the OpenAPI document."""
        return {
            "anyOf": [
                {"$ref": "#/components/schemas/Segment"},
                {
                    "type": "array",
                    "items": {"$ref": "#/components/schemas/Segment"},
                    "minItems": 1,
                    "maxItems": self.limits.max_segments_per_request,
                },
            ]
        }


def build_schemas(limits: InputLimits) -> Schemas:
    """The request/response classes for `limits` (see module docstring for why per server)."""
    Agent = _agent_model(limits)
    Polyline = _polyline_model(limits)
    Map = _map_model(limits, Polyline)
    Segment = _segment_model(limits, Agent, Map)
    Trajectory, AgentResult, Result = _result_models()
    return Schemas(
        limits=limits,
        Agent=Agent,
        Polyline=Polyline,
        Map=Map,
        Segment=Segment,
        AgentResult=AgentResult,
        Trajectory=Trajectory,
        Result=Result,
        ErrorInfo=_error_model(),
        segment_list=TypeAdapter(
            Annotated[list[Segment], Field(min_length=1, max_length=limits.max_segments_per_request)]
        ),
        segment_one=TypeAdapter(Segment),
    )


# The builders below define their classes in their own bodies: pydantic resolves the (string, see
# `from __future__ import annotations`) field annotations in the defining function's locals, so
# the types a class names (Coord, Agent, Map, ...) are locals or parameters there.


def _coordinate(limits: InputLimits) -> Any:
    """A finite float within +-max_coordinate_m (positions and map points)."""
    c = limits.max_coordinate_m
    return Annotated[float, Field(strict=True, allow_inf_nan=False, ge=-c, le=c)]


def _agent_model(limits: InputLimits) -> type[BaseModel]:
    """The Agent class: parallel history arrays of at most `limits.history` frames."""
    Coord = _coordinate(limits)
    Speed = Annotated[float, Field(strict=True, allow_inf_nan=False, ge=-MAX_SPEED_MS, le=MAX_SPEED_MS)]
    Angle = Annotated[float, Field(strict=True, allow_inf_nan=False, ge=-1e3, le=1e3)]
    history = Field(min_length=1, max_length=limits.history)

    class Agent(BaseModel):
        """One agent's history: parallel arrays over T <= H frames, oldest first."""

        model_config = ConfigDict(extra="forbid")

        id: str = Field(min_length=1, max_length=MAX_ID_CHARS)
        type: str = Field(
            description=f"one of {', '.join(limits.agent_types)} (or an INTERACTION alias)", examples=["car"]
        )
        length: float = Field(strict=True, allow_inf_nan=False, gt=0, le=MAX_SIZE_M, description="m")
        width: float = Field(strict=True, allow_inf_nan=False, gt=0, le=MAX_SIZE_M, description="m")
        x: list[Coord] = history
        y: list[Coord] = history
        vx: list[Speed] = history
        vy: list[Speed] = history
        heading: list[Angle] = history
        valid: list[StrictBool] | None = Field(
            default=None, max_length=limits.history, description="observed flags; omitted = all observed"
        )

        @field_validator("type")
        @classmethod
        def _known_type(cls, v: str) -> str:
            return normalise_agent_type(v)

        @field_validator("y", "vx", "vy", "heading", "valid")
        @classmethod
        def _same_length_as_x(cls, v: list | None, info) -> list | None:
            x = info.data.get("x")
            if v is not None and x is not None and len(v) != len(x):
                raise ValueError(f"has {len(v)} entries but x has {len(x)}; all arrays must be equal length")
            return v

        @model_validator(mode="after")
        def _observed_last(self) -> Agent:
            if self.valid is not None and not any(self.valid):
                raise ValueError("valid: the agent has no observed frame")
            return self

    return Agent


def _polyline_model(limits: InputLimits) -> type[BaseModel]:
    """The Polyline class: a known map type and 2..max_points_per_polyline points."""
    Coord = _coordinate(limits)

    class Polyline(BaseModel):
        model_config = ConfigDict(extra="forbid")

        type: str = Field(description=f"one of {', '.join(limits.polyline_types)}", examples=["centerline"])
        points: list[tuple[Coord, Coord]] = Field(min_length=2, max_length=limits.max_points_per_polyline)

        @field_validator("type")
        @classmethod
        def _known_type(cls, v: str) -> str:
            if v not in limits.polyline_types:
                raise ValueError(
                    f"unknown polyline type {v!r}; expected one of {', '.join(limits.polyline_types)}"
                )
            return v

    return Polyline


def _map_model(limits: InputLimits, Polyline: type[BaseModel]) -> type[BaseModel]:
    """The Map class: at most max_polylines polylines sent with a segment."""

    class Map(BaseModel):
        model_config = ConfigDict(extra="forbid")

        polylines: list[Polyline] = Field(default_factory=list, max_length=limits.max_polylines)

    return Map


def _segment_model(limits: InputLimits, Agent: type[BaseModel], Map: type[BaseModel]) -> type[BaseModel]:
    """The Segment class: the model's dt, 1..max_agents distinct agents of equal length, one map source."""

    class Segment(BaseModel):
        """A short multi-agent history in the recording's own coordinates (m, m/s, rad)."""

        model_config = ConfigDict(extra="forbid")

        id: str = Field(min_length=1, max_length=MAX_ID_CHARS)
        dt: float = Field(
            default=limits.dt,
            strict=True,
            allow_inf_nan=False,
            gt=0,
            description="s between frames; must match the model's",
        )
        agents: list[Agent] = Field(min_length=1, max_length=limits.max_agents)
        map: Map | None = None
        map_id: str | None = Field(
            default=None,
            min_length=1,
            max_length=MAX_ID_CHARS,
            description="a map the service loaded at start (--maps DIR)",
        )

        @field_validator("dt")
        @classmethod
        def _model_dt(cls, v: float) -> float:
            if abs(v - limits.dt) > limits.dt_tolerance:
                raise ValueError(f"{v} s differs from the model's sampling period {limits.dt} s")
            return v

        @field_validator("agents")
        @classmethod
        def _consistent_agents(cls, agents: list[Agent]) -> list[Agent]:
            seen: set[str] = set()
            for i, a in enumerate(agents):
                if a.id in seen:
                    raise ValueError(f"agents[{i}].id: duplicate agent id {a.id!r}")
                seen.add(a.id)
                if len(a.x) != len(agents[0].x):
                    raise ValueError(
                        f"agents[{i}] has {len(a.x)} frames but agents[0] has {len(agents[0].x)}"
                    )
            return agents

        @model_validator(mode="after")
        def _one_map_source(self) -> Segment:
            if self.map is not None and self.map_id is not None:
                raise ValueError("give either map or map_id, not both")
            return self

    return Segment


def _result_models() -> tuple[type[BaseModel], type[BaseModel], type[BaseModel]]:
    """(Trajectory, AgentResult, Result): the documented shape of a /score answer."""

    class Trajectory(BaseModel):
        probability: float
        points: list[tuple[float, float]]

    class AgentResult(BaseModel):
        id: str
        valid: bool = Field(description="observed at the last history frame; only these count in the score")
        risk: list[float] = Field(description="F-step predicted risk, label units, weighted over the modes")
        trajectories: list[Trajectory] = Field(description="top-K futures in the input's coordinates")
        conflict_probability: float = Field(
            description="P(in a conflicting pair within the horizon), 0 for agents not valid")

    class Result(BaseModel):
        id: str
        scenario_score: float = Field(description="the fused screening score: calibrated P(conflict)")
        conflict_probability: float = Field(description="equal to scenario_score")
        calibrated: bool = Field(description="false when the model carries no fitted combiner")
        driver: str = Field(description="agent with the highest conflict probability")
        counterpart: str = Field(description="agent the driver closes on; empty when none does")
        peak_t_s: float = Field(description="time of the peak, seconds after the last history frame")
        risk_peak: float = Field(description="peak predicted risk over valid agents and steps (label units)")
        conflict_max: float = Field(description="largest per-agent conflict probability")
        pred_conflict: float = Field(description="predicted-future P(conflict), mode-weighted")
        pred_inv_ttc: float = Field(description="predicted-future 1/TTC (1/s), mode-weighted")
        agents: list[AgentResult]
        model_version: str
        queue_ms: float
        compute_ms: float

    return Trajectory, AgentResult, Result


def _error_model() -> type[BaseModel]:
    """The ErrorInfo class: the body of every error answer."""

    class ErrorInfo(BaseModel):
        error: str = Field(description="what went wrong, naming the field for invalid input")
        code: str
        detail: list[dict[str, Any]] | None = None
        request_id: str | None = None

    return ErrorInfo


def error_list(exc: Any) -> list[dict[str, Any]]:
    """pydantic errors as JSON-safe dicts with a dotted `field` (no echo of the offending input)."""
    out = []
    for err in exc.errors(include_url=False, include_input=False):
        loc = [p for p in err.get("loc", ())]
        msg = str(err.get("msg", "")).removeprefix("Value error, ")
        out.append({"field": format_loc(loc), "loc": loc, "msg": msg, "type": err.get("type", "")})
    return out


def format_loc(loc: list[Any] | tuple[Any, ...]) -> str:
    """('agents', 0, 'x', 3) -> 'agents[0].x[3]'."""
    text = ""
    for part in loc:
        if isinstance(part, int):
            text += f"[{part}]"
        else:
            text += ("." if text else "") + str(part)
    return text or "body"
