"""The implementations that the vectorised fast paths replaced, kept verbatim as oracles.

Each function here is the code as it stood before the speed-up commits on branch numpy-speed;
the oracle tests (test_conflicts, test_future_ssm, test_features) check that the fast paths give
exactly the same outputs on random and real inputs.
"""

from __future__ import annotations

import functools
import math

import numpy as np

from model.features import (
    AGENT_ATTR_DIM,
    AGENT_TYPES,
    MAP_ATTR_DIM,
    POLYLINE_TYPES,
    Polyline,
    SceneFrame,
    SegmentError,
    ValidatedSegment,
    _coordinates_ok,
    _last_valid_index,
    _prepare,
    rotate,
    scene_origin,
    to_local,
    wrap_angle,
)
from model.future_ssm import FUTURE_CONFLICTS, MIN_HEADING_SPEED, MIN_TTC_S, FutureSSM, _empty
from model.polylines import drop_repeated_points, local_arc_length, polyline_lengths, pose_at_middle
from risk_labels.conflict_rule import ConflictConfig, WindowTracks, parallel_sideswipe
from risk_labels.geometry import box_overlap, ttc_boxes
from risk_labels.types import normalise_agent_type


def predicted_states(xy: np.ndarray, last_xy: np.ndarray, last_psi: np.ndarray, dt: float):
    """(vx, vy, psi) (n, K, F) of predicted positions xy (n, K, F, 2) after the last observed state:
    the numpy form that `model.future_kernels.expand_tracks` replaced."""
    prev = np.concatenate([np.broadcast_to(last_xy[:, None, None, :], xy[:, :, :1].shape), xy[:, :, :-1]], 2)
    v = (xy - prev) / dt
    speed = np.hypot(v[..., 0], v[..., 1])
    moving = speed >= MIN_HEADING_SPEED
    psi = np.where(moving, np.arctan2(v[..., 1], v[..., 0]), np.nan)
    # carry the last moving heading forward (the observed heading before the first one)
    f = psi.shape[-1]
    idx = np.where(moving, np.arange(f), -1)
    idx = np.maximum.accumulate(idx, axis=-1)
    start = np.broadcast_to(last_psi[:, None, None], psi.shape[:-1] + (1,))
    filled = np.take_along_axis(np.concatenate([start, np.nan_to_num(psi)], -1), idx + 1, axis=-1)
    return v[..., 0], v[..., 1], filled


def expanded_tracks(segment, future_xy: np.ndarray, agents: np.ndarray, dt: float) -> WindowTracks:
    """History + mode-k future of `agents` (indices into the segment) for every mode, stacked.

    future_xy (n_seg, K, F, 2) in the input frame; rows k * len(agents) + a of the result.
    """
    agents = np.asarray(agents, dtype=np.int64)
    n, k_modes = agents.size, future_xy.shape[1]
    hx, hy = np.asarray(segment.x)[agents], np.asarray(segment.y)[agents]
    hvx, hvy = np.asarray(segment.vx)[agents], np.asarray(segment.vy)[agents]
    hpsi, hvalid = np.asarray(segment.heading)[agents], np.asarray(segment.valid, bool)[agents]
    xy = np.asarray(future_xy, dtype=np.float64)[agents]  # (n, K, F, 2)
    last = hvalid.shape[1] - 1
    vx, vy, psi = predicted_states(xy, np.stack([hx[:, last], hy[:, last]], -1), hpsi[:, last], dt)

    def stack(hist: np.ndarray, fut: np.ndarray) -> np.ndarray:  # (n, H), (n, K, F) -> (K n, H + F)
        h = np.broadcast_to(hist[None], (k_modes,) + hist.shape)
        return np.concatenate([h, fut.transpose(1, 0, 2)], axis=2).reshape(k_modes * n, -1)

    f = xy.shape[2]
    types = [segment.agent_types[a] for a in agents.tolist()]
    return WindowTracks(
        agent_ids=[f"{k}:{a}" for k in range(k_modes) for a in agents.tolist()],
        agent_types=types * k_modes,
        length=np.tile(np.asarray(segment.length, dtype=np.float64)[agents], k_modes),
        width=np.tile(np.asarray(segment.width, dtype=np.float64)[agents], k_modes),
        x=stack(hx, xy[..., 0]), y=stack(hy, xy[..., 1]), vx=stack(hvx, vx), vy=stack(hvy, vy),
        psi=stack(hpsi, psi), valid=stack(hvalid, np.ones((n, k_modes, f), bool)),
        n_history=hvalid.shape[1], dt=dt,
    )


def pair_frame_ttc_reference(tracks: WindowTracks, i: np.ndarray, j: np.ndarray,
                             cfg: ConflictConfig) -> np.ndarray:
    """`risk_labels.conflict_rule.pair_frame_ttc` before the swept-box pre-cull."""
    h = tracks.n_history
    sl = slice(h, tracks.num_frames)
    x, y = np.asarray(tracks.x)[:, sl], np.asarray(tracks.y)[:, sl]
    vx, vy = np.asarray(tracks.vx)[:, sl], np.asarray(tracks.vy)[:, sl]
    psi, valid = np.asarray(tracks.psi)[:, sl], np.asarray(tracks.valid)[:, sl]
    length, width = np.asarray(tracks.length), np.asarray(tracks.width)
    reach = np.hypot(length, width) / 2
    ok = valid[i] & valid[j]
    dx, dy = x[j] - x[i], y[j] - y[i]
    dvx, dvy = vx[j] - vx[i], vy[j] - vy[i]
    dv2 = dvx * dvx + dvy * dvy
    t_near = np.clip(-(dx * dvx + dy * dvy) / np.maximum(dv2, 1e-12), 0.0, cfg.ttc_horizon_s)
    cx, cy = dx + dvx * t_near, dy + dvy * t_near
    r = (reach[i] + reach[j])[:, None]
    ok &= cx * cx + cy * cy <= r * r * (1.0 + 1e-9) + 1e-9
    ttc = np.full(ok.shape, np.inf)
    p, f = np.nonzero(ok)
    if p.size:
        a, b = i[p], j[p]
        side = parallel_sideswipe(x[a, f], y[a, f], psi[a, f], width[a], x[b, f], y[b, f], psi[b, f],
                                  width[b], cfg.parallel_heading_deg)
        p, f, a, b = p[~side], f[~side], a[~side], b[~side]
        ttc[p, f] = ttc_boxes(x[a, f], y[a, f], psi[a, f], length[a], width[a], vx[a, f], vy[a, f],
                              x[b, f], y[b, f], psi[b, f], length[b], width[b], vx[b, f], vy[b, f],
                              horizon=cfg.ttc_horizon_s)
    return np.where(ttc <= cfg.ttc_horizon_s, ttc, np.inf)


PET_PAIR_BLOCK = 256  # pairs whose T x T frame grids are examined at once (bounds memory)


def pair_pet_reference(tracks: WindowTracks, i: np.ndarray, j: np.ndarray) -> np.ndarray:
    """`risk_labels.conflict_rule.pair_pet` before the compiled loop: (P,) observed PET (s) over all
    window frames, min |a - b| dt with box_i(a) overlapping box_j(b).

    Vectorised over pairs and frame pairs: the (pair, frame a, frame b) triples whose centres are
    within the two half-diagonals (a cull that never drops an overlap) get one separating-axis test.
    """
    x, y, psi = (np.asarray(v, dtype=np.float64) for v in (tracks.x, tracks.y, tracks.psi))
    valid = np.asarray(tracks.valid, dtype=bool)
    length, width = np.asarray(tracks.length, dtype=np.float64), np.asarray(tracks.width, dtype=np.float64)
    i, j = np.asarray(i, dtype=np.int64), np.asarray(j, dtype=np.int64)
    out = np.full(i.shape, np.inf)
    half_diag = np.hypot(length, width) / 2
    for lo in range(0, i.size, PET_PAIR_BLOCK):
        a, b = i[lo:lo + PET_PAIR_BLOCK], j[lo:lo + PET_PAIR_BLOCK]
        d2 = (x[a][:, :, None] - x[b][:, None, :]) ** 2 + (y[a][:, :, None] - y[b][:, None, :]) ** 2
        reach = (half_diag[a] + half_diag[b])[:, None, None]
        near = (d2 <= reach * reach) & valid[a][:, :, None] & valid[b][:, None, :]
        p, fa, fb = np.nonzero(near)
        if p.size == 0:
            continue
        pa, pb = a[p], b[p]
        hit = box_overlap(x[pa, fa], y[pa, fa], psi[pa, fa], length[pa], width[pa],
                          x[pb, fb], y[pb, fb], psi[pb, fb], length[pb], width[pb])
        if hit.any():
            gap = np.full(a.size, np.iinfo(np.int64).max)
            np.minimum.at(gap, p[hit], np.abs(fa[hit] - fb[hit]))
            found = gap < np.iinfo(np.int64).max
            out[lo + np.flatnonzero(found)] = gap[found] * tracks.dt
    return out


# --- model.future_ssm ---


def mode_pairs(types: list[str], n: int, k_modes: int, cfg: ConflictConfig):
    """Vehicle pairs (a < b, (P,) indices among the n agents) and, mode-major over K modes, each
    pair-mode's mode (P K,) and rows in the expanded tracks (P K,)."""
    veh = np.flatnonzero([t in cfg.vehicle_types for t in types[:n]])
    a, b = np.triu_indices(veh.size, k=1)
    a, b = veh[a], veh[b]
    k = np.repeat(np.arange(k_modes), a.size)
    return a, b, k, np.tile(a, k_modes) + k * n, np.tile(b, k_modes) + k * n


def _concat_tracks(parts: list[WindowTracks], dt: float) -> WindowTracks:
    def cat(name):
        return np.concatenate([np.asarray(getattr(t, name)) for t in parts], axis=0)

    return WindowTracks(
        agent_ids=[i for t in parts for i in t.agent_ids],
        agent_types=[i for t in parts for i in t.agent_types],
        length=cat("length"), width=cat("width"), x=cat("x"), y=cat("y"), vx=cat("vx"), vy=cat("vy"),
        psi=cat("psi"), valid=cat("valid"), n_history=parts[0].n_history, dt=dt)


def future_ssm_batch_reference(items, dt: float, cfg: ConflictConfig | None = None) -> list[FutureSSM]:
    """`model.future_ssm.future_ssm_batch` before the batch-wide track building (per-segment
    `expanded_tracks` concatenated, mode-major rows) and the scatter in `_segment_measures`."""
    cfg = cfg or FUTURE_CONFLICTS
    out: list[FutureSSM | None] = [None] * len(items)
    parts, jobs, offset = [], [], 0
    for s, (segment, future_xy, probs, real) in enumerate(items):
        n_seg = len(segment.agent_ids)
        agents = np.flatnonzero(np.asarray(real, dtype=bool))
        probs = np.asarray(probs, dtype=np.float64)
        if agents.size < 2:
            out[s] = _empty(n_seg)
            continue
        tracks = expanded_tracks(segment, future_xy, agents, dt)
        a, b, mode, rows_a, rows_b = mode_pairs(tracks.agent_types, agents.size, probs.size, cfg)
        if a.size == 0:
            out[s] = _empty(n_seg)
            continue
        parts.append(tracks)
        jobs.append((s, n_seg, agents, probs, a, b, mode, rows_a + offset, rows_b + offset))
        offset += len(tracks.agent_ids)
    if not jobs:
        return out  # type: ignore[return-value]
    tracks = _concat_tracks(parts, dt)
    rows_a = np.concatenate([j[7] for j in jobs])
    rows_b = np.concatenate([j[8] for j in jobs])
    ttc = pair_frame_ttc_reference(tracks, rows_a, rows_b, cfg)  # (sum of K P, F)
    min_ttc = ttc.min(axis=1)
    cand = np.flatnonzero((min_ttc >= 0) & (min_ttc <= cfg.ttc_max_s))
    conflict = np.zeros(min_ttc.shape, bool)
    if cand.size:
        pet = pair_pet_reference(tracks, rows_a[cand], rows_b[cand])
        conflict[cand] = (pet >= 0) & (pet <= cfg.pet_max_s)
    start = 0
    for s, n_seg, agents, probs, a, b, _mode, ra, _rb in jobs:
        stop = start + ra.size
        out[s] = segment_measures_reference(n_seg, agents, probs, a, b, ttc[start:stop], min_ttc[start:stop],
                                   conflict[start:stop], dt)
        start = stop
    return out  # type: ignore[return-value]


def segment_measures_reference(n_seg, agents, probs, a, b, ttc, min_ttc, conflict, dt) -> FutureSSM:
    """One segment's measures from its pair-mode TTC (K P, F) and conflict flags (mode-major), in
    numpy (the oracle of the compiled `model.future_kernels.segment_measures`)."""
    k_modes, n_pairs = probs.size, a.size
    conflict_km = conflict.reshape(k_modes, n_pairs)
    inv = np.where(np.isfinite(min_ttc), 1.0 / np.maximum(min_ttc, MIN_TTC_S), 0.0)
    inv_km = inv.reshape(k_modes, n_pairs)
    mode_conflict = conflict_km.any(1)
    agent_conflict = np.zeros(n_seg)
    for k in np.flatnonzero(mode_conflict):
        members = np.unique(np.concatenate([a[conflict_km[k]], b[conflict_km[k]]]))
        agent_conflict[agents[members]] += probs[k]
    # each pair's explaining mode: likeliest conflicting one, else likeliest closing one
    closing = np.isfinite(min_ttc.reshape(k_modes, n_pairs))
    weight = np.where(conflict_km, probs[:, None] + 1.0, np.where(closing, probs[:, None], -1.0))
    best_mode = np.argmax(weight, axis=0)  # (P,)
    best_rows = best_mode * n_pairs + np.arange(n_pairs)
    peak = (np.argmin(ttc[best_rows], axis=1) + 1) * dt
    peak = np.where(closing[best_mode, np.arange(n_pairs)], peak, np.nan)
    return FutureSSM(
        conflict_probability=float(probs[mode_conflict].sum()),
        inv_ttc=float((probs * inv_km.max(1)).sum()),
        agent_conflict=agent_conflict,
        pair_a=agents[a], pair_b=agents[b],
        pair_conflict=(probs[:, None] * conflict_km).sum(0),
        pair_inv_ttc=(probs[:, None] * inv_km).sum(0),
        pair_peak_t_s=peak.astype(np.float64),
    )


# --- model.features ---


def segment_arrays_reference(seg, cfg):
    """`model.features._segment_arrays` before the map features were built for a whole batch at once."""
    n = seg.num_agents
    idx = _last_valid_index(seg.valid) if n else np.zeros(0, dtype=int)
    rows = np.arange(n)
    pose = (
        np.stack([seg.x[rows, idx], seg.y[rows, idx], seg.heading[rows, idx]], axis=-1)
        if n
        else np.zeros((0, 3))
    )
    present = seg.valid[:, -1] if n else np.zeros(0, dtype=bool)
    origin = scene_origin(pose[:, 0], pose[:, 1], present)
    xy = np.stack([seg.x, seg.y], axis=-1)  # (N, H, 2)
    local_xy = to_local(xy, pose)
    local_v = rotate(np.stack([seg.vx, seg.vy], axis=-1), -pose[:, 2:3])
    dh = seg.heading - pose[:, 2:3]
    hist = np.concatenate([local_xy, local_v, np.cos(dh)[..., None], np.sin(dh)[..., None]], axis=-1)
    hist = np.where(seg.valid[..., None], hist, 0.0)
    scene_pose = np.concatenate([pose[:, :2] - origin, wrap_angle(pose[:, 2:3])], axis=-1)
    attr = np.zeros((n, AGENT_ATTR_DIM))
    attr[:, 0], attr[:, 1] = seg.length, seg.width
    for i, t in enumerate(seg.agent_types):
        attr[i, 2 + AGENT_TYPES.index(t)] = 1.0
    agent_xy = pose[present, :2] if present.any() else pose[:, :2]
    kept_pts, kept_off, kept_types, res = _prepare(seg.polylines, origin, agent_xy, cfg)
    m = len(kept_types)
    pts, off = drop_repeated_points(kept_pts, kept_off)  # as _flatten would on the kept pieces
    arc = local_arc_length(pts, off)
    totals = polyline_lengths(pts, off, arc)
    idx_m = np.arange(m)
    pose_m = pose_at_middle(pts, off, idx_m, np.zeros(m), totals, arc)
    map_points = to_local(res, pose_m)
    map_pose = np.concatenate([pose_m[:, :2] - origin, pose_m[:, 2:]], axis=-1)
    map_attr = np.zeros((m, MAP_ATTR_DIM))
    map_attr[idx_m, [POLYLINE_TYPES.index(t) for t in kept_types]] = 1.0
    arrays = {
        "agent_hist": hist,
        "agent_hist_mask": seg.valid.copy(),
        "agent_pose": scene_pose,
        "agent_attr": attr,
        "agent_mask": present.copy(),
        "map_points": map_points,
        "map_pose": map_pose,
        "map_attr": map_attr,
        "map_mask": np.ones(m, dtype=bool),
    }
    frame = SceneFrame(
        segment_id=seg.id,
        origin=origin,
        agent_pose=pose,
        agent_ids=list(seg.agent_ids),
        agent_valid=present.copy(),
        num_agents=n,
        num_polylines=m,
        padded_agents=0,
        padded_polylines=0,
        segment=seg,
    )
    return arrays, frame


def validate_segment_reference(segment, cfg):
    """`model.features.validate_segment` before the five history arrays were checked in one pass
    and conforming polylines skipped the per-polyline conversion."""
    sid = getattr(segment, "id", "?")

    def fail(field: str, why: str) -> SegmentError:
        return SegmentError(sid, field, why)

    if not isinstance(segment.id, str) or not segment.id:
        raise fail("id", "must be a non-empty string")
    try:
        dt = float(segment.dt)
    except (TypeError, ValueError):
        raise fail("dt", f"must be a number, got {segment.dt!r}") from None
    if not math.isfinite(dt) or abs(dt - cfg.dt) > cfg.dt_tolerance:
        raise fail("dt", f"{dt} s differs from the model's sampling period {cfg.dt} s")
    ids = [str(a) for a in segment.agent_ids]
    n = len(ids)
    if n > cfg.max_agents:
        raise fail("agents", f"{n} agents exceed max_agents={cfg.max_agents}")
    if len(set(ids)) != n:
        dup = next(a for a in ids if ids.count(a) > 1)
        raise fail("agent_ids", f"duplicate agent id {dup!r}")
    if len(segment.agent_types) != n:
        raise fail("agent_types", f"has {len(segment.agent_types)} entries for {n} agents")
    types = []
    for i, t in enumerate(segment.agent_types):
        try:
            types.append(normalise_agent_type(t))
        except ValueError as exc:
            raise fail(f"agents[{i}].type", str(exc)) from None

    def vector(name: str) -> np.ndarray:
        try:
            v = np.asarray(getattr(segment, name), dtype=np.float64).reshape(-1)
        except (TypeError, ValueError):
            raise fail(name, "must be numeric") from None
        if v.shape != (n,):
            raise fail(name, f"expected {n} values, got shape {v.shape}")
        bad = np.flatnonzero(~np.isfinite(v) | (v <= 0))
        if bad.size:
            raise fail(f"agents[{bad[0]}].{name}", f"must be a positive finite number, got {v[bad[0]]}")
        return v

    length, width = vector("length"), vector("width")
    raw_valid = np.asarray(segment.valid)
    if n == 0 and raw_valid.size == 0:
        raw_valid = np.zeros((0, cfg.history), dtype=bool)
    if raw_valid.ndim != 2 or raw_valid.shape[0] != n:
        raise fail("valid", f"expected shape ({n}, H), got {raw_valid.shape}")
    h_in = raw_valid.shape[1] if n else cfg.history
    if not 1 <= h_in <= cfg.history:
        raise fail("valid", f"{h_in} history frames; the model takes 1..{cfg.history}")
    pad = cfg.history - h_in
    valid = np.zeros((n, cfg.history), dtype=bool)
    valid[:, pad:] = raw_valid.astype(bool)
    arrays = {}
    for name in ("x", "y", "vx", "vy", "heading"):
        try:
            a = np.asarray(getattr(segment, name), dtype=np.float64)
        except (TypeError, ValueError):
            raise fail(name, "must be numeric") from None
        if a.shape != (n, h_in) and not (n == 0 and a.size == 0):
            raise fail(name, f"expected shape ({n}, {h_in}) like valid, got {a.shape}")
        full = np.zeros((n, cfg.history))
        if n:
            full[:, pad:] = a
        bad = valid & ~np.isfinite(full)
        if name in ("x", "y"):
            bad |= valid & (np.abs(full) > cfg.max_coordinate_m)
        if bad.any():
            i, t = np.argwhere(bad)[0]
            raise fail(f"agents[{i}].{name}[{t - pad}]", f"invalid value {full[i, t]}")
        arrays[name] = np.where(valid, full, 0.0)
    no_obs = np.flatnonzero(~valid.any(axis=1))
    if no_obs.size:
        raise fail(f"agents[{no_obs[0]}].valid", "the agent has no observed history frame")
    polylines: list[Polyline] = []

    def check_coordinates() -> None:
        # one array pass over all polylines checked so far; the loop only finds which one failed
        if polylines and not _coordinates_ok(np.concatenate([pl.points for pl in polylines]), cfg):
            j = next(j for j, pl in enumerate(polylines) if not _coordinates_ok(pl.points, cfg))
            raise fail(f"polylines[{j}].points", "contains a non-finite or out-of-range coordinate")

    for j, pl in enumerate(segment.polylines):
        if pl.type not in POLYLINE_TYPES:
            check_coordinates()  # an earlier polyline's error comes first
            raise fail(
                f"polylines[{j}].type",
                f"unknown type {pl.type!r}; expected one of {', '.join(POLYLINE_TYPES)}",
            )
        try:
            pts = np.asarray(pl.points, dtype=np.float64)
        except (TypeError, ValueError):
            check_coordinates()
            raise fail(f"polylines[{j}].points", "must be numeric [[x, y], ...]") from None
        if pts.ndim != 2 or pts.shape[1] != 2 or pts.shape[0] < 2:
            check_coordinates()
            raise fail(
                f"polylines[{j}].points", f"expected at least 2 points of shape (P, 2), got {pts.shape}"
            )
        polylines.append(Polyline(pl.type, pts))
    check_coordinates()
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


# --- real inputs for the oracle tests ---


@functools.cache
def recording_windows(path: str) -> tuple:
    """Training windows (history segment with its map polylines + true future) cut from one real
    recording exactly as `training.windows` cuts them; cached for the session."""
    from pathlib import Path

    from model.features import FeatureConfig
    from model.maps import find_map, load_map
    from risk_labels.recordings import load_recording
    from training.windows import windows_from_recording

    rec = load_recording(Path(path))
    map_path = find_map(rec.scenario, Path(path), None)
    map_data = load_map(map_path) if map_path is not None else None
    return tuple(windows_from_recording(rec, {"risk": np.zeros_like(rec.x)}, FeatureConfig(), map_data))


def _cumsum_per_group(values: np.ndarray, sizes: np.ndarray) -> np.ndarray:
    """np.cumsum over each consecutive group of `values` (group g has sizes[g] entries), restarted
    per group and bit for bit the cumsum of the group alone (a padded grid's row cumsum adds in
    order, like a 1-d cumsum; very uneven groups are summed one by one instead). The numpy form
    of the running sums that `model.polyline_kernels` now adds in its loops."""
    z = len(values)
    if z == 0:
        return np.zeros(0)
    if len(sizes) == 1:  # one segment (the service's batches of one)
        return np.cumsum(values)
    first = np.cumsum(sizes) - sizes
    width = int(sizes.max())
    if len(sizes) * width > 8 * z + 4096:
        return np.concatenate([np.cumsum(values[a:a + k]) for a, k in zip(first, sizes, strict=True)])
    group = np.repeat(np.arange(len(sizes)), sizes)
    col = np.arange(z) - first[group]
    grid = np.zeros((len(sizes), width))
    grid[group, col] = values
    return np.cumsum(grid, axis=1)[group, col]


def segment_arc_reference(points: np.ndarray, offsets: np.ndarray, seg_of: np.ndarray,
                          n_seg: int) -> np.ndarray:
    """`features._segment_arc` as it was in numpy (now `model.polyline_kernels.segment_arc`):
    `local_arc_length` of each segment's own (points, offsets) over many segments' polylines at
    once (`seg_of`: the segment of each polyline, non-decreasing), bit for bit."""
    z = len(points)
    if z == 0:
        return np.zeros(0)
    counts = np.diff(offsets)
    d = np.zeros(z)
    d[1:] = np.hypot(points[1:, 0] - points[:-1, 0], points[1:, 1] - points[:-1, 1])
    starts = offsets[:-1][counts > 0]
    d[starts] = 0.0
    c = _cumsum_per_group(d, np.bincount(seg_of, weights=counts, minlength=n_seg).astype(np.int64))
    return c - np.repeat(c[starts], counts[counts > 0])
