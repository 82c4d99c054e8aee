"""Loop oracles: slow, obviously-correct versions of every vectorised risk kernel.

Used by the tests and the benchmarks only; production code never imports this module. Each
oracle walks one ego, one other agent (and one step) at a time in plain Python over corner
lists, so it shares no vectorised code path with the kernel it checks:

- geometry: `box_corners_loop`, `point_segment_distance_loop`, `convex_polygons_overlap_loop`,
  `convex_polygon_distance_loop` (separating axes and vertex-edge distances on corner lists);
- surrogate safety measures (risk_labels/ssm.py): `ttc_reference` (separating-axis contact
  interval), `thw_reference` (corridor clipping), `drac_reference` (DTC by casting corners along
  the relative velocity, Jiao's construction; `dtc_loop` is that distance), `pet_reference`
  (explicit swept hulls);
- `podar_reference` (risk_labels/podar.py): the official recurrence and branch test, scalar by
  scalar;
- `integrated_risk_reference` (risk_labels/integrated.py): per ego and obstacle on the same
  lattice, straight from the formulas.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from risk_labels.config import PodarConfig, RiskLabelConfig, SSMConfig
from risk_labels.cost import box_frame_distance, diffusion_weight, masses_of, obstacle_cost
from risk_labels.drf import bumper_position, drf_value, ego_frame, field_reach, path_coordinates
from risk_labels.integrated import (
    _check_finite,
    _curvature,
    lattice_nodes_x,
    lattice_nodes_y,
    lattice_ranges,
    support_margin,
)
from risk_labels.podar import (
    BUMPER_NORM_EPS,
    NEGATIVE_BRANCH_OFFSET,
    NEGATIVE_BRANCH_SCALE,
    _optional,
    _per_type,
    num_steps,
)
from risk_labels.types import AgentStates

# ------------------------------------------------------------------------------------------
# Geometry
# ------------------------------------------------------------------------------------------

Point = tuple[float, float]


def box_corners_loop(x: float, y: float, psi: float, length: float, width: float) -> list[Point]:
    """Corners of one box, same order as `box_corners`."""
    c, s = math.cos(psi), math.sin(psi)
    out = []
    for a, b in ((1, 1), (-1, 1), (-1, -1), (1, -1)):
        u, v = a * length / 2, b * width / 2
        out.append((x + u * c - v * s, y + u * s + v * c))
    return out


def point_segment_distance_loop(p: Point, a: Point, b: Point) -> float:
    """Distance from point p to segment ab."""
    ex, ey = b[0] - a[0], b[1] - a[1]
    den = ex * ex + ey * ey
    t = 0.0 if den == 0.0 else ((p[0] - a[0]) * ex + (p[1] - a[1]) * ey) / den
    t = min(1.0, max(0.0, t))
    return math.hypot(p[0] - a[0] - t * ex, p[1] - a[1] - t * ey)


def convex_polygons_overlap_loop(pa: Sequence[Point], pb: Sequence[Point]) -> bool:
    """Separating-axis test over all edge normals of two convex polygons (touching counts)."""
    for poly in (pa, pb):
        for i in range(len(poly)):
            a, b = poly[i], poly[(i + 1) % len(poly)]
            nx, ny = -(b[1] - a[1]), b[0] - a[0]
            proj_a = [q[0] * nx + q[1] * ny for q in pa]
            proj_b = [q[0] * nx + q[1] * ny for q in pb]
            if max(proj_a) < min(proj_b) or max(proj_b) < min(proj_a):
                return False
    return True


def convex_polygon_distance_loop(pa: Sequence[Point], pb: Sequence[Point]) -> float:
    """Distance between two convex polygons: 0 if they overlap, else min vertex-to-edge distance."""
    if convex_polygons_overlap_loop(pa, pb):
        return 0.0
    best = math.inf
    for p_poly, q_poly in ((pa, pb), (pb, pa)):
        for p in p_poly:
            for i in range(len(q_poly)):
                best = min(best, point_segment_distance_loop(p, q_poly[i], q_poly[(i + 1) % len(q_poly)]))
    return best


# ------------------------------------------------------------------------------------------
# Surrogate safety measures: corners and polygons, one pair at a time
# ------------------------------------------------------------------------------------------


def corners_of(states: AgentStates, k: int):
    """Corner list of agent k (box_corners_loop order)."""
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


def others_in_group(states: AgentStates, i: int):
    """Indices of the other agents of agent i's group."""
    return [j for j in range(states.n) if j != i and states.group[j] == states.group[i]]


def ttc_reference(states: AgentStates, cfg: SSMConfig) -> np.ndarray:
    """Loop oracle of `ttc`: separating-axis contact interval of the corner polygons, pair by pair."""
    out = np.full(states.n, np.inf)
    for i in range(states.n):
        for j in others_in_group(states, i):
            a, b = corners_of(states, i), corners_of(states, j)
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
        for j in others_in_group(states, i):
            local = [((px - states.x[i]) * c + (py - states.y[i]) * s,
                      -(px - states.x[i]) * s + (py - states.y[i]) * c) for px, py in corners_of(states, j)]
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


def dtc_loop(pa, pb, r) -> float:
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
    out = np.zeros(states.n)
    for i in range(states.n):
        for j in others_in_group(states, i):
            a, b = corners_of(states, i), corners_of(states, j)
            r = (float(states.vx[i] - states.vx[j]), float(states.vy[i] - states.vy[j]))
            if convex_polygons_overlap_loop(a, b):
                closing = (states.x[j] - states.x[i]) * r[0] + (states.y[j] - states.y[i]) * r[1]
                value = math.inf if closing > 0 else 0.0
            else:
                dtc = dtc_loop(a, b, r)
                value = (r[0] ** 2 + r[1] ** 2) / (2.0 * dtc) if math.isfinite(dtc) else 0.0
            out[i] = max(out[i], value)
    return out


def pet_reference(states: AgentStates, cfg: SSMConfig) -> np.ndarray:
    """Loop oracle of `pet_predicted`: explicit swept hulls, occupancy intervals by separating axes."""
    h = cfg.pet_horizon_s
    out = np.full(states.n, np.inf)

    def occupancy(p, q):
        box_p = corners_of(states, p)
        box_q = corners_of(states, q)
        vq = (float(states.vx[q]), float(states.vy[q]))
        hull = _convex_hull_loop(box_q + [(x + h * vq[0], y + h * vq[1]) for x, y in box_q])
        vp = (float(states.vx[p]), float(states.vy[p]))
        enter, leave = _moving_contact_loop(hull, box_p, vp, _edge_normals(hull) + _edge_normals(box_p))
        return max(enter, 0.0), min(leave, h)

    for i in range(states.n):
        for j in others_in_group(states, i):
            in_i, out_i = occupancy(i, j)
            in_j, out_j = occupancy(j, i)
            if in_i <= out_i and in_j <= out_j:
                out[i] = min(out[i], max(in_j - out_i, in_i - out_j, 0.0))
    return out


# ------------------------------------------------------------------------------------------
# PODAR: plain loops over ego, object and step
# ------------------------------------------------------------------------------------------


def _times_reference(cfg: PodarConfig) -> list[float]:
    """t_k as linspace computes them: k * (horizon / (K - 1)), the last one exactly the horizon."""
    k_steps = num_steps(cfg)
    step = cfg.horizon_s / (k_steps - 1)
    return [k * step for k in range(k_steps - 1)] + [cfg.horizon_s]


def _predict_reference(x, y, v, phi, a, w, cfg: PodarConfig):
    """[(x, y, v, phi)] at every step: the official recurrence written out scalar by scalar."""
    k_steps, dt = num_steps(cfg), cfg.step_s
    times = _times_reference(cfg)
    speeds = [max(v + a * t, 0.0) for t in times]
    headings = [phi + w * t for t in times]
    if 0.0 in speeds:
        frozen = headings[speeds.index(0.0) - 1]  # first stop at k = 0 wraps to the last step
        headings = [frozen if s == 0.0 else h for s, h in zip(speeds, headings, strict=True)]
    out = [(x, y, speeds[0], headings[0])]
    for k in range(k_steps - 1):
        step = speeds[k] * dt + 0.5 * a * dt ** 2
        x, y = x + step * math.cos(headings[k]), y + step * math.sin(headings[k])
        out.append((x, y, speeds[k + 1], headings[k + 1]))
    return out


def podar_reference(states: AgentStates, cfg: PodarConfig) -> np.ndarray:
    """Loop oracle of `podar`, step by step as in the module docstring."""
    n = states.n
    acc, yaw = _optional(states.accel, n), _optional(states.yaw_rate, n)
    weight = (_per_type(states.agent_type, cfg.masses_t, "masses_t")
              * _per_type(states.agent_type, cfg.sensitivity, "sensitivity"))
    paths = [_predict_reference(float(states.x[i]), float(states.y[i]),
                                math.hypot(states.vx[i], states.vy[i]), float(states.psi[i]),
                                float(acc[i]), float(yaw[i]), cfg) for i in range(n)]
    times = _times_reference(cfg)
    out = np.zeros(n)
    for e in range(n):
        best = None
        for o in range(n):
            if o == e or states.group[o] != states.group[e]:
                continue
            damages, closeness = [], []
            for k in range(num_steps(cfg)):
                xe, ye, ve, pe = paths[e][k]
                xo, yo, vo, po = paths[o][k]
                d = convex_polygon_distance_loop(
                    box_corners_loop(xe, ye, pe, states.length[e], states.width[e]),
                    box_corners_loop(xo, yo, po, states.length[o], states.width[o]))
                rel = (vo * math.cos(po) - ve * math.cos(pe), vo * math.sin(po) - ve * math.sin(pe))
                rear = (xo - states.length[o] / 2 * math.cos(po), yo - states.length[o] / 2 * math.sin(po))
                dvs = []
                for sign in (1.0, -1.0):
                    bx = xe + sign * states.length[e] / 2 * math.cos(pe)
                    by = ye + sign * states.length[e] / 2 * math.sin(pe)
                    ux, uy = bx - rear[0], by - rear[1]
                    norm = math.hypot(ux, uy) + BUMPER_NORM_EPS
                    dvs.append((rel[0] * ux + rel[1] * uy) / norm)
                vp = cfg.dv_weight * max(dvs) + cfg.speed_weight * (ve + vo)
                damages.append(cfg.damage_gain * (weight[e] + weight[o]) * vp * abs(vp))
                t = times[k]
                closeness.append(math.exp(-cfg.distance_decay * d) * math.exp(-cfg.time_decay * t))
            risks = [dm * c for dm, c in zip(damages, closeness, strict=True)]
            if any(r >= 0.0 for r in risks):  # the official test, on the product (-0.0 counts)
                value = max(risks)
            else:  # every step moving away
                value = max(dm * (NEGATIVE_BRANCH_OFFSET - c) * NEGATIVE_BRANCH_SCALE
                            for dm, c in zip(damages, closeness, strict=True))
            best = value if best is None else max(best, value)
        out[e] = 0.0 if best is None else best + 0.0
    return out


# ------------------------------------------------------------------------------------------
# Integrated risk: per ego, per obstacle, straight from the formulas
# ------------------------------------------------------------------------------------------


def _reference_pair(states: AgentStates, i: int, j: int, kappa_i: float, cfg: RiskLabelConfig) -> float:
    """I_ij = integral of DRF_i * w_j dA on the ego lattice, from world coordinates."""
    h = cfg.grid.step
    ego = (states.x[i], states.y[i], states.psi[i], states.length[i])
    length, width = states.length[j], states.width[j]
    x0, y0 = ego_frame(states.x[j], states.y[j], *ego)
    reach = np.hypot(0.5 * length, 0.5 * width) + support_margin(cfg)
    radius, lateral = field_reach(states.speed[i], kappa_i, cfg.drf)
    dpsi = states.psi[j] - states.psi[i]
    k0, nx, b0, ny = lattice_ranges(x0, y0, np.cos(dpsi), np.sin(dpsi), length, width, radius, lateral, cfg)
    if nx <= 0 or ny <= 0:
        return 0.0
    gauss = bool(x0 - reach < 0.0)  # the support reaches the bumper line
    xe, ye = np.meshgrid(lattice_nodes_x(int(k0), int(nx), gauss, h), lattice_nodes_y(int(b0), int(ny), h),
                         indexing="ij")
    bx, by = bumper_position(*ego)
    ci, si = np.cos(states.psi[i]), np.sin(states.psi[i])
    px, py = bx + ci * xe - si * ye, by + si * xe + ci * ye  # world points
    cj, sj = np.cos(states.psi[j]), np.sin(states.psi[j])
    du, dv = px - states.x[j], py - states.y[j]
    w = diffusion_weight(box_frame_distance(cj * du + sj * dv, -sj * du + cj * dv, length, width), cfg.cost)
    s, t = path_coordinates(px, py, *ego, kappa_i)
    field = drf_value(s, t, states.speed[i], kappa_i, cfg.drf)
    return float(np.sum(field * w) * h * h * (0.5 if gauss else 1.0))


def integrated_risk_reference(states: AgentStates, cfg: RiskLabelConfig) -> np.ndarray:
    """Plain double loop over egos and obstacles on the same lattice as `integrated_risk` (slow)."""
    n = states.n
    kappa = _curvature(states, cfg.drf.kappa_max)
    _check_finite(states, kappa)
    mass = masses_of(states.agent_type, cfg.cost)
    out = np.zeros(n)
    for i in range(n):
        for j in range(n):
            if i == j or states.group[i] != states.group[j]:
                continue
            c_ij = obstacle_cost(states.vx[i], states.vy[i], states.vx[j], states.vy[j], mass[j], cfg.cost)
            value = c_ij * _reference_pair(states, i, j, kappa[i], cfg)
            out[i] = max(out[i], value) if cfg.cost.aggregation == "max" else out[i] + value
    return out
