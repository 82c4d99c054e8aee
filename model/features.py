"""The one feature builder shared by training and serving: segments -> padded arrays, outputs -> results.

numpy only (the service imports this module and must run without torch). Every coordinate
convention of the network lives here, so training and serving cannot drift apart:

- input frame: the recording's own metric coordinates (what a client sends);
- scene frame: origin = centroid of the agents valid at the last history frame, axes of the input;
- agent frame: origin = the agent's last valid history position, x axis = its heading there
  (history features and predicted trajectories are expressed in it);
- polyline frame: origin = the polyline's arc-length midpoint, x axis = its direction there.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterator, Mapping, Sequence
from typing import Any

import numpy as np

from model import polyline_kernels
from model.polylines import (
    clip_to_disk,
    drop_repeated_points,
    interval_points_flat,
    local_arc_length,
    polyline_lengths,
    resample_intervals,
    split_intervals,
)
from risk_labels.types import AGENT_TYPES, FRAME_DT_S, normalise_agent_type

POLYLINE_TYPES: tuple[str, ...] = (
    "centerline",  # lanelet centerline (mean of its left and right bounds)
    "lane_solid",  # painted solid line (incl. double solid)
    "lane_dashed",  # painted dashed line (lane change allowed)
    "virtual",  # invisible lanelet bound (inside intersections)
    "road_border",  # curbstone, road border, guard rail, fence, wall
    "stop_line",
    "crosswalk",  # pedestrian or zebra marking
    "other",
)
"""Map polyline vocabulary (one-hot in `map_attr`); `model.maps` maps Lanelet2 tags onto it."""

FEATURE_NAMES: tuple[str, ...] = (
    "agent_hist",
    "agent_hist_mask",
    "agent_pose",
    "agent_attr",
    "agent_mask",
    "map_points",
    "map_pose",
    "map_attr",
    "map_mask",
)
"""Network input names (ONNX input names), in this order."""

OUTPUT_NAMES: tuple[str, ...] = ("traj", "risk", "mode_logits", "conflict_logit")
"""Network output names (ONNX output names, keys of the torch model's output dict), in this order."""

REQUIRED_OUTPUT_NAMES: tuple[str, ...] = ("traj", "risk", "mode_logits")
"""Outputs every servable model has; models exported before the conflict head lack `conflict_logit`."""

AGENT_HIST_CHANNELS: int = 6  # x, y, vx, vy, cos dh, sin dh
AGENT_ATTR_DIM: int = 2 + len(AGENT_TYPES)  # length, width, one-hot agent type
MAP_ATTR_DIM: int = len(POLYLINE_TYPES)  # one-hot polyline type


@dataclasses.dataclass(frozen=True)
class FeatureConfig:
    """Shapes and limits of the network inputs (stored in the ONNX metadata; the service reads them)."""

    history: int = 10  # H, history frames per segment (1 s at 10 Hz)
    future: int = 30  # F, predicted frames (3 s at 10 Hz)
    dt: float = FRAME_DT_S  # s, sampling period the model was trained on
    dt_tolerance: float = 1e-3  # s, a segment's dt may differ from `dt` by at most this
    max_agents: int = 32  # N_max, agents per segment (windows keep the N_max nearest to the centre)
    max_polylines: int = 64  # M_max, polylines per segment (the nearest to the agents are kept)
    polyline_points: int = 20  # P, points per polyline after arc-length resampling
    map_radius_m: float = 50.0  # m, polylines are cropped to this radius around the scene origin
    polyline_max_length_m: float = 30.0  # m, longer (cropped) polylines are split into pieces
    window_stride: int = 10  # frames between the starts of consecutive training windows
    risk_scale: float = 1.0  # risk label units; target = log1p(risk / risk_scale)
    max_coordinate_m: float = 1.0e6  # m, |x|, |y| above this are rejected as nonsense


def feature_config_dict(cfg: FeatureConfig) -> dict[str, Any]:
    """Plain dict of the config (stable key order), for metadata and cache keys."""
    return dataclasses.asdict(cfg)


# --------------------------------------------------------------------------------------------
# Data types
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass
class Polyline:
    """A map polyline: one of POLYLINE_TYPES and (P, 2) points in the input frame (metres)."""

    type: str
    points: np.ndarray


class PolylineSet(Sequence[Polyline]):
    """A segment's polylines kept as one (K, 2) float64 points array, their types and offsets
    (polyline q is points[offsets[q]:offsets[q + 1]]): a sequence of Polyline views made on
    access. Why: the request readers read a map as one points array, and a Polyline object per
    polyline (64 per segment) was built on the event loop only for `build_features` to
    concatenate them again on the model thread. Only validators create one (the points already
    checked); do not modify it."""

    __slots__ = ("types", "points", "offsets")

    def __init__(self, types: list[str], points: np.ndarray, counts: Sequence[int]) -> None:
        offsets = np.zeros(len(counts) + 1, dtype=np.int64)
        offsets[1:] = np.cumsum(counts)
        if len(types) != len(counts) or points.shape != (offsets[-1], 2):
            raise ValueError(f"PolylineSet: {len(types)} types, {len(counts)} counts and points of shape "
                             f"{points.shape} do not agree")
        self.types, self.points, self.offsets = types, points, offsets

    def __len__(self) -> int:
        return len(self.types)

    def __getitem__(self, index):
        if isinstance(index, slice):
            return [self[i] for i in range(*index.indices(len(self)))]
        i = range(len(self))[index]  # IndexError, negative indices
        return Polyline(self.types[i], self.points[self.offsets[i]:self.offsets[i + 1]])

    def __repr__(self) -> str:
        return f"PolylineSet({len(self)} polylines, {len(self.points)} points)"

    @classmethod
    def of(cls, polylines: Sequence[Polyline]) -> PolylineSet:
        """Checked polylines (float64 (P, 2) points) as one set; a set is returned as it is."""
        if type(polylines) is cls:
            return polylines
        lines = list(polylines)
        points = np.concatenate([pl.points for pl in lines]) if lines else np.zeros((0, 2))
        return cls([pl.type for pl in lines], points.astype(np.float64, copy=False),
                   [len(pl.points) for pl in lines])

    def take(self, indices: Sequence[int] | np.ndarray) -> PolylineSet:
        """The polylines at `indices`, in that order, as a new set: one gather of their points
        (a map's polylines near a segment, without a Polyline object per polyline)."""
        idx = np.asarray(indices, dtype=np.int64).reshape(-1)
        starts = self.offsets[idx]
        counts = self.offsets[idx + 1] - starts
        firsts = np.cumsum(counts) - counts  # where each taken polyline starts in the new points
        rows = np.arange(int(counts.sum())) + np.repeat(starts - firsts, counts)
        return PolylineSet([self.types[i] for i in idx.tolist()], self.points[rows], counts)


@dataclasses.dataclass
class Segment:
    """H history frames of N agents plus nearby map polylines, in the input's coordinates.

    What the service receives and what a training window's history is. Arrays (N, H), oldest
    frame first; entries where `valid` is False are ignored.
    """

    id: str
    dt: float
    agent_ids: list[str]
    agent_types: list[str]
    length: np.ndarray  # (N,) m
    width: np.ndarray  # (N,) m
    x: np.ndarray  # (N, H) m
    y: np.ndarray  # (N, H) m
    vx: np.ndarray  # (N, H) m/s
    vy: np.ndarray  # (N, H) m/s
    heading: np.ndarray  # (N, H) rad
    valid: np.ndarray  # (N, H) bool
    polylines: Sequence[Polyline] = dataclasses.field(default_factory=list)

    @property
    def num_agents(self) -> int:
        return len(self.agent_ids)


@dataclasses.dataclass
class ValidatedSegment(Segment):
    """A Segment already checked and normalised (what `validate_segment` returns): float64 (N, H)
    arrays left-padded to H, zeros where not valid, canonical agent types, float64 (P, 2) polyline
    points. `build_features` takes it as it is instead of validating a second time. Only
    `validate_segment` and validators enforcing at least its rules (the service's request
    validation, `service.validate`) create one; do not modify one after it was made. Its
    polylines are always one PolylineSet (a list given is packed into one), so that feature
    building concatenates a batch's maps as one array per segment."""

    def __post_init__(self) -> None:
        if type(self.polylines) is not PolylineSet:
            self.polylines = PolylineSet.of(self.polylines)


@dataclasses.dataclass
class SceneFrame:
    """How one segment's rows map back to the input: needed to decode the network's outputs."""

    segment_id: str
    origin: np.ndarray  # (2,) float64, scene origin in the input frame
    agent_pose: np.ndarray  # (N, 3) float64, (x, y, heading) of each agent's frame in the input frame
    agent_ids: list[str]
    agent_valid: np.ndarray  # (N,) bool, valid at the last history frame (= agent_mask row)
    num_agents: int  # N, real agent rows (rows 0..N-1 of the batch, in segment order)
    num_polylines: int  # polylines kept after cropping/selection
    padded_agents: int  # N of the batch arrays
    padded_polylines: int  # M of the batch arrays
    segment: Segment | None = None  # the validated segment (histories, sizes, types: for the decoder)


class FeatureBatch(Mapping):
    """The network inputs: a read-only mapping name -> array (names/shapes/dtypes as ARCHITECTURE.md)."""

    def __init__(self, arrays: dict[str, np.ndarray]):
        missing = [n for n in FEATURE_NAMES if n not in arrays]
        if missing:
            raise ValueError(f"FeatureBatch: missing arrays {missing}")
        self._arrays = {n: arrays[n] for n in FEATURE_NAMES}

    def __getitem__(self, key: str) -> np.ndarray:
        return self._arrays[key]

    def __iter__(self) -> Iterator[str]:
        return iter(self._arrays)

    def __len__(self) -> int:
        return len(self._arrays)

    @property
    def batch_size(self) -> int:
        return int(self._arrays["agent_mask"].shape[0])

    def as_dict(self) -> dict[str, np.ndarray]:
        return dict(self._arrays)


# --------------------------------------------------------------------------------------------
# Coordinate helpers (one place for both directions)
# --------------------------------------------------------------------------------------------


def wrap_angle(a: np.ndarray) -> np.ndarray:
    """Angle(s) wrapped to [-pi, pi)."""
    return (np.asarray(a) + np.pi) % (2.0 * np.pi) - np.pi


def _pose_terms(points: np.ndarray, pose: np.ndarray):
    """(cos, sin, origin x, origin y) of `pose`, shaped to broadcast against `points[..., 0]`.

    Shared by `to_local` and `to_global`: `points` has either one more axis than `pose` (many
    points per pose) or the same number (one point per pose).
    """
    pose = np.asarray(pose)
    terms = (np.cos(pose[..., 2]), np.sin(pose[..., 2]), pose[..., 0], pose[..., 1])
    if points.ndim == pose.ndim + 1:
        terms = tuple(a[..., None] for a in terms)
    return terms


def to_local(points: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """Points (..., 2) in a parent frame -> the frame at `pose` (..., 3) = (x, y, heading).

    Either `points` has one more axis than `pose` (many points per pose: (..., K, 2) with
    pose (..., 3)) or the same number (one point per pose). Inverse of `to_global`.
    """
    points = np.asarray(points)
    c, s, ox, oy = _pose_terms(points, pose)
    dx, dy = points[..., 0] - ox, points[..., 1] - oy
    return np.stack([c * dx + s * dy, -s * dx + c * dy], axis=-1)


def to_global(points: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """Points (..., 2) in the frame at `pose` -> the parent frame. Inverse of `to_local`.

    Either `points` has one more axis than `pose` (many points per pose: (..., K, 2) with
    pose (..., 3)) or the same number (one point per pose).
    """
    points = np.asarray(points)
    c, s, ox, oy = _pose_terms(points, pose)
    gx = c * points[..., 0] - s * points[..., 1] + ox
    gy = s * points[..., 0] + c * points[..., 1] + oy
    return np.stack([gx, gy], axis=-1)


def rotate(vectors: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """Rotate vectors (..., 2) by `angle` (broadcast against the leading axes)."""
    c, s = np.cos(angle), np.sin(angle)
    return np.stack(
        [c * vectors[..., 0] - s * vectors[..., 1], s * vectors[..., 0] + c * vectors[..., 1]], -1
    )


# --------------------------------------------------------------------------------------------
# Risk target transform (the only place)
# --------------------------------------------------------------------------------------------


def risk_to_target(risk: np.ndarray, cfg: FeatureConfig) -> np.ndarray:
    """Label units -> network target space: log1p(max(risk, 0) / risk_scale) (compresses heavy tails)."""
    r = np.asarray(risk, dtype=np.float64)
    return np.log1p(np.maximum(r, 0.0) / cfg.risk_scale)


def target_to_risk(target: np.ndarray, cfg: FeatureConfig) -> np.ndarray:
    """Network target space -> label units: risk_scale * expm1(max(target, 0)); inverse of risk_to_target."""
    t = np.asarray(target, dtype=np.float64)
    return cfg.risk_scale * np.expm1(np.maximum(t, 0.0))


# --------------------------------------------------------------------------------------------
# Polylines: resampling, cropping, splitting, selection
# --------------------------------------------------------------------------------------------


def crop_polyline_list(polylines: Sequence[Polyline], center: np.ndarray, radius: float) -> list[Polyline]:
    """Clip every polyline to the disk (boundary crossings interpolated, pieces outside dropped)."""
    pts, off, types = _flatten(polylines)
    pts, off, parent = clip_to_disk(pts, off, np.asarray(center, dtype=np.float64), float(radius))
    return [Polyline(types[parent[q]], pts[off[q] : off[q + 1]].copy()) for q in range(len(parent))]


def _flatten(polylines: Sequence[Polyline]) -> tuple[np.ndarray, np.ndarray, list[str]]:
    if not polylines:
        return np.zeros((0, 2)), np.zeros(1, dtype=np.int64), []
    pts = [np.asarray(pl.points, dtype=np.float64).reshape(-1, 2) for pl in polylines]
    off = np.concatenate([[0], np.cumsum([len(p) for p in pts])]).astype(np.int64)
    flat, off = drop_repeated_points(np.concatenate(pts), off)
    return flat, off, [pl.type for pl in polylines]


def _nearest_polylines(res: np.ndarray, agent_xy: np.ndarray, origin: np.ndarray, count: int) -> np.ndarray:
    """Indices (sorted) of the `count` resampled polylines res (M, P, 2) nearest to the agents'
    positions (or to the origin without agents); ties keep input order."""
    if len(agent_xy):
        d = polyline_kernels.nearest_gaps(res, agent_xy)  # min of hypot over (M, P, agents), compiled
    else:
        d = np.hypot(res[..., 0] - origin[0], res[..., 1] - origin[1]).min(axis=1)
    return np.sort(np.argsort(d, kind="stable")[:count])


def _prepare(
    polylines: Sequence[Polyline], origin: np.ndarray, agent_xy: np.ndarray, cfg: FeatureConfig
) -> tuple[np.ndarray, np.ndarray, list[str], np.ndarray]:
    """Crop, split, select; returns the kept pieces as flat (points, offsets), their types and
    their (M, P, 2) resampled points (flat, so build_features never loops over polylines)."""
    pts, off, types = _flatten(polylines)
    pts, off, parent = clip_to_disk(pts, off, np.asarray(origin, dtype=np.float64), cfg.map_radius_m)
    arc = local_arc_length(pts, off)  # computed once for the lengths and the resampling
    totals = polyline_lengths(pts, off, arc)
    piece, lo, hi = split_intervals(totals, cfg.polyline_max_length_m)
    res = resample_intervals(pts, off, piece, lo, hi, cfg.polyline_points, arc)
    if len(piece) > cfg.max_polylines:
        keep = _nearest_polylines(res, agent_xy, origin, cfg.max_polylines)
        piece, lo, hi, res = piece[keep], lo[keep], hi[keep], res[keep]
    kept_pts, kept_off = interval_points_flat(pts, off, piece, lo, hi)
    kept_types = [types[parent[q]] for q in piece]
    return kept_pts, kept_off, kept_types, res


def prepare_polylines(
    polylines: Sequence[Polyline], origin: np.ndarray, agent_xy: np.ndarray, cfg: FeatureConfig
) -> list[Polyline]:
    """Crop to `map_radius_m` around the scene origin, split pieces longer than
    `polyline_max_length_m` into equal parts, keep the `max_polylines` nearest to the agents
    (distance from the P resampled points to the agents' last positions; ties keep input order).
    Idempotent (up to rounding), so windows store prepared polylines and `build_features` reapplies it."""
    agents = np.asarray(agent_xy, dtype=np.float64).reshape(-1, 2)
    pts, off, types, _ = _prepare(polylines, origin, agents, cfg)
    return [Polyline(t, pts[off[q] : off[q + 1]]) for q, t in enumerate(types)]


# --------------------------------------------------------------------------------------------
# Validation
# --------------------------------------------------------------------------------------------


_POLYLINE_TYPE_SET = frozenset(POLYLINE_TYPES)
_FLOAT64 = np.dtype(np.float64)


def _coordinates_ok(points: np.ndarray, cfg: FeatureConfig) -> bool:
    return bool(np.isfinite(points).all()) and not np.abs(points).max() > cfg.max_coordinate_m


class SegmentError(ValueError):
    """An invalid segment: `field` (e.g. `agents[3].vx[7]`) and `reason` separately, so callers
    (the service's 422s) need not parse the message, which reads "segment 'id': field: reason"."""

    def __init__(self, segment_id: Any, field: str, reason: str) -> None:
        super().__init__(f"segment {segment_id!r}: {field}: {reason}")
        self.segment_id, self.field, self.reason = segment_id, field, reason


def validate_segment(segment: Segment, cfg: FeatureConfig) -> ValidatedSegment:
    """Check a segment and return a normalised copy (float64/bool arrays, canonical agent types,
    histories shorter than H left-padded as unobserved), typed ValidatedSegment so that
    `build_features` does not check it again. Raises SegmentError (a ValueError) naming the field.

    The checks run in a fixed order (id, dt, agents, sizes, valid, history arrays, polylines) and
    the first failing one is reported; the helpers below keep that order. Two other validators
    enforce at least these rules and make ValidatedSegments too, so a new rule goes into them as
    well: `service.validate` (requests) and `training.cache.windows_pass_validation` (shards)."""
    sid = getattr(segment, "id", "?")
    if not isinstance(segment.id, str) or not segment.id:
        raise SegmentError(sid, "id", "must be a non-empty string")
    dt = _checked_dt(segment, cfg, sid)
    ids, types = _checked_agents(segment, cfg, sid)
    n = len(ids)
    length, width = _positive_vector(segment, "length", n, sid), _positive_vector(segment, "width", n, sid)
    valid, h_in = _padded_valid(segment, n, cfg, sid)
    arrays = _history_arrays(segment, valid, h_in, cfg, sid)
    polylines = _checked_polylines(segment, cfg, sid)
    return ValidatedSegment(
        id=segment.id,
        dt=dt,
        agent_ids=ids,
        agent_types=types,
        length=length,
        width=width,
        valid=valid,
        polylines=polylines,
        **arrays,
    )


_HISTORY_NAMES = ("x", "y", "vx", "vy", "heading")
"""The (N, H) history arrays of a segment, in the order validate_segment checks them."""


def _checked_dt(segment: Segment, cfg: FeatureConfig, sid: Any) -> float:
    """The segment's dt as a float; it must match the model's sampling period."""
    try:
        dt = float(segment.dt)
    except (TypeError, ValueError):
        raise SegmentError(sid, "dt", f"must be a number, got {segment.dt!r}") from None
    if not math.isfinite(dt) or abs(dt - cfg.dt) > cfg.dt_tolerance:
        raise SegmentError(sid, "dt", f"{dt} s differs from the model's sampling period {cfg.dt} s")
    return dt


def _checked_agents(segment: Segment, cfg: FeatureConfig, sid: Any) -> tuple[list[str], list[str]]:
    """(agent ids as strings, canonical agent types): at most max_agents, ids distinct, one type each."""
    ids = [str(a) for a in segment.agent_ids]
    n = len(ids)
    if n > cfg.max_agents:
        raise SegmentError(sid, "agents", f"{n} agents exceed max_agents={cfg.max_agents}")
    if len(set(ids)) != n:
        dup = next(a for a in ids if ids.count(a) > 1)
        raise SegmentError(sid, "agent_ids", f"duplicate agent id {dup!r}")
    if len(segment.agent_types) != n:
        raise SegmentError(sid, "agent_types", f"has {len(segment.agent_types)} entries for {n} agents")
    types = []
    for i, t in enumerate(segment.agent_types):
        try:
            types.append(normalise_agent_type(t))
        except ValueError as exc:
            raise SegmentError(sid, f"agents[{i}].type", str(exc)) from None
    return ids, types


def _positive_vector(segment: Segment, name: str, n: int, sid: Any) -> np.ndarray:
    """The per-agent array `name` (length or width) as float64 (n,), every value positive and finite."""
    try:
        v = np.asarray(getattr(segment, name), dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise SegmentError(sid, name, "must be numeric") from None
    if v.shape != (n,):
        raise SegmentError(sid, name, f"expected {n} values, got shape {v.shape}")
    bad = np.flatnonzero(~np.isfinite(v) | (v <= 0))
    if bad.size:
        why = f"must be a positive finite number, got {v[bad[0]]}"
        raise SegmentError(sid, f"agents[{bad[0]}].{name}", why)
    return v


def _padded_valid(segment: Segment, n: int, cfg: FeatureConfig, sid: Any) -> tuple[np.ndarray, int]:
    """(valid as bool (n, H), left-padded with unobserved frames; the frames sent, 1..H)."""
    raw_valid = np.asarray(segment.valid)
    if n == 0 and raw_valid.size == 0:
        raw_valid = np.zeros((0, cfg.history), dtype=bool)
    if raw_valid.ndim != 2 or raw_valid.shape[0] != n:
        raise SegmentError(sid, "valid", f"expected shape ({n}, H), got {raw_valid.shape}")
    h_in = raw_valid.shape[1] if n else cfg.history
    if not 1 <= h_in <= cfg.history:
        raise SegmentError(sid, "valid", f"{h_in} history frames; the model takes 1..{cfg.history}")
    valid = np.zeros((n, cfg.history), dtype=bool)
    valid[:, cfg.history - h_in :] = raw_valid.astype(bool)
    return valid, h_in


def _check_history_values(
    values: np.ndarray, valid: np.ndarray, pad: int, cfg: FeatureConfig, sid: Any
) -> None:
    """Raise for the first non-finite / out-of-range observed value of `values` (the first history
    arrays, (k, n, H)), in the order (array, agent, frame) that a check array by array would meet it."""
    bad = valid & ~np.isfinite(values)
    bad[:2] |= valid & (np.abs(values[:2]) > cfg.max_coordinate_m)
    if bad.any():
        k, i, t = np.argwhere(bad)[0]
        field = f"agents[{i}].{_HISTORY_NAMES[k]}[{t - pad}]"
        raise SegmentError(sid, field, f"invalid value {values[k, i, t]}")


def _history_arrays(
    segment: Segment, valid: np.ndarray, h_in: int, cfg: FeatureConfig, sid: Any
) -> dict[str, np.ndarray]:
    """The history arrays, float64 (n, H), left-padded like `valid` and zero where not observed;
    an earlier array's bad value is reported before a later array's wrong type or shape."""
    n, pad = valid.shape[0], cfg.history - h_in
    full = np.zeros((len(_HISTORY_NAMES), n, cfg.history))
    for k, name in enumerate(_HISTORY_NAMES):
        try:
            a = np.asarray(getattr(segment, name), dtype=np.float64)
        except (TypeError, ValueError):
            _check_history_values(full[:k], valid, pad, cfg, sid)  # an earlier array's bad value comes first
            raise SegmentError(sid, name, "must be numeric") from None
        if a.shape != (n, h_in) and not (n == 0 and a.size == 0):
            _check_history_values(full[:k], valid, pad, cfg, sid)
            raise SegmentError(sid, name, f"expected shape ({n}, {h_in}) like valid, got {a.shape}")
        if n:
            full[k, :, pad:] = a
    _check_history_values(full, valid, pad, cfg, sid)
    cleaned = np.where(valid, full, 0.0)
    no_obs = np.flatnonzero(~valid.any(axis=1))
    if no_obs.size:
        raise SegmentError(sid, f"agents[{no_obs[0]}].valid", "the agent has no observed history frame")
    return {name: cleaned[k] for k, name in enumerate(_HISTORY_NAMES)}


def _check_polyline_coordinates(polylines: list[Polyline], cfg: FeatureConfig, sid: Any,
                                points: np.ndarray | None = None) -> None:
    """Raise naming the first of `polylines` with a non-finite or out-of-range coordinate
    (`points`: theirs concatenated, where the caller has them)."""
    # one array pass over all polylines checked so far; the loop only finds which one failed
    if points is None and polylines:
        points = np.concatenate([pl.points for pl in polylines])
    if polylines and not _coordinates_ok(points, cfg):
        j = next(j for j, pl in enumerate(polylines) if not _coordinates_ok(pl.points, cfg))
        raise SegmentError(sid, f"polylines[{j}].points", "contains a non-finite or out-of-range coordinate")


def _checked_polylines(segment: Segment, cfg: FeatureConfig, sid: Any) -> PolylineSet:
    """The segment's polylines with float64 (P, 2) points, P >= 2, known types, coordinates in
    range, as one PolylineSet."""
    lines = segment.polylines
    if (type(lines) is PolylineSet and lines.points.dtype == _FLOAT64
            and set(lines.types) <= _POLYLINE_TYPE_SET and (np.diff(lines.offsets) >= 2).all()):
        # one array already (a validator's, or a map's polylines near a segment)
        _check_polyline_coordinates(lines, cfg, sid, lines.points)
        return lines
    polylines: list[Polyline] = []
    for j, pl in enumerate(segment.polylines):
        pts = pl.points
        if (isinstance(pl.type, str) and pl.type in _POLYLINE_TYPE_SET and type(pts) is np.ndarray
                and pts.dtype == _FLOAT64 and pts.ndim == 2 and pts.shape[1] == 2 and pts.shape[0] >= 2):
            polylines.append(Polyline(pl.type, pts))  # already what the checks below would make of it
            continue
        polylines.append(_converted_polyline(pl, j, polylines, cfg, sid))
    packed = PolylineSet.of(polylines)
    _check_polyline_coordinates(polylines, cfg, sid, packed.points)
    return packed


def _converted_polyline(
    pl: Polyline, j: int, earlier: list[Polyline], cfg: FeatureConfig, sid: Any
) -> Polyline:
    """Polyline `j` checked and converted to float64 points; an error in an `earlier` one comes first."""
    if pl.type not in POLYLINE_TYPES:
        _check_polyline_coordinates(earlier, cfg, sid)
        raise SegmentError(
            sid,
            f"polylines[{j}].type",
            f"unknown type {pl.type!r}; expected one of {', '.join(POLYLINE_TYPES)}",
        )
    try:
        pts = np.asarray(pl.points, dtype=np.float64)
    except (TypeError, ValueError):
        _check_polyline_coordinates(earlier, cfg, sid)
        raise SegmentError(sid, f"polylines[{j}].points", "must be numeric [[x, y], ...]") from None
    if pts.ndim != 2 or pts.shape[1] != 2 or pts.shape[0] < 2:
        _check_polyline_coordinates(earlier, cfg, sid)
        raise SegmentError(
            sid, f"polylines[{j}].points", f"expected at least 2 points of shape (P, 2), got {pts.shape}"
        )
    return Polyline(pl.type, pts)


# --------------------------------------------------------------------------------------------
# Building features
# --------------------------------------------------------------------------------------------


def _last_valid_index(valid: np.ndarray) -> np.ndarray:
    """(N,) index of the last True per row (rows are known to have one)."""
    h = valid.shape[1]
    return h - 1 - np.argmax(valid[:, ::-1], axis=1)


def scene_origin(x_last: np.ndarray, y_last: np.ndarray, present: np.ndarray) -> np.ndarray:
    """Centroid of the agents present at the last history frame (of all agents if none; 0 if empty)."""
    if len(x_last) == 0:
        return np.zeros(2)
    sel = present if present.any() else np.ones_like(present)
    return np.array([x_last[sel].mean(), y_last[sel].mean()])


def _agent_arrays(segs: Sequence[Segment]) -> list[tuple[dict[str, np.ndarray], np.ndarray, np.ndarray,
                                                          np.ndarray]]:
    """Every segment's agent inputs, plus its agents' poses, presence and scene origin: the
    element-wise transforms run once over all segments' agents, the origin (a mean) per segment."""
    counts = [seg.num_agents for seg in segs]
    bounds = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    cat = {name: np.concatenate([getattr(seg, name) for seg in segs])
           for name in ("x", "y", "vx", "vy", "heading", "valid")}
    valid = cat["valid"]
    total = len(valid)
    idx = _last_valid_index(valid) if total else np.zeros(0, dtype=int)
    rows = np.arange(total)
    pose = np.stack([cat["x"][rows, idx], cat["y"][rows, idx], cat["heading"][rows, idx]], axis=-1)
    present = valid[:, -1] if total else np.zeros(0, dtype=bool)
    origins = [scene_origin(pose[a:b, 0], pose[a:b, 1], present[a:b])
               for a, b in zip(bounds[:-1], bounds[1:], strict=True)]
    origin_of = np.repeat(np.array(origins).reshape(-1, 2), counts, axis=0)
    xy = np.stack([cat["x"], cat["y"]], axis=-1)  # (N, H, 2)
    local_xy = to_local(xy, pose)
    local_v = rotate(np.stack([cat["vx"], cat["vy"]], axis=-1), -pose[:, 2:3])
    dh = cat["heading"] - pose[:, 2:3]
    hist = np.concatenate([local_xy, local_v, np.cos(dh)[..., None], np.sin(dh)[..., None]], axis=-1)
    hist = np.where(valid[..., None], hist, 0.0)
    scene_pose = np.concatenate([pose[:, :2] - origin_of, wrap_angle(pose[:, 2:3])], axis=-1)
    attr = np.zeros((total, AGENT_ATTR_DIM))
    attr[:, 0] = np.concatenate([seg.length for seg in segs])
    attr[:, 1] = np.concatenate([seg.width for seg in segs])
    attr[rows, [2 + AGENT_TYPES.index(t) for seg in segs for t in seg.agent_types]] = 1.0
    out = []
    for (a, b), origin in zip(zip(bounds[:-1], bounds[1:], strict=True), origins, strict=True):
        arrays = {
            "agent_hist": hist[a:b],
            "agent_hist_mask": valid[a:b].copy(),
            "agent_pose": scene_pose[a:b],
            "agent_attr": attr[a:b],
            "agent_mask": present[a:b].copy(),
        }
        out.append((arrays, pose[a:b], present[a:b], origin))
    return out


def _concat_segments(sets: Sequence[PolylineSet]) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """Every segment's polylines, in order, as one flat (points, offsets) pair and their types,
    repeated points still in (the clip loop drops them): one concatenation per batch."""
    if not sets:
        return np.zeros((0, 2)), np.zeros(1, dtype=np.int64), []
    bases = np.cumsum([0] + [len(p.points) for p in sets[:-1]])  # each segment's first point
    off = np.concatenate([np.zeros(1, np.int64)]
                         + [p.offsets[1:] + b for p, b in zip(sets, bases, strict=True)])
    pts = np.concatenate([p.points for p in sets], axis=0)
    return pts, off, [t for p in sets for t in p.types]


def _map_arrays(polylines_of: Sequence[PolylineSet], origins: np.ndarray,
                agent_xy_of: Sequence[np.ndarray], cfg: FeatureConfig) -> list[dict[str, np.ndarray]]:
    """Map inputs of many segments, the same arrays `_prepare` + the polyline poses give for each
    segment alone: flattening, clipping, splitting, resampling, interval extraction and the
    polyline-frame transform run once over all segments' polylines (each polyline against its own
    segment's disk), the point loops compiled (`polyline_kernels`); only the selection of the
    nearest pieces, where a segment has more than `max_polylines`, runs per segment."""
    n_seg = len(polylines_of)
    seg_of_input = np.repeat(np.arange(n_seg), [len(p) for p in polylines_of])
    pts, off, types = _concat_segments(polylines_of)
    pts, off, parent = polyline_kernels.clip_to_disks(pts, off, origins[seg_of_input], cfg.map_radius_m)
    seg_of = seg_of_input[parent]  # segment of every clipped piece (non-decreasing)
    arc = polyline_kernels.segment_arc(pts, off, seg_of)
    steps = np.linspace(0.0, 1.0, cfg.polyline_points)
    piece, lo, hi, res, k_bounds = polyline_kernels.resample_pieces(
        pts, off, seg_of, arc, n_seg, cfg.polyline_max_length_m, steps)
    crowded = np.flatnonzero(np.diff(k_bounds) > cfg.max_polylines)
    if crowded.size:  # `_prepare`'s selection of the nearest pieces, in those segments only
        keep = np.ones(len(piece), dtype=bool)
        for s in crowded.tolist():
            k0, k1 = k_bounds[s], k_bounds[s + 1]
            keep[k0:k1] = False
            keep[k0 + _nearest_polylines(res[k0:k1], agent_xy_of[s], origins[s], cfg.max_polylines)] = True
        piece, lo, hi, res = piece[keep], lo[keep], hi[keep], res[keep]
    kept_seg = seg_of[piece]
    pts2, _off2, x_mid, y_mid, i_mid, j_mid, m_bounds = polyline_kernels.piece_middles(
        pts, off, piece, lo, hi, kept_seg, n_seg)
    direction = np.where(j_mid > i_mid,
                         np.arctan2(pts2[j_mid, 1] - pts2[i_mid, 1], pts2[j_mid, 0] - pts2[i_mid, 0]), 0.0)
    pose_m = np.stack([x_mid, y_mid, direction], axis=-1)
    map_points = to_local(res, pose_m)
    map_pose = np.concatenate([pose_m[:, :2] - origins[kept_seg], pose_m[:, 2:]], axis=-1)
    map_attr = np.zeros((len(piece), MAP_ATTR_DIM))
    map_attr[np.arange(len(piece)), [POLYLINE_TYPES.index(types[t]) for t in parent[piece].tolist()]] = 1.0
    return [
        {
            "map_points": map_points[m0:m1],
            "map_pose": map_pose[m0:m1],
            "map_attr": map_attr[m0:m1],
            "map_mask": np.ones(m1 - m0, dtype=bool),
        }
        for m0, m1 in zip(m_bounds[:-1].tolist(), m_bounds[1:].tolist(), strict=True)
    ]


def _segments_arrays(segs: Sequence[ValidatedSegment],
                     cfg: FeatureConfig) -> list[tuple[dict[str, np.ndarray], SceneFrame]]:
    """Network input arrays (unpadded) and SceneFrame of every (validated) segment."""
    agent_parts = _agent_arrays(segs)
    origins = [origin for _a, _p, _v, origin in agent_parts]
    agent_xy_of = [pose[present, :2] if present.any() else pose[:, :2]
                   for _a, pose, present, _o in agent_parts]
    maps = _map_arrays([seg.polylines for seg in segs], np.array(origins).reshape(-1, 2), agent_xy_of, cfg)
    out = []
    for seg, (arrays, pose, present, origin), map_part in zip(segs, agent_parts, maps, strict=True):
        arrays.update(map_part)
        frame = SceneFrame(
            segment_id=seg.id,
            origin=origin,
            agent_pose=pose,
            agent_ids=list(seg.agent_ids),
            agent_valid=present.copy(),
            num_agents=seg.num_agents,
            num_polylines=len(map_part["map_mask"]),
            padded_agents=0,
            padded_polylines=0,
            segment=seg,
        )
        out.append((arrays, frame))
    return out


def build_features(
    segments: Sequence[Segment],
    cfg: FeatureConfig,
    n_agents: int | None = None,
    n_polylines: int | None = None,
) -> tuple[FeatureBatch, list[SceneFrame]]:
    """Validate segments and turn them into padded float32 / bool network inputs.

    A `ValidatedSegment` (from `validate_segment` or the service's validator) is used as it is;
    any other Segment is validated first (ValueError naming the field).

    Pads agents to `n_agents` and polylines to `n_polylines` (bucket sizes), or to the batch
    maximum (at least 1) when None. Agent rows keep each segment's agent order.
    """
    if len(segments) == 0:
        raise ValueError("build_features: no segments")
    checked = [seg if isinstance(seg, ValidatedSegment) else validate_segment(seg, cfg) for seg in segments]
    built = _segments_arrays(checked, cfg)
    per, frames = [a for a, _ in built], [f for _, f in built]
    need_n = max(1, max(f.num_agents for f in frames))
    need_m = max(1, max(f.num_polylines for f in frames))
    n = need_n if n_agents is None else int(n_agents)
    m = need_m if n_polylines is None else int(n_polylines)
    if n < need_n:
        raise ValueError(f"n_agents={n} is smaller than the {need_n} agents of a segment")
    if m < need_m:
        raise ValueError(f"n_polylines={m} is smaller than the {need_m} polylines of a segment")
    b, h, p = len(segments), cfg.history, cfg.polyline_points
    out = {
        "agent_hist": np.zeros((b, n, h, AGENT_HIST_CHANNELS), np.float32),
        "agent_hist_mask": np.zeros((b, n, h), bool),
        "agent_pose": np.zeros((b, n, 3), np.float32),
        "agent_attr": np.zeros((b, n, AGENT_ATTR_DIM), np.float32),
        "agent_mask": np.zeros((b, n), bool),
        "map_points": np.zeros((b, m, p, 2), np.float32),
        "map_pose": np.zeros((b, m, 3), np.float32),
        "map_attr": np.zeros((b, m, MAP_ATTR_DIM), np.float32),
        "map_mask": np.zeros((b, m), bool),
    }
    for i, (a, f) in enumerate(zip(per, frames, strict=True)):
        for name, arr in a.items():
            out[name][i, : arr.shape[0]] = arr
        f.padded_agents, f.padded_polylines = n, m
    return FeatureBatch(out), frames


# --------------------------------------------------------------------------------------------
# Targets (training) and decoding (serving)
# --------------------------------------------------------------------------------------------


def _get(item: Any, name: str) -> np.ndarray:
    return np.asarray(item[name] if isinstance(item, Mapping) else getattr(item, name))


def build_targets(
    futures: Sequence[Any], frames: Sequence[SceneFrame], cfg: FeatureConfig
) -> dict[str, np.ndarray]:
    """Training targets aligned with `build_features` rows.

    `futures[i]` is a Window (or a mapping) with `future_xy (N, F, 2)` in the input frame,
    `future_valid (N, F)` and `future_risk (N, F)` in label units (NaN = unknown), agents in the
    same order as the segment. Returns float32 `target_traj [B, N, F, 2]` (each agent's own frame,
    as `agent_hist`), bool `target_valid [B, N, F]` (observed future of a real agent), float32
    `target_risk [B, N, F]` (target space, 0 where unknown), bool `target_risk_valid [B, N, F]`,
    float32 `target_conflict [B, N]` (1 = in a conflicting pair; from a Window's `conflict_agents()`
    or a mapping's `conflict_agents`) and bool `target_conflict_valid [B, N]` (real agent, known).
    """
    if len(futures) != len(frames):
        raise ValueError(f"build_targets: {len(futures)} futures for {len(frames)} frames")
    b, f_len = len(frames), cfg.future
    n = max(1, max(fr.padded_agents or fr.num_agents for fr in frames))
    traj = np.zeros((b, n, f_len, 2), np.float32)
    valid = np.zeros((b, n, f_len), bool)
    risk = np.zeros((b, n, f_len), np.float32)
    risk_valid = np.zeros((b, n, f_len), bool)
    conflict = np.zeros((b, n), np.float32)
    conflict_valid = np.zeros((b, n), bool)
    for i, (fut, fr) in enumerate(zip(futures, frames, strict=True)):
        xy, fv, fr_risk = (
            _get(fut, "future_xy"),
            _get(fut, "future_valid").astype(bool),
            _get(fut, "future_risk"),
        )
        k = fr.num_agents
        if xy.shape != (k, f_len, 2) or fv.shape != (k, f_len) or fr_risk.shape != (k, f_len):
            raise ValueError(
                f"build_targets: segment {fr.segment_id!r}: future arrays {xy.shape}, {fv.shape}, "
                f"{fr_risk.shape} do not match ({k}, {f_len}[, 2])"
            )
        v = fv & fr.agent_valid[:, None]
        traj[i, :k] = np.where(v[..., None], to_local(xy, fr.agent_pose), 0.0)
        valid[i, :k] = v
        rv = v & np.isfinite(fr_risk)
        risk[i, :k] = np.where(rv, risk_to_target(np.where(rv, fr_risk, 0.0), cfg), 0.0)
        risk_valid[i, :k] = rv
        agents = _conflict_agents(fut)
        if agents is not None:
            conflict[i, :k] = agents
            conflict_valid[i, :k] = fr.agent_valid
    return {"target_traj": traj, "target_valid": valid, "target_risk": risk, "target_risk_valid": risk_valid,
            "target_conflict": conflict, "target_conflict_valid": conflict_valid}


def _conflict_agents(item: Any) -> np.ndarray | None:
    """(N,) bool conflict-head target of one future, or None when it carries none."""
    if isinstance(item, Mapping):
        value = item.get("conflict_agents")
    else:
        method = getattr(item, "conflict_agents", None)
        value = method() if callable(method) else method
    return None if value is None else np.asarray(value, dtype=bool)


def softmax(logits: np.ndarray, axis: int = -1) -> np.ndarray:
    z = np.asarray(logits, dtype=np.float64)
    z = z - z.max(axis=axis, keepdims=True)
    e = np.exp(z)
    return e / e.sum(axis=axis, keepdims=True)


def decode_outputs(
    frames: Sequence[SceneFrame],
    traj: np.ndarray | Mapping[str, np.ndarray],
    risk: np.ndarray | None = None,
    mode_logits: np.ndarray | None = None,
    top_k: int | None = None,
    cfg: FeatureConfig | None = None,
    combiner: Any = None,
    conflict_logit: np.ndarray | None = None,
) -> list[dict[str, Any]]:
    """Network outputs -> one result per segment, in the input's coordinates and label units.

    `traj` may be the outputs mapping {"traj", "risk", "mode_logits"[, "conflict_logit"]} instead of
    the arrays. `combiner` is the model's fitted `model.fusion.Combiner` (None: `fusion.UNFITTED`).
    Per segment: `id`; `conflict_probability` (the combiner's probability of a FLUID conflict in
    the future, from `features`) and `score` (the same number: the scenario score); `calibrated`
    (False without a fitted combiner); `features` (the fusion inputs, `model.fusion`); `risk_peak`
    (max over real agents and steps of the mode-weighted risk, the old scenario score);
    `conflict_max` (largest per-agent conflict probability); `pred_conflict`, `pred_inv_ttc`
    (predicted-future SSMs, `model.future_ssm`); the explanation `driver` (agent id),
    `counterpart` (agent id, "" when no partner closes) and `peak_t_s` (s after the last history
    frame); `modes` (joint mode indices kept, most probable first) and `agents`: for every input
    agent, in input order, `id`, `valid` (real agent at the last history frame), `risk` (F,)
    float64 (probability-weighted over all K modes, label units), `conflict_probability` (the
    conflict head's; without one, the predicted-future probability), `trajectories` (k, F, 2)
    float64 in the input frame for the top-k modes, `probabilities` (k,) float64 (softmax over all
    K joint modes, so they sum to <= 1). Segments need their `SceneFrame.segment` (build_features
    sets it) for the predicted-future and last-frame measures.
    """
    from model.fusion import UNFITTED, capped_inverse_ttc, segment_features

    if isinstance(traj, Mapping):
        outputs = traj
        traj, risk, mode_logits = (outputs[n] for n in REQUIRED_OUTPUT_NAMES)
        conflict_logit = outputs.get("conflict_logit", conflict_logit)
    if risk is None or mode_logits is None:
        raise ValueError("decode_outputs: risk and mode_logits are required")
    cfg = cfg or FeatureConfig()
    combiner = combiner or UNFITTED
    traj = np.asarray(traj, dtype=np.float64)
    risk = np.asarray(risk, dtype=np.float64)
    probs = softmax(mode_logits, axis=-1)
    b, n_pad, k_all = traj.shape[:3]
    if len(frames) != b or risk.shape[:3] != (b, n_pad, k_all) or probs.shape != (b, k_all):
        raise ValueError(
            f"decode_outputs: shapes traj {traj.shape}, risk {risk.shape}, mode_logits {probs.shape} "
            f"do not match {len(frames)} frames"
        )
    head = None
    if conflict_logit is not None:
        head = 1.0 / (1.0 + np.exp(-np.asarray(conflict_logit, dtype=np.float64)))
        if head.shape != (b, n_pad):
            raise ValueError(f"decode_outputs: conflict_logit shape {head.shape}, expected {(b, n_pad)}")
    k = k_all if top_k is None else max(1, min(int(top_k), k_all))
    # element-wise over the whole batch (padding rows get the identity pose), then sliced per segment
    poses = np.zeros((b, n_pad, 3))
    for i, fr in enumerate(frames):
        poses[i, :fr.num_agents] = fr.agent_pose[:n_pad]
    glob_all = to_global(traj, poses[:, :, None, :])  # (B, N, K, F, 2) in the input frame
    every = [glob_all[i, :fr.num_agents] for i, fr in enumerate(frames)]  # (n, K, F, 2)
    risk_all = target_to_risk(risk, cfg)  # (B, N, K, F) label units
    orders = np.argsort(-probs, axis=1, kind="stable")[:, :k]
    ssms = _future_measures(frames, every, probs, cfg)
    last_ttc = _last_frame_ttc(frames)
    results = []
    for i, fr in enumerate(frames):
        order = orders[i]
        n = fr.num_agents
        risk_units = risk_all[i, :n]  # (n, K, F)
        weighted = np.einsum("k,nkf->nf", probs[i], risk_units)
        glob = every[i][:, order]
        real = fr.agent_valid
        ssm = ssms[i]
        agent_conflict = head[i, :n] if head is not None else ssm.agent_conflict
        risk_peak = float(weighted[real].max()) if real.any() and weighted.size else 0.0
        conflict_max = float(agent_conflict[real].max()) if real.any() else 0.0
        last_inv = float(capped_inverse_ttc(last_ttc[i]).max()) if n else 0.0
        feats = segment_features(risk_peak, conflict_max, ssm.conflict_probability, ssm.inv_ttc, last_inv)
        probability = combiner.probability(feats) if real.any() else 0.0  # no agent, no conflict
        driver, counterpart, peak = _explain(fr, real, weighted, agent_conflict, ssm, cfg)
        agents = [
            {
                "id": fr.agent_ids[a],
                "valid": bool(real[a]),
                "risk": weighted[a],
                "conflict_probability": float(agent_conflict[a]) if real[a] else 0.0,
                "trajectories": glob[a],
                "probabilities": probs[i, order],
            }
            for a in range(n)
        ]
        results.append({
            "id": fr.segment_id, "score": probability, "conflict_probability": probability,
            "calibrated": bool(combiner.calibrated), "features": feats, "risk_peak": risk_peak,
            "conflict_max": conflict_max, "pred_conflict": ssm.conflict_probability,
            "pred_inv_ttc": ssm.inv_ttc, "driver": driver, "counterpart": counterpart, "peak_t_s": peak,
            "modes": order, "agents": agents,
        })
    return results


def _future_measures(frames: Sequence[SceneFrame], every: list[np.ndarray], probs: np.ndarray,
                     cfg: FeatureConfig) -> list:
    """Predicted-future SSMs of every segment (all K modes) in one pass; empty without a segment."""
    from model.future_ssm import FutureSSM, future_ssm_batch

    e_i, e_f = np.zeros(0, np.int64), np.zeros(0)
    out = [FutureSSM(0.0, 0.0, np.zeros(fr.num_agents), e_i, e_i, e_f, e_f, e_f) for fr in frames]
    todo = [i for i, fr in enumerate(frames) if fr.segment is not None and fr.num_agents >= 2]
    done = future_ssm_batch([(frames[i].segment, every[i], probs[i], frames[i].agent_valid) for i in todo],
                            cfg.dt)
    for i, m in zip(todo, done, strict=True):
        out[i] = m
    return out


def _last_frame_ttc(frames: Sequence[SceneFrame]) -> list[np.ndarray]:
    """Last-history-frame TTC of every agent of every segment (inf without a segment)."""
    from model.fusion import last_frame_ttc

    out = [np.full(fr.num_agents, np.inf) for fr in frames]
    todo = [i for i, fr in enumerate(frames) if fr.segment is not None]
    for i, v in zip(todo, last_frame_ttc([frames[i].segment for i in todo],
                                         [frames[i].agent_valid for i in todo]), strict=True):
        out[i] = v
    return out


def _explain(fr: SceneFrame, real: np.ndarray, weighted: np.ndarray, agent_conflict: np.ndarray, ssm,
             cfg: FeatureConfig) -> tuple[str, str, float]:
    """(driver, counterpart, peak_t_s): the agent most likely in a conflict (ties: highest risk
    peak), the partner of its most conflict-prone predicted pair, and when that pair's TTC is
    smallest (else when the driver's predicted risk peaks)."""
    idx = np.flatnonzero(real)
    if idx.size == 0:
        return "", "", math.nan
    evidence = np.maximum(agent_conflict[idx], ssm.agent_conflict[idx])
    peaks = weighted[idx].max(axis=1) if weighted.size else np.zeros(idx.size)
    d = int(idx[np.lexsort((-peaks, -evidence))[0]])
    p = ssm.best_pair(involving=d)
    if p is not None:
        other = int(ssm.pair_b[p]) if int(ssm.pair_a[p]) == d else int(ssm.pair_a[p])
        peak = float(ssm.pair_peak_t_s[p])
        return fr.agent_ids[d], fr.agent_ids[other], peak
    step = int(np.argmax(weighted[d])) if weighted.shape[1] else 0
    return fr.agent_ids[d], "", float((step + 1) * cfg.dt)
