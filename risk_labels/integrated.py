"""Integrated risk R_i = sum over the DRF's support of DRF_i x CostMap_i x dA (design section 3).

Because the cost map is a sum over obstacles and each obstacle's cost is local to its box (zero
beyond `support_sigmas` sigma_c), R_i = sum_j C_ij * I_ij with I_ij = integral of DRF_i w_j dA,
and each I_ij only needs the points where j's cost support and i's field overlap.

Quadrature: a lattice attached to the ego's bumper frame (x ahead, y left), so R is invariant to
rotating and translating the scene. Cells [k h, (k + 1) h] x [b h, (b + 1) h] with k >= 0: the
field's jump from 0 to H0 at the bumper line lies on cell edges. Per pair, only the cells inside
both the obstacle support's bounding box and the field's bounding box are visited. Across, the
midpoint rule; along x, the midpoint rule where the obstacle's support lies wholly ahead of the
bumper, and 2-point Gauss-Legendre where it reaches the bumper line (a car alongside or just
ahead, whose cost tail changes fastest right there).

A pair whose boxes cannot overlap is skipped; the bounds used are exact (`drf.field_reach`), so
skipping never changes a result.
"""

from __future__ import annotations

import numpy as np

from risk_labels.config import RiskLabelConfig
from risk_labels.cost import box_frame_distance, diffusion_weight, masses_of, obstacle_cost
from risk_labels.drf import (
    arc_coordinates,
    bumper_position,
    field_reach,
    lateral_floor,
    lookahead,
    width_slopes,
)
from risk_labels.types import AgentStates

PAIR_BLOCK = 1_000_000
"""Candidate (ego, obstacle) pairs generated at once, before culling (bounds memory for big batches)."""

GAUSS_OFFSET = 0.5 / np.sqrt(3.0)
"""2-point Gauss-Legendre nodes at cell centre +- h / (2 sqrt 3), weights h / 2 each."""


def _curvature(states: AgentStates, kappa_max: float) -> np.ndarray:
    if states.curvature is None:
        return np.zeros(states.n)
    return np.clip(np.asarray(states.curvature, dtype=np.float64), -kappa_max, kappa_max)


def support_margin(cfg: RiskLabelConfig) -> float:
    """m: the obstacle cost is zero further than this from its box."""
    return cfg.cost.support_sigmas * cfg.cost.sigma_c


def lattice_ranges(x0, y0, cd, sd, length, width, radius, lateral, cfg: RiskLabelConfig):
    """Cells of the ego lattice where obstacle support and field can overlap.

    (x0, y0): obstacle centre in the ego's bumper frame; (cd, sd): cos, sin of the heading
    difference; (radius, lateral): the field's bounds from `drf.field_reach`. Returns
    (k0, nx, b0, ny): cells k0 .. k0 + nx - 1 along x (k0 >= 0) and b0 .. b0 + ny - 1 across;
    nx or ny <= 0 means no overlap.
    """
    h, margin = cfg.grid.step, support_margin(cfg)
    half_x = 0.5 * length * np.abs(cd) + 0.5 * width * np.abs(sd) + margin
    half_y = 0.5 * length * np.abs(sd) + 0.5 * width * np.abs(cd) + margin
    k0 = np.floor(np.maximum(x0 - half_x, 0.0) / h).astype(np.int64)
    nx = np.ceil(np.minimum(x0 + half_x, radius) / h).astype(np.int64) - k0
    b0 = np.floor(np.maximum(y0 - half_y, -lateral) / h).astype(np.int64)
    ny = np.ceil(np.minimum(y0 + half_y, lateral) / h).astype(np.int64) - b0
    return k0, nx, b0, ny


def lattice_nodes_x(k0, nx: int, gauss: bool, step: float) -> np.ndarray:
    """x nodes of cells k0 .. k0 + nx - 1 (k0 scalar or (P,) -> (nx*g,) or (P, nx*g)); g = 2 for Gauss."""
    centres = (np.asarray(k0)[..., None] + np.arange(nx) + 0.5) * step
    if not gauss:
        return centres
    nodes = centres[..., None] + np.array([-GAUSS_OFFSET, GAUSS_OFFSET]) * step
    return nodes.reshape(*centres.shape[:-1], 2 * nx)


def lattice_nodes_y(b0, ny: int, step: float) -> np.ndarray:
    """y nodes (cell midpoints) of cells b0 .. b0 + ny - 1."""
    return (np.asarray(b0)[..., None] + np.arange(ny) + 0.5) * step


# ------------------------------------------------------------------------------------------------
# Fast path: candidate pairs by group, exact culling, then lattices batched by size.
# ------------------------------------------------------------------------------------------------


def _candidate_pairs(group: np.ndarray, max_pairs: int):
    """Yield (i, j) index arrays of all ordered pairs i != j within a group, at most ~max_pairs at once.

    Egos are taken in slices (a single huge group is split too), so memory stays bounded.
    """
    order = np.argsort(group, kind="stable")
    g = group[order]
    n = g.shape[0]
    cuts = np.flatnonzero(g[1:] != g[:-1]) + 1
    starts = np.concatenate([[0], cuts])
    sizes = np.diff(np.concatenate([starts, [n]]))
    per_ego = np.repeat(sizes, sizes)  # candidate obstacles of each (sorted) ego, itself included
    first_of_group = np.repeat(starts, sizes)
    done = np.concatenate([[0], np.cumsum(per_ego)])
    lo = 0
    while lo < n:
        hi = max(lo + 1, int(np.searchsorted(done, done[lo] + max_pairs, side="right")) - 1)
        counts = per_ego[lo:hi]
        ii = np.repeat(np.arange(lo, hi), counts)
        offset = np.arange(ii.shape[0]) - np.repeat(done[lo:hi] - done[lo], counts)
        jj = first_of_group[ii] + offset
        keep = ii != jj
        yield order[ii[keep]], order[jj[keep]]
        lo = hi


def _check_finite(states: AgentStates, kappa: np.ndarray) -> None:
    """Bad input gets a clear error naming the field and index, never a garbage lattice size."""

    def fail(name, index, value, why):
        raise ValueError(f"integrated_risk: AgentStates.{name}[{index}] = {value} ({why})")

    for name in ("x", "y", "vx", "vy", "psi", "length", "width"):
        values = np.asarray(getattr(states, name), dtype=np.float64)
        bad = np.flatnonzero(~np.isfinite(values))
        if bad.size:
            fail(name, bad[0], values[bad[0]], "must be finite")
        if name in ("length", "width") and np.any(values <= 0):
            k = int(np.flatnonzero(values <= 0)[0])
            fail(name, k, values[k], "must be > 0")
    bad = np.flatnonzero(~np.isfinite(kappa))
    if bad.size:
        fail("curvature", bad[0], kappa[bad[0]], "must be finite")


def _pair_integrals(p: dict[str, np.ndarray], nx: int, ny: int, gauss: bool, cfg: RiskLabelConfig):
    """I_ij for pairs whose lattices are padded to nx x ny cells.

    Padding adds cells beyond the far x and y ends of each pair's range, where the obstacle's
    cost or the field is exactly zero, so it changes nothing.
    """
    drf, h = cfg.drf, cfg.grid.step

    def col(name):
        return p[name][:, None, None]

    xe = lattice_nodes_x(p["k0"], nx, gauss, h)[:, :, None]
    ye = lattice_nodes_y(p["b0"], ny, h)[:, None, :]
    # the obstacle's diffusion weight, in its box frame
    cd, sd = col("cd"), col("sd")
    du, dv = xe - col("x0"), ye - col("y0")
    w = box_frame_distance(cd * du + sd * dv, cd * dv - sd * du, col("length"), col("width"))
    w = diffusion_weight(w, cfg.cost)
    # the field, in path coordinates (same formulas as drf.drf_value, written in place)
    kappa = col("kappa")
    s, t = arc_coordinates(xe, ye, kappa)
    s_max = col("s_max")
    s_eff = np.maximum(s, drf.s_min)
    a = s_max - s_eff
    a *= col("height_scale")
    a *= a
    a *= (s > 0.0) & (s < s_max)
    sigma = (t * kappa > 0.0) * col("slope_gap")  # slope_in where t is inside the turn, else slope_out
    sigma += col("slope_out")
    sigma *= s_eff
    sigma += drf.w0
    t /= sigma
    t *= t
    t *= -0.5
    g = np.exp(t, out=t)
    g -= lateral_floor(drf)
    np.maximum(g, 0.0, out=g)
    g *= a
    return np.einsum("pab,pab->p", g, w) * (h * h * (0.5 if gauss else 1.0))


def pair_integrals(states: AgentStates, cfg: RiskLabelConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(i, j, I_ij) for every ordered pair of one group whose field and cost support overlap.

    I_ij = integral of DRF_i * w_j dA (the field of ego i times the unit cost footprint of
    obstacle j); pairs not listed have I_ij = 0. The cost C_ij multiplies it afterwards, which is
    what lets a calibration search vary the cost weights and the obstacle aggregation without
    integrating again.

    Vectorised over egos, obstacles and lattice points; pairs are culled by reach and batched by
    lattice size in chunks of at most `cfg.grid.chunk_points` evaluations.
    """
    n = states.n
    kappa = _curvature(states, cfg.drf.kappa_max)
    _check_finite(states, kappa)
    empty = (np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0))
    if n < 2:
        return empty
    x = np.asarray(states.x, dtype=np.float64)
    y = np.asarray(states.y, dtype=np.float64)
    psi = np.asarray(states.psi, dtype=np.float64)
    length = np.asarray(states.length, dtype=np.float64)
    width = np.asarray(states.width, dtype=np.float64)
    speed = np.hypot(np.asarray(states.vx, dtype=np.float64), np.asarray(states.vy, dtype=np.float64))
    bx, by = bumper_position(x, y, psi, length)
    cos_psi, sin_psi = np.cos(psi), np.sin(psi)
    radius, lateral = field_reach(speed, kappa, cfg.drf)
    obstacle_reach = np.hypot(0.5 * length, 0.5 * width) + support_margin(cfg)
    s_max = lookahead(speed, cfg.drf)
    slope_in, slope_out = width_slopes(kappa, cfg.drf)
    group = np.asarray(states.group)
    out_i, out_j, out_v = [], [], []
    for i, j in _candidate_pairs(group, PAIR_BLOCK):
        dx, dy = x[j] - bx[i], y[j] - by[i]
        x0 = cos_psi[i] * dx + sin_psi[i] * dy
        y0 = -sin_psi[i] * dx + cos_psi[i] * dy
        reach = obstacle_reach[j]
        keep = (np.hypot(x0, y0) <= radius[i] + reach) & (x0 + reach >= 0.0)
        i, j, x0, y0, reach = i[keep], j[keep], x0[keep], y0[keep], reach[keep]
        dpsi = psi[j] - psi[i]
        cd, sd = np.cos(dpsi), np.sin(dpsi)
        k0, nx, b0, ny = lattice_ranges(x0, y0, cd, sd, length[j], width[j], radius[i], lateral[i], cfg)
        keep = (nx > 0) & (ny > 0)
        if not keep.any():
            continue
        i, j, x0, y0, reach, cd, sd = i[keep], j[keep], x0[keep], y0[keep], reach[keep], cd[keep], sd[keep]
        k0, nx, b0, ny = k0[keep], nx[keep], b0[keep], ny[keep]
        pairs = {
            "x0": x0, "y0": y0, "cd": cd, "sd": sd, "kappa": kappa[i], "s_max": s_max[i],
            "height_scale": np.sqrt(cfg.drf.H0) / (s_max[i] - cfg.drf.s_min),
            "slope_gap": slope_in[i] - slope_out[i], "slope_out": slope_out[i],
            "length": length[j], "width": width[j], "k0": k0, "b0": b0,
        }
        gauss = x0 - reach < 0.0
        integral = np.zeros(i.shape[0])
        # bucket by padded lattice size (multiples of 4 cells) and rule
        key = (((nx + 3) // 4) * (1 << 20) + (ny + 3) // 4) * 2 + gauss
        for k in np.unique(key):
            members = np.flatnonzero(key == k)
            na, nb, use_gauss = 4 * int(k >> 21), 4 * int((k >> 1) & ((1 << 20) - 1)), bool(k & 1)
            points = na * nb * (2 if use_gauss else 1)
            per_chunk = max(1, cfg.grid.chunk_points // points)
            for c0 in range(0, members.shape[0], per_chunk):
                sel = members[c0 : c0 + per_chunk]
                chunk = {name: a[sel] for name, a in pairs.items()}
                integral[sel] = _pair_integrals(chunk, na, nb, use_gauss, cfg)
        out_i.append(i)
        out_j.append(j)
        out_v.append(integral)
    if not out_i:
        return empty
    return np.concatenate(out_i), np.concatenate(out_j), np.concatenate(out_v)


def aggregate_obstacles(i: np.ndarray, contribution: np.ndarray, n: int, how: str) -> np.ndarray:
    """Per-ego risk from per-pair contributions C_ij I_ij: their sum (the design's) or their max."""
    out = np.zeros(n)
    if how == "sum":
        out += np.bincount(i, weights=contribution, minlength=n)
    elif how == "max":
        np.maximum.at(out, i, contribution)
    else:
        raise ValueError(f"cost.aggregation {how!r}: expected sum or max")
    return out


def integrated_risk(states: AgentStates, cfg: RiskLabelConfig) -> np.ndarray:
    """R_i per agent (N,), aggregated over the other agents of its group (`cost.aggregation`:
    sum, as in the design, or max); 0 for a lone agent.

    Vectorised over egos, obstacles and lattice points; pairs are culled by reach and batched by
    lattice size in chunks of at most `cfg.grid.chunk_points` evaluations. Equals
    `risk_labels.reference.integrated_risk_reference` to rounding.
    """
    i, j, integral = pair_integrals(states, cfg)
    if i.size == 0:
        return np.zeros(states.n)
    mass = masses_of(states.agent_type, cfg.cost)
    vx = np.asarray(states.vx, dtype=np.float64)
    vy = np.asarray(states.vy, dtype=np.float64)
    c_ij = obstacle_cost(vx[i], vy[i], vx[j], vy[j], mass[j], cfg.cost)
    return aggregate_obstacles(i, c_ij * integral, states.n, cfg.cost.aggregation)
