"""Compiled (numba) loops over agent pairs for the conflict rule: per-frame box TTC and observed PET.

Why compiled: the rule is evaluated per (pair, frame) with a cheap test that rejects most entries
and an exact box test on the few survivors. Vectorised numpy pays a pass over every entry per
operation (a few dozen passes) and a gather per survivor; the service decodes small batches
(a few segments, tens of pairs), where those passes are mostly call overhead. A loop that stops
at the first failed test does the same arithmetic once per entry, without the GIL.

The arithmetic is the vectorised code's, operation for operation and in the same order
(IEEE double, no fast-math, no fused multiply-add), so results equal the numpy kernels bit for
bit; `tests/test_conflicts.py` checks that against them on random and real windows. The
numpy forms they replaced live on as oracles in `tests/fast_path_reference.py`.
"""

from __future__ import annotations

import math

import numpy as np

from risk_labels.jit import compiled as _compiled

REACH_REL_SLACK = 1e-9  # the centre cull keeps pairs within (1 + slack) r^2 + slack of touching
REACH_ABS_SLACK = 1e-9  # m^2
MIN_REL_SPEED_SQ = 1e-12  # (m/s)^2, floor of |dv|^2 in the closest-approach time
PARALLEL_SLACK_RAD = 1e-12  # headings this close to the sideswipe limit count as parallel


@_compiled(release_gil=False)
def _wrap(a: float) -> float:
    """(a + pi) mod 2 pi - pi with numpy's floor-mod sign rule (numba's % on floats follows Python)."""
    return (a + math.pi) % (2.0 * math.pi) - math.pi


@_compiled(release_gil=False)
def _axis_interval(p: float, s: float, r: float, enter: float, leave: float):
    """Intersect [enter, leave] with {t : -r <= p + t s <= r} (one separating axis)."""
    if s != 0.0:
        t1 = (-r - p) / s
        t2 = (r - p) / s
        lo = t1 if t1 < t2 else t2  # np.minimum / np.maximum on finite values
        hi = t2 if t1 < t2 else t1
    elif -r <= p <= r:
        lo, hi = -math.inf, math.inf
    else:
        lo, hi = math.inf, -math.inf
    return (lo if lo > enter else enter), (hi if hi < leave else leave)


@_compiled(release_gil=False)
def _axis_radii(c1, s1, hl1, hw1, c2, s2, hl2, hw2):
    """The two boxes' summed half-extents along box 1's axes (u1, v1), then box 2's (u2, v2): the
    separating-axis bounds of `geometry._overlap_cs` and `_contact_interval_cs`."""
    cd = abs(c1 * c2 + s1 * s2)  # |u1 . u2| = |v1 . v2|
    sd = abs(s2 * c1 - c2 * s1)  # |u1 . v2| = |v1 . u2|
    return (hl1 + hl2 * cd + hw2 * sd, hw1 + hl2 * sd + hw2 * cd,
            hl2 + hl1 * cd + hw1 * sd, hw2 + hl1 * sd + hw1 * cd)


@_compiled(release_gil=False)
def box_ttc(dx, dy, wx, wy, c1, s1, hl1, hw1, c2, s2, hl2, hw2, horizon) -> float:
    """`geometry.ttc_boxes` of one pair: first contact time of box 2 moving at (wx, wy) relative
    to box 1, offset (dx, dy) from it; inf when none within the horizon (and for NaN input, where
    numpy's NaN-propagating min / max end the same way)."""
    if math.isnan(dx + dy + wx + wy + c1 + s1 + c2 + s2):
        return math.inf
    ru1, rv1, ru2, rv2 = _axis_radii(c1, s1, hl1, hw1, c2, s2, hl2, hw2)
    enter, leave = -math.inf, math.inf
    enter, leave = _axis_interval(dx * c1 + dy * s1, wx * c1 + wy * s1, ru1, enter, leave)
    enter, leave = _axis_interval(dx * -s1 + dy * c1, wx * -s1 + wy * c1, rv1, enter, leave)
    enter, leave = _axis_interval(dx * c2 + dy * s2, wx * c2 + wy * s2, ru2, enter, leave)
    enter, leave = _axis_interval(dx * -s2 + dy * c2, wx * -s2 + wy * c2, rv2, enter, leave)
    first = enter if enter > 0.0 else 0.0
    if first <= leave and first <= horizon:
        return first
    return math.inf


@_compiled(release_gil=False)
def pair_frame_ttc_loop(x, y, vx, vy, psi, valid, length, width, i, j, first, horizon, parallel_rad, out):
    """Fill out (P, T - first) with each pair's box TTC at each frame from `first` on (inf stays
    where the rule skips it).

    Per entry: both observed; centres' closest approach within the horizon no further than the
    two circumradii; not a parallel sideswipe; then the exact box TTC (`conflict_rule.pair_frame_ttc`).
    """
    n_frames = x.shape[1]
    for p in range(i.shape[0]):
        a, b = i[p], j[p]
        reach = math.hypot(length[a], width[a]) / 2 + math.hypot(length[b], width[b]) / 2
        r2 = reach * reach * (1.0 + REACH_REL_SLACK) + REACH_ABS_SLACK
        for f in range(first, n_frames):
            if not (valid[a, f] and valid[b, f]):
                continue
            dx, dy = x[b, f] - x[a, f], y[b, f] - y[a, f]
            dvx, dvy = vx[b, f] - vx[a, f], vy[b, f] - vy[a, f]
            dv2 = dvx * dvx + dvy * dvy
            if dv2 < MIN_REL_SPEED_SQ:  # comparisons are False for NaN, which stays, as in np.maximum
                dv2 = MIN_REL_SPEED_SQ
            t = -(dx * dvx + dy * dvy) / dv2
            if t < 0.0:  # np.clip(t, 0, horizon), NaN kept
                t = 0.0
            elif t > horizon:
                t = horizon
            cx, cy = dvx * t + dx, dvy * t + dy
            if not cx * cx + cy * cy <= r2:
                continue
            pa, pb = psi[a, f], psi[b, f]
            dpsi = abs(_wrap(pa - pb))
            sa, ca, sb, cb = math.sin(pa), math.cos(pa), math.sin(pb), math.cos(pb)
            mean = math.atan2(sa + sb, ca + cb)
            lateral = abs(-dx * math.sin(mean) + dy * math.cos(mean))
            if dpsi <= parallel_rad + PARALLEL_SLACK_RAD and lateral >= (width[a] + width[b]) / 2:
                continue
            out[p, f - first] = box_ttc(dx, dy, dvx, dvy, ca, sa, 0.5 * length[a], 0.5 * width[a],
                                cb, sb, 0.5 * length[b], 0.5 * width[b], horizon)


@_compiled(release_gil=False)
def boxes_overlap(dx, dy, c1, s1, hl1, hw1, c2, s2, hl2, hw2) -> bool:
    """`geometry.box_overlap` of one pair (closed boxes; (dx, dy) = centre 2 - centre 1)."""
    ru1, rv1, ru2, rv2 = _axis_radii(c1, s1, hl1, hw1, c2, s2, hl2, hw2)
    return not (abs(dx * c1 + dy * s1) > ru1 or abs(-dx * s1 + dy * c1) > rv1
                or abs(dx * c2 + dy * s2) > ru2 or abs(-dx * s2 + dy * c2) > rv2)


@_compiled(release_gil=False)
def pair_pet_loop(x, y, psi, valid, length, width, i, j, dt, out):
    """Fill out (P,) with each pair's observed PET: min |fa - fb| dt over frames whose boxes overlap
    (inf stays where none do). Centres further apart than the two half-diagonals are skipped
    (`conflict_rule.pair_pet`)."""
    n_frames = x.shape[1]
    for p in range(i.shape[0]):
        a, b = i[p], j[p]
        reach = math.hypot(length[a], width[a]) / 2 + math.hypot(length[b], width[b]) / 2
        hla, hwa, hlb, hwb = 0.5 * length[a], 0.5 * width[a], 0.5 * length[b], 0.5 * width[b]
        best = -1
        for fa in range(n_frames):
            if not valid[a, fa]:
                continue
            ca, sa = math.cos(psi[a, fa]), math.sin(psi[a, fa])
            for fb in range(n_frames):
                gap = fa - fb if fa >= fb else fb - fa
                if not valid[b, fb] or (best >= 0 and gap >= best):
                    continue
                dx, dy = x[b, fb] - x[a, fa], y[b, fb] - y[a, fa]  # (a - b)^2 = (b - a)^2 exactly
                if not dx * dx + dy * dy <= reach * reach:
                    continue
                if boxes_overlap(dx, dy, ca, sa, hla, hwa, math.cos(psi[b, fb]), math.sin(psi[b, fb]),
                                 hlb, hwb):
                    best = gap
        if best >= 0:
            out[p] = best * dt


def pair_frame_ttc(x, y, vx, vy, psi, valid, length, width, i, j, first: int, horizon: float,
                   parallel_heading_deg: float) -> np.ndarray:
    """(P, T - first) per-frame box TTC of pairs (i, j) over frames first.. (see `pair_frame_ttc_loop`)."""
    _check_shapes((x, y, vx, vy, psi, valid), (length, width))
    i, j = _checked_pairs(i, j, np.shape(x)[0])
    out = np.full((i.size, max(np.shape(x)[1] - first, 0)), np.inf)
    pair_frame_ttc_loop(*_f64(x, y, vx, vy, psi), np.ascontiguousarray(valid, dtype=np.bool_),
                        *_f64(length, width), i, j, int(first), float(horizon),
                        math.radians(parallel_heading_deg), out)
    return out


def pair_pet(x, y, psi, valid, length, width, i, j, dt: float) -> np.ndarray:
    """(P,) observed PET (s) of pairs (i, j) over all given frames (see `pair_pet_loop`)."""
    _check_shapes((x, y, psi, valid), (length, width))
    i, j = _checked_pairs(i, j, np.shape(x)[0])
    out = np.full(i.shape, np.inf)
    pair_pet_loop(*_f64(x, y, psi), np.ascontiguousarray(valid, dtype=np.bool_), *_f64(length, width),
                  i, j, float(dt), out)
    return out


@_compiled(release_gil=False)
def least_ttc_loop(x, y, vx, vy, c, s, hl, hw, radius, i, j, horizon, out):
    """Per agent, the least box TTC over pairs (i, j): `ssm._ttc_kernel` (the circle cull, then
    the contact interval) per pair, reduced with min into out[i] and out[j]."""
    for p in range(i.size):
        a, b = i[p], j[p]
        dx, dy, wx, wy = x[b] - x[a], y[b] - y[a], vx[b] - vx[a], vy[b] - vy[a]
        if not math.hypot(dx, dy) - radius[a] - radius[b] <= math.hypot(wx, wy) * horizon:
            continue  # circumscribed circles cannot meet within the horizon (NaN: no value either)
        t = box_ttc(dx, dy, wx, wy, c[a], s[a], hl[a], hw[a], c[b], s[b], hl[b], hw[b], horizon)
        if t < out[a]:
            out[a] = t
        if t < out[b]:
            out[b] = t


def least_ttc(x, y, vx, vy, c, s, hl, hw, radius, i, j, horizon: float) -> np.ndarray:
    """(N,) least box TTC (s) of each agent over the pairs (i, j) it is in, inf where none closes
    within the horizon: `ssm.ttc` from its per-agent arrays (cos / sin of the heading, half
    length and width, circumscribed radius)."""
    per_agent = _f64(x, y, vx, vy, c, s, hl, hw, radius)
    if any(a.ndim != 1 or a.shape != per_agent[0].shape for a in per_agent):
        raise ValueError(f"least_ttc needs (N,) arrays of one agent set, got {[a.shape for a in per_agent]}")
    i, j = _checked_pairs(i, j, per_agent[0].size)
    out = np.full(per_agent[0].size, np.inf)
    least_ttc_loop(*per_agent, i, j, float(horizon), out)
    return out


def _check_shapes(per_frame, per_agent) -> None:
    """(N, T) state arrays and (N,) sizes of one agent set (the loops index them unchecked)."""
    shape = np.shape(per_frame[0])
    if len(shape) != 2 or any(np.shape(a) != shape for a in per_frame) or any(
            np.shape(a) != shape[:1] for a in per_agent):
        raise ValueError(f"pair loops need (N, T) states and (N,) sizes of one agent set, got "
                         f"{[np.shape(a) for a in per_frame]} and {[np.shape(a) for a in per_agent]}")


def _checked_pairs(i, j, n_agents: int) -> tuple[np.ndarray, np.ndarray]:
    """i, j as int64 vectors of agent rows in range: the loops do not bounds-check (an index
    out of range would read stray memory instead of raising as numpy does)."""
    i, j = _i64(i, j)
    if i.shape != j.shape:
        raise ValueError(f"pair index arrays differ in length: {i.size} and {j.size}")
    if i.size and (min(i.min(), j.min()) < 0 or max(i.max(), j.max()) >= n_agents):
        raise IndexError(f"pair indices outside 0..{n_agents - 1}")
    return i, j


def _f64(*arrays) -> list[np.ndarray]:
    return [np.ascontiguousarray(a, dtype=np.float64) for a in arrays]


def _i64(*arrays) -> list[np.ndarray]:
    return [np.ascontiguousarray(a, dtype=np.int64).reshape(-1) for a in arrays]


def warm_up() -> None:
    """Compile (or load from the disk cache) the loops now, so that no request pays for it."""
    x = np.array([[0.0, 1.0], [3.0, 2.0]])
    valid, size, i, j = np.ones(x.shape, bool), np.array([4.5, 4.5]), np.array([0]), np.array([1])
    pair_frame_ttc(x, x, x, x, x, valid, size, size, i, j, 1, 4.0, 1.0)
    pair_pet(x, x, x, valid, size, size, i, j, 0.1)
    least_ttc(x[0], x[0], x[0], x[0], x[0], x[0], size, size, size, i, j, 4.0)
