"""Ground-truth conflict labels of screening windows: the FLUID rule (`risk_labels.conflict_rule`)
plus its plain-loop oracle.

The rule itself (thresholds, TTC over future frames, observed PET, parallel sideswipes) is
documented and implemented in `risk_labels.conflict_rule`, numpy only, so the service can apply it
to predicted futures; it is re-exported here. `label_window_reference` is the oracle for the
tests: plain loops and independent geometry (vertex-edge contact times, corner projections).
"""

from __future__ import annotations

import math

import numpy as np

from risk_labels.conflict_rule import (  # noqa: F401 (re-exported: the labels' public API)
    ConflictConfig,
    ConflictResult,
    WindowTracks,
    decide,
    label_window,
    pair_frame_ttc,
    pair_min_ttc,
    pair_pet,
    parallel_sideswipe,
    vehicle_pairs,
)

# --------------------------------------------------------------------------------------------
# slow reference (plain loops, independent geometry) for the tests
# --------------------------------------------------------------------------------------------


def _corners(x: float, y: float, psi: float, length: float, width: float) -> list[tuple[float, float]]:
    c, s = math.cos(psi), math.sin(psi)
    out = []
    for dl, dw in ((1, 1), (1, -1), (-1, -1), (-1, 1)):
        px, py = dl * length / 2, dw * width / 2
        out.append((x + c * px - s * py, y + s * px + c * py))
    return out


def _overlap_reference(pa: list[tuple[float, float]], pb: list[tuple[float, float]]) -> bool:
    """Separating-axis test on corner lists: project every corner on every edge normal."""
    for poly in (pa, pb):
        for k in range(4):
            ex, ey = poly[(k + 1) % 4][0] - poly[k][0], poly[(k + 1) % 4][1] - poly[k][1]
            nx, ny = -ey, ex
            ra = [px * nx + py * ny for px, py in pa]
            rb = [px * nx + py * ny for px, py in pb]
            if max(ra) < min(rb) or max(rb) < min(ra):
                return False
    return True


def _ttc_reference(a: tuple, b: tuple) -> float:
    """First contact of two translating boxes: earliest vertex-of-one-meets-edge-of-other time."""
    (xa, ya, pa_, vxa, vya, la, wa), (xb, yb, pb_, vxb, vyb, lb, wb) = a, b
    ca, cb = _corners(xa, ya, pa_, la, wa), _corners(xb, yb, pb_, lb, wb)
    if _overlap_reference(ca, cb):
        return 0.0
    best = math.inf
    # vertices of b moving relative to a (velocity vb - va) against a's edges, and vice versa
    for verts, poly, rvx, rvy in ((cb, ca, vxb - vxa, vyb - vya), (ca, cb, vxa - vxb, vya - vyb)):
        for px, py in verts:
            for k in range(4):
                qx, qy = poly[k]
                ex, ey = poly[(k + 1) % 4][0] - qx, poly[(k + 1) % 4][1] - qy
                den = rvx * (-ey) - rvy * (-ex)  # solve p + v t = q + e s
                if abs(den) < 1e-15:
                    continue
                rx, ry = qx - px, qy - py
                t = (rx * (-ey) - ry * (-ex)) / den
                s = (rvx * ry - rvy * rx) / den
                if t >= 0 and -1e-12 <= s <= 1 + 1e-12:
                    best = min(best, t)
    return best


def label_window_reference(tracks: WindowTracks, cfg: ConflictConfig | None = None) -> ConflictResult:
    """The same label with plain loops and independent geometry (oracle for the tests)."""
    cfg = cfg or ConflictConfig()
    n, T, h = len(tracks.agent_ids), tracks.num_frames, tracks.n_history
    X, Y, VX, VY, P = (np.asarray(v, dtype=float) for v in (tracks.x, tracks.y, tracks.vx, tracks.vy,
                                                              tracks.psi))
    V = np.asarray(tracks.valid, dtype=bool)
    L, W = np.asarray(tracks.length, dtype=float), np.asarray(tracks.width, dtype=float)
    veh = [k for k in range(n) if tracks.agent_types[k] in cfg.vehicle_types]
    pairs = [(veh[p], veh[q]) for p in range(len(veh)) for q in range(p + 1, len(veh))]
    ttcs = []
    for a, b in pairs:
        best = math.inf
        for f in range(h, T):
            if not (V[a, f] and V[b, f]):
                continue
            dpsi = abs((P[a, f] - P[b, f] + math.pi) % (2 * math.pi) - math.pi)
            mean = math.atan2(math.sin(P[a, f]) + math.sin(P[b, f]), math.cos(P[a, f]) + math.cos(P[b, f]))
            lat = abs(-(X[b, f] - X[a, f]) * math.sin(mean) + (Y[b, f] - Y[a, f]) * math.cos(mean))
            if dpsi <= math.radians(cfg.parallel_heading_deg) + 1e-12 and lat >= (W[a] + W[b]) / 2:
                continue
            t = _ttc_reference((X[a, f], Y[a, f], P[a, f], VX[a, f], VY[a, f], L[a], W[a]),
                               (X[b, f], Y[b, f], P[b, f], VX[b, f], VY[b, f], L[b], W[b]))
            best = min(best, t)
        ttcs.append(best if best <= cfg.ttc_horizon_s else math.inf)

    def pet_of(ia, ib):
        res = []
        for a, b in zip(ia.tolist(), ib.tolist(), strict=True):
            best = math.inf
            for fa in range(T):
                if not V[a, fa]:
                    continue
                box_a = _corners(X[a, fa], Y[a, fa], P[a, fa], L[a], W[a])
                for fb in range(T):
                    if V[b, fb] and abs(fa - fb) * tracks.dt < best and _overlap_reference(
                            box_a, _corners(X[b, fb], Y[b, fb], P[b, fb], L[b], W[b])):
                        best = abs(fa - fb) * tracks.dt
            res.append(best)
        return np.asarray(res, dtype=float)

    i = np.array([p[0] for p in pairs], dtype=np.int64)
    j = np.array([p[1] for p in pairs], dtype=np.int64)
    return decide(tracks, i, j, np.asarray(ttcs, dtype=float), pet_of, cfg)
