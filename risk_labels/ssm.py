"""Surrogate safety measures (baselines): box-aware 2D TTC, THW, DRAC and predicted PET.

Every agent is an oriented box (risk_labels/geometry.py) that keeps its current velocity
(vx, vy) and heading. Agents only interact within the same `states.group` (frame). Per-agent
functions return (N,) float64; `*_pairwise` return (N, N) with the no-interaction value (inf,
or 0 for DRAC) on the diagonal and across groups. `*_reference` are plain loops over pairs,
the oracles of the tests.

Definitions (exact, no time stepping):

- TTC_ij: first t in [0, ttc_horizon_s] at which the boxes touch; 0 if they overlap now, inf if
  never. Symmetric. `ttc` = min over others.
- THW_i: in the ego's frame (u along its heading, w to its left), the corridor is the strip
  |w| <= width_i / 2 + thw_half_width. For another box j meeting the strip, u_j = the least u of
  the part of box j inside the strip (its "rear bumper" as seen in the corridor). j is a leader
  when u_j > 0 (ahead of the ego's centre); its gap is max(u_j - length_i / 2, 0) (measured from
  the ego's front bumper; a box already reaching past the front bumper has gap 0).
  THW_i = gap of the nearest leader / |v_i|; inf with no leader or when |v_i| < stopped_speed.
  `thw_pairwise[i, j]` is gap_ij / |v_i| for leaders j of ego i (not symmetric).
- DRAC_ij (2D, after Jiao's two-dimensional SSMs) = |dv|^2 / (2 DTC) for a pair on a collision
  course, else 0. dv = v_i - v_j; DTC = the distance the boxes travel relative to each other, along
  dv, until they first touch (= |dv| * first contact time under constant velocities, no horizon),
  which is the least over both directions of the corner-to-edge distances along dv (the contact
  of two translating convex polygons is always a vertex of one on an edge of the other).
  Boxes that already overlap (DTC = 0): inf if their centres are closing, else 0 (the standard
  leaves overlap undefined; Jiao's code flags it -1). Symmetric. `drac` = max over others.
- PET_ij (predicted): each box swept along its velocity over [0, pet_horizon_s] covers a convex
  region; the conflict area is the intersection of the two regions. Box i occupies it during
  [in_i, out_i] = the times in the horizon at which box i meets box j's swept region (box i is
  always inside its own). PET = max(in_j - out_i, in_i - out_j, 0): the time between the first
  agent leaving the conflict area and the second entering it; 0 when they would occupy it at
  the same time (a collision course); inf when the swept regions do not meet. Symmetric.
  `pet_predicted` = min over others.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator

import numpy as np

from risk_labels.config import SSMConfig
from risk_labels.geometry import (
    _contact_interval_cs,
    _overlap_cs,
    box_corners_loop,
    same_group_pairs,
    swept_contact_interval,
)
from risk_labels.types import AgentStates

# ------------------------------------------------------------------------------------------
# Shared plumbing
# ------------------------------------------------------------------------------------------


class _Boxes:
    """Per-agent arrays the pair kernels index into (cos/sin and half extents computed once)."""

    def __init__(self, states: AgentStates) -> None:
        f = np.float64
        self.x = np.asarray(states.x, dtype=f)
        self.y = np.asarray(states.y, dtype=f)
        self.vx = np.asarray(states.vx, dtype=f)
        self.vy = np.asarray(states.vy, dtype=f)
        self.psi = np.asarray(states.psi, dtype=f)
        self.c = np.cos(self.psi)
        self.s = np.sin(self.psi)
        self.hl = 0.5 * np.asarray(states.length, dtype=f)
        self.hw = 0.5 * np.asarray(states.width, dtype=f)
        self.radius = np.hypot(self.hl, self.hw)
        self.speed = np.hypot(self.vx, self.vy)


def _chunks(states: AgentStates, chunk: int) -> Iterator[tuple[np.ndarray, np.ndarray]]:
    i, j = same_group_pairs(states.group)
    step = max(int(chunk), 1)
    for k in range(0, i.shape[0], step):
        yield i[k:k + step], j[k:k + step]


def _pairwise(states: AgentStates, cfg: SSMConfig, kernel: Callable, fill: float, symmetric: bool):
    """(N, N) matrix of a pair kernel; `symmetric=False` evaluates both orders."""
    b = _Boxes(states)
    out = np.full((states.n, states.n), fill, dtype=np.float64)
    for i, j in _chunks(states, cfg.chunk_pairs):
        if symmetric:
            v = kernel(b, i, j, cfg)
            out[i, j] = v
            out[j, i] = v
        else:
            out[i, j] = kernel(b, i, j, cfg)
            out[j, i] = kernel(b, j, i, cfg)
    return out


def _aggregate(states: AgentStates, cfg: SSMConfig, kernel: Callable, fill: float, ufunc: np.ufunc,
               symmetric: bool) -> np.ndarray:
    """Per-agent reduction (`ufunc` = np.minimum or np.maximum) of a pair kernel over the group."""
    b = _Boxes(states)
    out = np.full(states.n, fill, dtype=np.float64)
    for i, j in _chunks(states, cfg.chunk_pairs):
        if symmetric:
            v = kernel(b, i, j, cfg)
            ufunc.at(out, i, v)
            ufunc.at(out, j, v)
        else:
            ufunc.at(out, i, kernel(b, i, j, cfg))
            ufunc.at(out, j, kernel(b, j, i, cfg))
    return out


# ------------------------------------------------------------------------------------------
# Pair kernels (vectorised over index arrays i, j)
# ------------------------------------------------------------------------------------------


def _ttc_kernel(b: _Boxes, i: np.ndarray, j: np.ndarray, cfg: SSMConfig) -> np.ndarray:
    out = np.full(i.shape[0], np.inf)
    dx, dy = b.x[j] - b.x[i], b.y[j] - b.y[i]
    wx, wy = b.vx[j] - b.vx[i], b.vy[j] - b.vy[i]
    # exact cull: boxes lie within their circumscribed circles, which close at most |w| per second
    reach = np.hypot(dx, dy) - b.radius[i] - b.radius[j] <= np.hypot(wx, wy) * cfg.ttc_horizon_s
    k = np.flatnonzero(reach)
    ik, jk = i[k], j[k]
    enter, leave = _contact_interval_cs(dx[k], dy[k], wx[k], wy[k], b.c[ik], b.s[ik], b.hl[ik], b.hw[ik],
                                        b.c[jk], b.s[jk], b.hl[jk], b.hw[jk])
    first = np.maximum(enter, 0.0)
    out[k] = np.where((first <= leave) & (first <= cfg.ttc_horizon_s), first, np.inf)
    return out


def _thw_kernel(b: _Boxes, ego: np.ndarray, other: np.ndarray, cfg: SSMConfig) -> np.ndarray:
    """gap / speed of `other` as a leader of `ego` (inf when it is not one)."""
    c, s = b.c[ego], b.s[ego]
    dx, dy = b.x[other] - b.x[ego], b.y[other] - b.y[ego]
    co, so, hl, hw = b.c[other], b.s[other], b.hl[other], b.hw[other]
    half = b.hw[ego] + cfg.thw_half_width
    # corners of `other` in the ego frame, counter-clockwise (same order as geometry.box_corners)
    us, ws = [], []
    for a, bb in ((1.0, 1.0), (-1.0, 1.0), (-1.0, -1.0), (1.0, -1.0)):
        px = dx + a * hl * co - bb * hw * so
        py = dy + a * hl * so + bb * hw * co
        us.append(px * c + py * s)
        ws.append(-px * s + py * c)
    u_min = np.full(ego.shape[0], np.inf)
    for k in range(4):
        u0, w0, u1, w1 = us[k], ws[k], us[(k + 1) % 4], ws[(k + 1) % 4]
        u_min = np.where(np.abs(w0) <= half, np.minimum(u_min, u0), u_min)  # corner inside the strip
        for line in (half, -half):  # edge crossing a side line of the strip
            crosses = ((w0 - line) * (w1 - line) <= 0.0) & (w0 != w1)
            with np.errstate(divide="ignore", invalid="ignore"):
                u_cross = u0 + (line - w0) / (w1 - w0) * (u1 - u0)
            u_min = np.where(crosses, np.minimum(u_min, u_cross), u_min)
    speed = b.speed[ego]
    leader = (u_min > 0.0) & np.isfinite(u_min) & (speed >= cfg.stopped_speed)
    gap = np.maximum(u_min - b.hl[ego], 0.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(leader, gap / speed, np.inf)


def _drac_kernel(b: _Boxes, i: np.ndarray, j: np.ndarray, cfg: SSMConfig) -> np.ndarray:
    dx, dy = b.x[j] - b.x[i], b.y[j] - b.y[i]
    wx, wy = b.vx[j] - b.vx[i], b.vy[j] - b.vy[i]  # j relative to i (= -dv)
    enter, leave = _contact_interval_cs(dx, dy, wx, wy, b.c[i], b.s[i], b.hl[i], b.hw[i],
                                        b.c[j], b.s[j], b.hl[j], b.hw[j])
    speed2 = wx * wx + wy * wy
    course = (enter > 0.0) & (enter <= leave) & np.isfinite(enter)  # first contact ahead
    overlap = _overlap_cs(dx, dy, b.c[i], b.s[i], b.hl[i], b.hw[i], b.c[j], b.s[j], b.hl[j], b.hw[j])
    with np.errstate(divide="ignore", invalid="ignore"):
        dtc = enter * np.sqrt(speed2)
        value = np.where(course & ~overlap, speed2 / (2.0 * dtc), 0.0)
    closing = -(dx * wx + dy * wy) > 0.0  # centres approaching
    return np.where(overlap, np.where(closing, np.inf, 0.0), value)


def _pet_kernel(b: _Boxes, i: np.ndarray, j: np.ndarray, cfg: SSMConfig) -> np.ndarray:
    out = np.full(i.shape[0], np.inf)
    h = cfg.pet_horizon_s
    gap = np.hypot(b.x[j] - b.x[i], b.y[j] - b.y[i]) - b.radius[i] - b.radius[j]
    k = np.flatnonzero(gap <= (b.speed[i] + b.speed[j]) * h)  # exact cull: swept discs cannot meet
    ik, jk = i[k], j[k]

    def occupancy(p, q):
        return swept_contact_interval(b.x[p], b.y[p], b.psi[p], 2 * b.hl[p], 2 * b.hw[p], b.vx[p], b.vy[p],
                                      b.x[q], b.y[q], b.psi[q], 2 * b.hl[q], 2 * b.hw[q], b.vx[q], b.vy[q], h)

    in_i, out_i = occupancy(ik, jk)
    in_j, out_j = occupancy(jk, ik)
    meet = (in_i <= out_i) & (in_j <= out_j)
    pet = np.maximum(np.maximum(in_j - out_i, in_i - out_j), 0.0)
    out[k] = np.where(meet, pet, np.inf)
    return out


# ------------------------------------------------------------------------------------------
# Public API
# ------------------------------------------------------------------------------------------


def ttc_pairwise(states: AgentStates, cfg: SSMConfig) -> np.ndarray:
    """(N, N) box TTC in seconds (inf when none within the horizon, on the diagonal and across groups)."""
    return _pairwise(states, cfg, _ttc_kernel, np.inf, symmetric=True)


def ttc(states: AgentStates, cfg: SSMConfig) -> np.ndarray:
    """(N,) least box TTC over the other agents of the same group, s; inf if none."""
    return _aggregate(states, cfg, _ttc_kernel, np.inf, np.minimum, symmetric=True)


def thw_pairwise(states: AgentStates, cfg: SSMConfig) -> np.ndarray:
    """(N, N) headway of ego i (row) behind leader j (column), s; inf where j is not i's leader."""
    return _pairwise(states, cfg, _thw_kernel, np.inf, symmetric=False)


def thw(states: AgentStates, cfg: SSMConfig) -> np.ndarray:
    """(N,) time headway to the nearest leader in the ego's corridor, s; inf if none or stopped."""
    return _aggregate(states, cfg, _thw_kernel, np.inf, np.minimum, symmetric=False)


def drac_pairwise(states: AgentStates, cfg: SSMConfig) -> np.ndarray:
    """(N, N) 2D DRAC, m/s^2 (0 off a collision course, on the diagonal and across groups)."""
    return _pairwise(states, cfg, _drac_kernel, 0.0, symmetric=True)


def drac(states: AgentStates, cfg: SSMConfig) -> np.ndarray:
    """(N,) greatest 2D DRAC over the other agents of the group, m/s^2; 0 if none is on a collision course."""
    return _aggregate(states, cfg, _drac_kernel, 0.0, np.maximum, symmetric=True)


def pet_predicted_pairwise(states: AgentStates, cfg: SSMConfig) -> np.ndarray:
    """(N, N) predicted post-encroachment time under constant velocity, s (inf when paths do not cross)."""
    return _pairwise(states, cfg, _pet_kernel, np.inf, symmetric=True)


def pet_predicted(states: AgentStates, cfg: SSMConfig) -> np.ndarray:
    """(N,) least predicted PET over the other agents of the same group, s; inf if none."""
    return _aggregate(states, cfg, _pet_kernel, np.inf, np.minimum, symmetric=True)


# ------------------------------------------------------------------------------------------
# Reference loops (oracles): corners and polygons, one pair at a time
# ------------------------------------------------------------------------------------------


def _corners_of(states: AgentStates, k: int):
    return box_corners_loop(float(states.x[k]), float(states.y[k]), float(states.psi[k]),
                            float(states.length[k]), float(states.width[k]))


def _edge_normals(poly) -> list[tuple[float, float]]:
    out = []
    for k in range(len(poly)):
        a, b = poly[k], poly[(k + 1) % len(poly)]
        out.append((-(b[1] - a[1]), b[0] - a[0]))
    return out


def _moving_contact_loop(static, moving, w, axes) -> tuple[float, float]:
    """Time interval during which polygon `moving` (velocity w) meets polygon `static`."""
    enter, leave = -math.inf, math.inf
    for nx, ny in axes:
        ps = [p[0] * nx + p[1] * ny for p in static]
        pm = [p[0] * nx + p[1] * ny for p in moving]
        speed = w[0] * nx + w[1] * ny
        lo, hi = min(ps) - max(pm), max(ps) - min(pm)  # need lo <= t * speed <= hi
        if speed == 0.0:
            if not lo <= 0.0 <= hi:
                return math.inf, -math.inf
            continue
        t1, t2 = lo / speed, hi / speed
        enter, leave = max(enter, min(t1, t2)), min(leave, max(t1, t2))
    return enter, leave


def _convex_hull_loop(points):
    pts = sorted(set(points))
    if len(pts) <= 2:
        return pts

    def cross(o, a, b):
        return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])

    lower, upper = [], []
    for p in pts:
        while len(lower) >= 2 and cross(lower[-2], lower[-1], p) <= 0:
            lower.pop()
        lower.append(p)
    for p in reversed(pts):
        while len(upper) >= 2 and cross(upper[-2], upper[-1], p) <= 0:
            upper.pop()
        upper.append(p)
    return lower[:-1] + upper[:-1]


def _others(states: AgentStates, i: int):
    return [j for j in range(states.n) if j != i and states.group[j] == states.group[i]]


def ttc_reference(states: AgentStates, cfg: SSMConfig) -> np.ndarray:
    """Loop oracle of `ttc`: separating-axis contact interval of the corner polygons, pair by pair."""
    out = np.full(states.n, np.inf)
    for i in range(states.n):
        for j in _others(states, i):
            a, b = _corners_of(states, i), _corners_of(states, j)
            w = (float(states.vx[j] - states.vx[i]), float(states.vy[j] - states.vy[i]))
            enter, leave = _moving_contact_loop(a, b, w, _edge_normals(a) + _edge_normals(b))
            first = max(enter, 0.0)
            if first <= leave and first <= cfg.ttc_horizon_s:
                out[i] = min(out[i], first)
    return out


def _clip_halfplane(poly, keep):
    """Sutherland-Hodgman clip of a polygon by the half-plane {p : keep(p) >= 0} (keep affine)."""
    out = []
    for k in range(len(poly)):
        p, q = poly[k], poly[(k + 1) % len(poly)]
        fp, fq = keep(p), keep(q)
        if fp >= 0:
            out.append(p)
        if (fp >= 0) != (fq >= 0):
            t = fp / (fp - fq)
            out.append((p[0] + t * (q[0] - p[0]), p[1] + t * (q[1] - p[1])))
    return out


def thw_reference(states: AgentStates, cfg: SSMConfig) -> np.ndarray:
    """Loop oracle of `thw`: clip each other box to the ego's corridor, take its nearest point ahead."""
    out = np.full(states.n, np.inf)
    for i in range(states.n):
        speed = math.hypot(states.vx[i], states.vy[i])
        if speed < cfg.stopped_speed:
            continue
        c, s = math.cos(states.psi[i]), math.sin(states.psi[i])
        half = states.width[i] / 2 + cfg.thw_half_width
        for j in _others(states, i):
            local = [((px - states.x[i]) * c + (py - states.y[i]) * s,
                      -(px - states.x[i]) * s + (py - states.y[i]) * c) for px, py in _corners_of(states, j)]
            clipped = _clip_halfplane(local, lambda p, h=half: h - p[1])
            clipped = _clip_halfplane(clipped, lambda p, h=half: p[1] + h) if clipped else []
            if not clipped:
                continue
            u = min(p[0] for p in clipped)
            if u > 0:
                out[i] = min(out[i], max(u - states.length[i] / 2, 0.0) / speed)
    return out


def _ray_hit_loop(p, r, a, b) -> float:
    """Least s >= 0 with p + s r on segment ab (inf if none; parallel rays never count)."""
    ex, ey = b[0] - a[0], b[1] - a[1]
    den = r[0] * ey - r[1] * ex
    if den == 0.0:
        return math.inf
    qx, qy = a[0] - p[0], a[1] - p[1]
    s = (qx * ey - qy * ex) / den
    u = (qx * r[1] - qy * r[0]) / den
    return s if s >= 0.0 and 0.0 <= u <= 1.0 else math.inf


def _dtc_loop(pa, pb, r) -> float:
    """Distance to collision along r (velocity of polygon a relative to b): each corner of a cast
    along r onto b's edges, and each corner of b cast along -r onto a's edges; the least travel."""
    speed = math.hypot(r[0], r[1])
    best = math.inf
    for corners, edges, d in ((pa, pb, r), (pb, pa, (-r[0], -r[1]))):
        for p in corners:
            for k in range(len(edges)):
                best = min(best, _ray_hit_loop(p, d, edges[k], edges[(k + 1) % len(edges)]) * speed)
    return best


def drac_reference(states: AgentStates, cfg: SSMConfig) -> np.ndarray:
    """Loop oracle of `drac`: DTC by casting every corner along the relative velocity onto the
    other box's edges (Jiao's construction), overlap by separating axes."""
    from risk_labels.geometry import convex_polygons_overlap_loop

    out = np.zeros(states.n)
    for i in range(states.n):
        for j in _others(states, i):
            a, b = _corners_of(states, i), _corners_of(states, j)
            r = (float(states.vx[i] - states.vx[j]), float(states.vy[i] - states.vy[j]))
            if convex_polygons_overlap_loop(a, b):
                closing = (states.x[j] - states.x[i]) * r[0] + (states.y[j] - states.y[i]) * r[1]
                value = math.inf if closing > 0 else 0.0
            else:
                dtc = _dtc_loop(a, b, r)
                value = (r[0] ** 2 + r[1] ** 2) / (2.0 * dtc) if math.isfinite(dtc) else 0.0
            out[i] = max(out[i], value)
    return out


def pet_reference(states: AgentStates, cfg: SSMConfig) -> np.ndarray:
    """Loop oracle of `pet_predicted`: explicit swept hulls, occupancy intervals by separating axes."""
    h = cfg.pet_horizon_s
    out = np.full(states.n, np.inf)

    def occupancy(p, q):
        box_p = _corners_of(states, p)
        box_q = _corners_of(states, q)
        vq = (float(states.vx[q]), float(states.vy[q]))
        hull = _convex_hull_loop(box_q + [(x + h * vq[0], y + h * vq[1]) for x, y in box_q])
        vp = (float(states.vx[p]), float(states.vy[p]))
        enter, leave = _moving_contact_loop(hull, box_p, vp, _edge_normals(hull) + _edge_normals(box_p))
        return max(enter, 0.0), min(leave, h)

    for i in range(states.n):
        for j in _others(states, i):
            in_i, out_i = occupancy(i, j)
            in_j, out_j = occupancy(j, i)
            if in_i <= out_i and in_j <= out_j:
                out[i] = min(out[i], max(in_j - out_i, in_i - out_j, 0.0))
    return out
