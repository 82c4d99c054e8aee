"""Oriented-box geometry shared by the surrogate safety measures and PODAR.

Every agent is a rectangle centred at (x, y) with heading psi, extent `length` along the heading
and `width` across it. All functions broadcast over any leading shape, so one call handles all
pairs of a batch of frames. The exact results rest on two facts about convex polygons:

- separating axes: two rectangles are disjoint iff their projections onto one of the four edge
  normals are disjoint, which also turns "when do two translating boxes touch" into the
  intersection of one time interval per axis (exact first contact, no time stepping);
- the distance between two disjoint convex polygons is attained at a vertex of one of them, so
  it is the least of the eight corner-to-other-box distances (each a clamp in the box's frame).

Their scalar loop oracles (`*_loop`) live in risk_labels/reference.py.
"""

from __future__ import annotations

import numpy as np

# Corner order: front-left, rear-left, rear-right, front-right (counter-clockwise),
# as signs of (half length, half width).
_CORNER_SIGNS = np.array([[1.0, 1.0], [-1.0, 1.0], [-1.0, -1.0], [1.0, -1.0]])


def box_corners(x, y, psi, length, width) -> np.ndarray:
    """Corners (..., 4, 2) of oriented boxes, counter-clockwise from the front-left one."""
    x, y, psi, length, width = np.broadcast_arrays(*(np.asarray(a, dtype=np.float64) for a in
                                                     (x, y, psi, length, width)))
    c, s = np.cos(psi)[..., None], np.sin(psi)[..., None]
    a = 0.5 * length[..., None] * _CORNER_SIGNS[:, 0]
    b = 0.5 * width[..., None] * _CORNER_SIGNS[:, 1]
    return np.stack([x[..., None] + a * c - b * s, y[..., None] + a * s + b * c], axis=-1)


# ------------------------------------------------------------------------------------------
# Kernels on precomputed cos/sin and half extents (the fast paths call these directly).
# ------------------------------------------------------------------------------------------


def _overlap_cs(dx, dy, c1, s1, hl1, hw1, c2, s2, hl2, hw2):
    """Closed boxes intersect (touching counts); (dx, dy) = centre 2 - centre 1."""
    cd = np.abs(c1 * c2 + s1 * s2)  # |u1 . u2| = |v1 . v2|
    sd = np.abs(s2 * c1 - c2 * s1)  # |u1 . v2| = |v1 . u2|
    sep_u1 = np.abs(dx * c1 + dy * s1) > hl1 + hl2 * cd + hw2 * sd
    sep_v1 = np.abs(-dx * s1 + dy * c1) > hw1 + hl2 * sd + hw2 * cd
    sep_u2 = np.abs(dx * c2 + dy * s2) > hl2 + hl1 * cd + hw1 * sd
    sep_v2 = np.abs(-dx * s2 + dy * c2) > hw2 + hl1 * sd + hw1 * cd
    return ~(sep_u1 | sep_v1 | sep_u2 | sep_v2)


def _corner_offsets(c, s, hl, hw):
    """Offsets (4, ...) of the corners from the centre, x and y parts."""
    ox = np.stack([hl * c - hw * s, -hl * c - hw * s, -hl * c + hw * s, hl * c + hw * s])
    oy = np.stack([hl * s + hw * c, -hl * s + hw * c, -hl * s - hw * c, hl * s - hw * c])
    return ox, oy


def _points_to_box(px, py, c, s, hl, hw):
    """Distance from points (relative to the box centre) to the box, and their clamped local coordinates."""
    u = px * c + py * s
    v = -px * s + py * c
    du = np.maximum(np.abs(u) - hl, 0.0)
    dv = np.maximum(np.abs(v) - hw, 0.0)
    return np.hypot(du, dv), np.clip(u, -hl, hl), np.clip(v, -hw, hw)


def _points_to_box_sq(px, py, c, s, hl, hw):
    """Squared distance from points (relative to the box centre) to the box."""
    du = np.maximum(np.abs(px * c + py * s) - hl, 0.0)
    dv = np.maximum(np.abs(py * c - px * s) - hw, 0.0)
    return du * du + dv * dv


def _distance_cs(dx, dy, c1, s1, hl1, hw1, c2, s2, hl2, hw2):
    """Box-box distance (0 when the closed boxes intersect); (dx, dy) = centre 2 - centre 1."""
    ox1, oy1 = _corner_offsets(c1, s1, hl1, hw1)
    ox2, oy2 = _corner_offsets(c2, s2, hl2, hw2)
    d12 = _points_to_box_sq(ox1 - dx, oy1 - dy, c2, s2, hl2, hw2).min(axis=0)  # corners of 1 vs box 2
    d21 = _points_to_box_sq(ox2 + dx, oy2 + dy, c1, s1, hl1, hw1).min(axis=0)  # corners of 2 vs box 1
    d = np.sqrt(np.minimum(d12, d21))
    return np.where(_overlap_cs(dx, dy, c1, s1, hl1, hw1, c2, s2, hl2, hw2), 0.0, d)


def _closest_cs(dx, dy, c1, s1, hl1, hw1, c2, s2, hl2, hw2):
    """Distance and the unit vector (nx, ny) of the shortest segment from box 1 to box 2.

    For disjoint convex sets the shortest connecting vector is unique even when the closest
    points are not (parallel edges), so the direction is well defined; NaN when they intersect.
    """
    ox1, oy1 = _corner_offsets(c1, s1, hl1, hw1)
    ox2, oy2 = _corner_offsets(c2, s2, hl2, hw2)
    # corners of box 1 (relative to centre 2) against box 2: vector = closest point on 2 - corner
    d12, u12, v12 = _points_to_box(ox1 - dx, oy1 - dy, c2, s2, hl2, hw2)
    q12x, q12y = u12 * c2 - v12 * s2, u12 * s2 + v12 * c2
    g12x, g12y = q12x - (ox1 - dx), q12y - (oy1 - dy)
    # corners of box 2 (relative to centre 1) against box 1: vector = corner - closest point on 1
    d21, u21, v21 = _points_to_box(ox2 + dx, oy2 + dy, c1, s1, hl1, hw1)
    q21x, q21y = u21 * c1 - v21 * s1, u21 * s1 + v21 * c1
    g21x, g21y = (ox2 + dx) - q21x, (oy2 + dy) - q21y
    dist = np.concatenate([d12, d21])
    gx = np.concatenate([g12x, g21x])
    gy = np.concatenate([g12y, g21y])
    k = np.argmin(dist, axis=0)[None]
    d = np.take_along_axis(dist, k, 0)[0]
    gx = np.take_along_axis(gx, k, 0)[0]
    gy = np.take_along_axis(gy, k, 0)[0]
    overlap = _overlap_cs(dx, dy, c1, s1, hl1, hw1, c2, s2, hl2, hw2) | (d <= 0.0)
    with np.errstate(invalid="ignore", divide="ignore"):
        nx = np.where(overlap, np.nan, gx / d)
        ny = np.where(overlap, np.nan, gy / d)
    return np.where(overlap, 0.0, d), nx, ny


def _contact_interval_cs(dx, dy, wx, wy, c1, s1, hl1, hw1, c2, s2, hl2, hw2):
    """Times (t_enter, t_exit) over all real t at which box 2 moving at (wx, wy) relative to box 1 meets it.

    Per edge normal a: the projections meet while |(dc + t w) . a| <= r1(a) + r2(a); the boxes meet
    exactly while that holds on all four axes. Empty when t_enter > t_exit.
    """
    cd = np.abs(c1 * c2 + s1 * s2)
    sd = np.abs(s2 * c1 - c2 * s1)
    axes = (
        (c1, s1, hl1 + hl2 * cd + hw2 * sd),
        (-s1, c1, hw1 + hl2 * sd + hw2 * cd),
        (c2, s2, hl2 + hl1 * cd + hw1 * sd),
        (-s2, c2, hw2 + hl1 * sd + hw1 * cd),
    )
    return _intersect_axis_intervals(
        [(dx * ax + dy * ay, wx * ax + wy * ay, -r, r) for ax, ay, r in axes]
    )


def _intersect_axis_intervals(axes):
    """Intersect, over axes, the time sets {t : lo <= p + t s <= hi}; each axis a tuple (p, s, lo, hi)."""
    enter = -np.inf
    leave = np.inf
    with np.errstate(divide="ignore", invalid="ignore"):
        for p, s, lo, hi in axes:
            t1 = (lo - p) / s
            t2 = (hi - p) / s
            moving = s != 0.0
            if np.all(moving):  # the usual case: no axis at rest, the where()s below would pick t1, t2
                a_in, a_out = np.minimum(t1, t2), np.maximum(t1, t2)
            else:
                inside = (p >= lo) & (p <= hi)
                a_in = np.where(moving, np.minimum(t1, t2), np.where(inside, -np.inf, np.inf))
                a_out = np.where(moving, np.maximum(t1, t2), np.where(inside, np.inf, -np.inf))
            enter = np.maximum(enter, a_in)
            leave = np.minimum(leave, a_out)
    return enter, leave


def _broadcast(*args) -> list[np.ndarray]:
    """All arguments as float64 arrays of one common shape (scalars mix freely with arrays)."""
    return np.broadcast_arrays(*(np.asarray(a, dtype=np.float64) for a in args))


# ------------------------------------------------------------------------------------------
# Public vectorised functions
# ------------------------------------------------------------------------------------------


def _pair_terms(x1, y1, psi1, length1, width1, x2, y2, psi2, length2, width2) -> tuple:
    """Broadcast a pair of boxes into the kernels' form: offset of 2 from 1, then (cos, sin,
    half length, half width) of box 1 and of box 2."""
    x1, y1, psi1, length1, width1, x2, y2, psi2, length2, width2 = _broadcast(
        x1, y1, psi1, length1, width1, x2, y2, psi2, length2, width2)
    return (x2 - x1, y2 - y1, np.cos(psi1), np.sin(psi1), 0.5 * length1, 0.5 * width1,
            np.cos(psi2), np.sin(psi2), 0.5 * length2, 0.5 * width2)


def box_overlap(x1, y1, psi1, length1, width1, x2, y2, psi2, length2, width2) -> np.ndarray:
    """Whether two oriented boxes intersect (closed sets: touching counts), broadcast over pairs."""
    return _overlap_cs(*_pair_terms(x1, y1, psi1, length1, width1, x2, y2, psi2, length2, width2))


def box_box_distance(x1, y1, psi1, length1, width1, x2, y2, psi2, length2, width2) -> np.ndarray:
    """Exact Euclidean distance between two oriented boxes (0 when they overlap), broadcast over pairs."""
    return _distance_cs(*_pair_terms(x1, y1, psi1, length1, width1, x2, y2, psi2, length2, width2))


def box_box_closest(x1, y1, psi1, length1, width1, x2, y2, psi2, length2, width2):
    """(distance, nx, ny): the box distance and the unit direction of the shortest segment from 1 to 2.

    The direction is NaN where the boxes overlap (distance 0).
    """
    return _closest_cs(*_pair_terms(x1, y1, psi1, length1, width1, x2, y2, psi2, length2, width2))


def ttc_boxes(x1, y1, psi1, length1, width1, vx1, vy1, x2, y2, psi2, length2, width2, vx2, vy2,
              horizon: float = np.inf) -> np.ndarray:
    """First time two boxes moving at constant velocity (constant heading) touch.

    0 if they already overlap, inf if they never touch within `horizon` seconds. Exact: the
    intersection of the per-axis contact intervals (see module docstring).
    """
    x1, y1, psi1, length1, width1, vx1, vy1, x2, y2, psi2, length2, width2, vx2, vy2 = _broadcast(
        x1, y1, psi1, length1, width1, vx1, vy1, x2, y2, psi2, length2, width2, vx2, vy2)
    hl1, hw1, hl2, hw2 = 0.5 * length1, 0.5 * width1, 0.5 * length2, 0.5 * width2
    enter, leave = _contact_interval_cs(
        x2 - x1, y2 - y1, vx2 - vx1, vy2 - vy1,
        np.cos(psi1), np.sin(psi1), hl1, hw1, np.cos(psi2), np.sin(psi2), hl2, hw2)
    first = np.maximum(enter, 0.0)
    hit = (first <= leave) & (first <= horizon)
    return np.where(hit, first, np.inf)


def swept_contact_interval(x1, y1, psi1, length1, width1, vx1, vy1, x2, y2, psi2, length2, width2,
                           vx2, vy2, horizon: float):
    """Times t in [0, horizon] at which box 1 (moving) meets the region box 2 sweeps over [0, horizon].

    The swept region is the hexagon hull of box 2 at t=0 and at t=horizon (a Minkowski sum of
    the box and a segment), so its edge normals are box 2's two axes plus the normal of its
    velocity; with box 1's axes they are a complete set of separating axes. Returns
    (t_in, t_out), empty (t_in > t_out) when box 1 never reaches that region within the horizon.
    """
    x1, y1, psi1, length1, width1, vx1, vy1, x2, y2, psi2, length2, width2, vx2, vy2 = _broadcast(
        x1, y1, psi1, length1, width1, vx1, vy1, x2, y2, psi2, length2, width2, vx2, vy2)
    hl1, hw1, hl2, hw2 = 0.5 * length1, 0.5 * width1, 0.5 * length2, 0.5 * width2
    c1, s1, c2, s2 = np.cos(psi1), np.sin(psi1), np.cos(psi2), np.sin(psi2)
    dx, dy = x1 - x2, y1 - y2  # box 1 relative to box 2's start
    axes = []
    for ax, ay in ((c1, s1), (-s1, c1), (c2, s2), (-s2, c2), (-vy2, vx2)):
        r1 = hl1 * np.abs(ax * c1 + ay * s1) + hw1 * np.abs(-ax * s1 + ay * c1)
        r2 = hl2 * np.abs(ax * c2 + ay * s2) + hw2 * np.abs(-ax * s2 + ay * c2)
        end = horizon * (vx2 * ax + vy2 * ay)  # projection of box 2's travel
        lo = np.minimum(end, 0.0) - r2 - r1
        hi = np.maximum(end, 0.0) + r2 + r1
        axes.append((dx * ax + dy * ay, vx1 * ax + vy1 * ay, lo, hi))
    enter, leave = _intersect_axis_intervals(axes)
    return np.maximum(enter, 0.0), np.minimum(leave, horizon)


def same_group_pairs(group: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """All unordered pairs (i, j), i != j, of agents in the same group (frame), as two index arrays.

    Pairs come grouped by group id (ascending), then by position within the group, so chunks of
    consecutive pairs cover whole groups; used by every pairwise kernel instead of an (N, N) grid.
    """
    group = np.asarray(group)
    n = group.shape[0]
    if n < 2:
        empty = np.zeros(0, dtype=np.int64)
        return empty, empty
    order = np.argsort(group, kind="stable")
    g = group[order]
    starts = np.flatnonzero(np.r_[True, g[1:] != g[:-1]])
    ends = np.r_[starts[1:], n]
    end_of = np.repeat(ends, ends - starts)
    count = end_of - np.arange(n) - 1
    total = int(count.sum())
    first = np.repeat(np.arange(n), count)
    offset = np.arange(total) - np.repeat(np.cumsum(count) - count, count)
    return order[first].astype(np.int64), order[first + 1 + offset].astype(np.int64)
