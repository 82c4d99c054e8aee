"""The implementations that the vectorised fast paths replaced, kept verbatim as oracles.

Each function here is the code as it stood before the speed-up commits on branch numpy-speed;
the oracle tests (test_conflicts, test_future_ssm, test_features) check that the fast paths give
exactly the same outputs on random and real inputs.
"""

from __future__ import annotations

import numpy as np

from risk_labels.conflict_rule import ConflictConfig, WindowTracks, parallel_sideswipe
from risk_labels.geometry import ttc_boxes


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
