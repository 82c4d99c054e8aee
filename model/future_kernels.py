"""Compiled (numba) form of the predicted-future track set that `model.future_ssm` scores: each
selected agent's history followed by its predicted states, once per mode.

Why compiled: the decoder builds it for every batch, and for the service's batches of one or two
segments the numpy form (finite differences, headings carried forward, history and future
stacked per mode) was some thirty array operations, mostly fixed cost. The loops do the same
arithmetic in the same order (IEEE double, no fast-math) and leave the arctangent to numpy, so
the tracks equal the numpy form's bit for bit (`tests/test_future_ssm.py` checks them against
`predicted_states` + stacking, kept in tests/fast_path_reference.py).
"""

from __future__ import annotations

import math

import numpy as np

from risk_labels.jit import compiled


@compiled
def _states_loop(hx, hy, hvx, hvy, hvalid, xy, dt, x, y, vx, vy, valid):
    """Positions, velocities (finite differences, the first from the last observed position) and
    validity of every row: the history repeated per mode, then the mode's prediction."""
    g_n, k_n, f_n = xy.shape[0], xy.shape[1], xy.shape[2]
    h = hx.shape[1]
    for g in range(g_n):
        for k in range(k_n):
            row = g * k_n + k
            for t in range(h):
                x[row, t], y[row, t], vx[row, t], vy[row, t] = hx[g, t], hy[g, t], hvx[g, t], hvy[g, t]
                valid[row, t] = hvalid[g, t]
            px, py = hx[g, h - 1], hy[g, h - 1]
            for f in range(f_n):
                qx, qy = xy[g, k, f, 0], xy[g, k, f, 1]
                x[row, h + f], y[row, h + f] = qx, qy
                vx[row, h + f], vy[row, h + f] = (qx - px) / dt, (qy - py) / dt
                valid[row, h + f] = True
                px, py = qx, qy


@compiled
def _heading_loop(hpsi, vx, vy, angle, k_n, min_speed, psi):
    """Headings: the history's, then the velocity's direction while the agent moves at least
    `min_speed`, else the previous heading (the last observed one before the first move).
    `angle` is np.arctan2 of the future velocities, computed by numpy: its atan2 and the C
    library's, which a compiled loop would call, differ in the last bit for some inputs."""
    h = hpsi.shape[1]
    for row in range(psi.shape[0]):
        g = row // k_n
        for t in range(h):
            psi[row, t] = hpsi[g, t]
        heading = hpsi[g, h - 1]
        for f in range(angle.shape[1]):
            if math.hypot(vx[row, h + f], vy[row, h + f]) >= min_speed:  # numba's hypot is numpy's
                heading = angle[row, f]
            psi[row, h + f] = heading


def expand_tracks(hist: dict[str, np.ndarray], hvalid: np.ndarray, xy: np.ndarray, dt: float,
                  min_speed: float) -> dict[str, np.ndarray]:
    """History (G, H) states `hist` {x, y, vx, vy, heading} + `hvalid`, and predicted positions
    `xy` (G, K, F, 2) -> (G K, H + F) x, y, vx, vy, psi, valid, agent-major rows (agent g in mode
    k is row g K + k): finite differences and carried headings on the future part, the history
    repeated."""
    xy = np.ascontiguousarray(xy, dtype=np.float64)
    if xy.ndim != 4 or xy.shape[3] != 2:
        raise ValueError(f"predicted positions must be (G, K, F, 2), got {xy.shape}")
    g, k, f = xy.shape[:3]
    h_arrays = [np.ascontiguousarray(hist[n], dtype=np.float64) for n in ("x", "y", "vx", "vy", "heading")]
    hvalid = np.ascontiguousarray(hvalid, dtype=np.bool_)
    if any(a.ndim != 2 or a.shape[0] != g for a in h_arrays) or len({a.shape for a in h_arrays}) != 1 or (
            hvalid.shape != h_arrays[0].shape) or h_arrays[0].shape[1] < 1:
        raise ValueError(f"history states must be (G={g}, H >= 1) each, got "
                         f"{[a.shape for a in h_arrays]} and valid {hvalid.shape}")
    rows, h = g * k, h_arrays[0].shape[1]
    out = {n: np.empty((rows, h + f)) for n in ("x", "y", "vx", "vy", "psi")}
    out["valid"] = np.empty((rows, h + f), dtype=np.bool_)
    hx, hy, hvx, hvy, hpsi = h_arrays
    _states_loop(hx, hy, hvx, hvy, hvalid, xy, float(dt), out["x"], out["y"], out["vx"], out["vy"],
                 out["valid"])
    angle = np.arctan2(out["vy"][:, h:], out["vx"][:, h:])
    _heading_loop(hpsi, out["vx"], out["vy"], angle, k, float(min_speed), out["psi"])
    return out


def warm_up() -> None:
    """Compile (or load from the disk cache) the loop now, so that no request pays for it."""
    one = np.zeros((1, 2))
    expand_tracks({n: one for n in ("x", "y", "vx", "vy", "heading")}, np.ones((1, 2), bool),
                  np.ones((1, 1, 3, 2)), 0.1, 0.5)
