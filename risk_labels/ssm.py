"""Surrogate safety measures (baselines): box-aware 2D TTC, THW, DRAC and predicted PET.

Every agent is an oriented box (risk_labels/geometry.py) that keeps its current velocity
(vx, vy) and heading. Agents only interact within the same `states.group` (frame). Per-agent
functions return (N,) float64; `*_pairwise` return (N, N) with the no-interaction value (inf,
or 0 for DRAC) on the diagonal and across groups. Their plain-loop oracles (`*_reference`) are
in risk_labels/reference.py.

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

from collections.abc import Callable, Iterator

import numpy as np

from risk_labels import pair_kernels
from risk_labels.config import SSMConfig
from risk_labels.geometry import (
    _contact_interval_cs,
    _overlap_cs,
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
    """(N,) least box TTC over the other agents of the same group, s; inf if none. The pairs run
    in a compiled loop (`pair_kernels.least_ttc`), equal bit for bit to `_aggregate` over
    `_ttc_kernel` (tests/test_ssm.py), without its chunks' temporary arrays."""
    b = _Boxes(states)
    i, j = same_group_pairs(states.group)
    return pair_kernels.least_ttc(b.x, b.y, b.vx, b.vy, b.c, b.s, b.hl, b.hw, b.radius, i, j,
                                  cfg.ttc_horizon_s)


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
