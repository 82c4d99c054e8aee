"""The FLUID conflict rule (design section 6), numpy only: screening labels and predicted-future SSMs.

A window is *positive* when some pair of its vehicles has, within the future 3 s,

1. a box-aware 2D TTC in [0, ttc_max_s] (2 s) at some future frame: at every future frame f the
   TTC of the pair is computed from the true states at f (position, heading, velocity), both
   oriented boxes keeping that velocity; the pair's TTC is the minimum over future frames, and
2. an observed PET in [0, pet_max_s] (4 s) for that pair,

except parallel sideswipes: a (pair, frame) whose headings differ by at most
`parallel_heading_deg` (1 degree) while the boxes are side by side (the lateral offset of the
centres, across the mean heading, is at least the half-width sum, so any contact would be
side-to-side) does not count. Aligned pairs one behind the other (rear-end) do count.

Observed PET (post-encroachment time), over the whole window (history + future, 1 s + 3 s):
the conflict area of a pair is the intersection of the two vehicles' swept footprints; for a
point of it, PET is the time between the first vehicle's box leaving the point and the second's
covering it. The pair's PET is the minimum over the conflict area. With footprints sampled at the
frames, "some point covered by i at time a and by j at time b" is exactly "box_i(a) overlaps
box_j(b)", so PET = min |a - b| * dt over the frame pairs (a, b) whose boxes overlap (0 when they
overlap at the same frame, inf when the footprints never meet). Its resolution is one frame (0.1
s); the sampled footprints cover each vehicle's swept path as long as it moves less than its own
length per frame. Only agents of the window (present at its last history frame) are considered.

`label_window` is the vectorised path; `training.conflicts.label_window_reference` is a plain-loop
oracle written with different geometry (vertex-edge contact times, corner projections). The same
rule applied to *predicted* futures gives the predicted-future surrogate measures
(`model.future_ssm`), which is why it lives here, importable by the service.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np

from risk_labels.geometry import box_overlap, ttc_boxes
from risk_labels.types import FRAME_DT_S


@dataclasses.dataclass(frozen=True)
class ConflictConfig:
    """The conflict rule's thresholds (FLUID) and what counts as a vehicle."""

    ttc_max_s: float = 2.0  # s, TTC in [0, ttc_max_s] at some future frame
    pet_max_s: float = 4.0  # s, observed PET in [0, pet_max_s]
    parallel_heading_deg: float = 1.0  # deg, side-by-side pairs this parallel are sideswipes (excluded)
    ttc_horizon_s: float = 10.0  # s, reported min TTC above this reads inf (reporting only)
    vehicle_types: tuple[str, ...] = ("car", "truck", "bus", "motorcycle")


@dataclasses.dataclass(frozen=True)
class WindowTracks:
    """Ground-truth states of one window's agents over its history + future frames.

    Arrays are (N, T) with T = n_history + future frames, oldest first; invalid entries ignored.
    """

    agent_ids: list[str]
    agent_types: list[str]
    length: np.ndarray  # (N,) m
    width: np.ndarray  # (N,) m
    x: np.ndarray  # (N, T) m
    y: np.ndarray  # (N, T) m
    vx: np.ndarray  # (N, T) m/s
    vy: np.ndarray  # (N, T) m/s
    psi: np.ndarray  # (N, T) rad, heading
    valid: np.ndarray  # (N, T) bool
    n_history: int  # frames 0..n_history-1 are the history
    dt: float = FRAME_DT_S

    def __post_init__(self) -> None:
        n = len(self.agent_ids)
        shape = np.asarray(self.x).shape
        if len(shape) != 2 or shape[0] != n:
            raise ValueError(f"WindowTracks.x must be (N={n}, T), got {shape}")
        for name in ("y", "vx", "vy", "psi", "valid"):
            if np.asarray(getattr(self, name)).shape != shape:
                raise ValueError(f"WindowTracks.{name} must have shape {shape}")
        for name in ("length", "width"):
            if np.asarray(getattr(self, name)).shape != (n,):
                raise ValueError(f"WindowTracks.{name} must have shape ({n},)")
        if len(self.agent_types) != n:
            raise ValueError(f"WindowTracks.agent_types must have {n} entries")
        if not 0 < self.n_history <= shape[1]:
            raise ValueError(f"WindowTracks.n_history={self.n_history} outside 1..{shape[1]}")

    @property
    def num_frames(self) -> int:
        return int(np.asarray(self.x).shape[1])

    @classmethod
    def from_window(cls, window: Any) -> WindowTracks:
        """History from `window.segment`, future from the window's ground-truth arrays."""
        seg = window.segment
        fut_xy = np.asarray(window.future_xy, dtype=np.float64)
        return cls(
            agent_ids=[str(a) for a in seg.agent_ids],
            agent_types=list(seg.agent_types),
            length=np.asarray(seg.length, dtype=np.float64),
            width=np.asarray(seg.width, dtype=np.float64),
            x=np.concatenate([seg.x, fut_xy[..., 0]], axis=1),
            y=np.concatenate([seg.y, fut_xy[..., 1]], axis=1),
            vx=np.concatenate([seg.vx, np.asarray(window.future_vx, dtype=np.float64)], axis=1),
            vy=np.concatenate([seg.vy, np.asarray(window.future_vy, dtype=np.float64)], axis=1),
            psi=np.concatenate([seg.heading, np.asarray(window.future_psi, dtype=np.float64)], axis=1),
            valid=np.concatenate([np.asarray(seg.valid, bool), np.asarray(window.future_valid, bool)], 1),
            n_history=int(np.asarray(seg.x).shape[1]),
            dt=float(seg.dt),
        )


@dataclasses.dataclass(frozen=True)
class ConflictResult:
    """Label of one window and the pair that decides it.

    Positive: the conflicting pair with the smallest TTC (ties: smallest PET), its min TTC and PET.
    Negative: the vehicle pair with the smallest future TTC (None when no pair closes within
    `ttc_horizon_s`) with its TTC and PET (inf when none). `agents`: indices of every agent in
    some conflicting pair (the conflict head's targets).
    """

    label: bool
    pair: tuple[str, str] | None
    min_ttc: float  # s
    pet: float  # s
    agents: tuple[int, ...] = ()


# --------------------------------------------------------------------------------------------
# geometry: boxes and constant-velocity TTC come from risk_labels.geometry (exact, vectorised)
# --------------------------------------------------------------------------------------------


def _wrap(a: np.ndarray) -> np.ndarray:
    return (a + np.pi) % (2 * np.pi) - np.pi


def parallel_sideswipe(xa, ya, psi_a, wa, xb, yb, psi_b, wb, heading_deg: float) -> np.ndarray:
    """Pairs whose headings differ by <= heading_deg and whose boxes are side by side (excluded)."""
    dpsi = np.abs(_wrap(np.asarray(psi_a) - np.asarray(psi_b)))
    mean = np.arctan2(np.sin(psi_a) + np.sin(psi_b), np.cos(psi_a) + np.cos(psi_b))
    lateral = np.abs(-(np.asarray(xb) - xa) * np.sin(mean) + (np.asarray(yb) - ya) * np.cos(mean))
    return (dpsi <= math.radians(heading_deg) + 1e-12) & (lateral >= (np.asarray(wa) + wb) / 2)


# --------------------------------------------------------------------------------------------
# fast labels
# --------------------------------------------------------------------------------------------


def vehicle_pairs(tracks: WindowTracks, cfg: ConflictConfig) -> tuple[np.ndarray, np.ndarray]:
    is_vehicle = np.array([t in cfg.vehicle_types for t in tracks.agent_types], dtype=bool)
    idx = np.flatnonzero(is_vehicle)
    i, j = np.triu_indices(idx.size, k=1)
    return idx[i], idx[j]


_CULL_MIN_ENTRIES = 16384  # (pair, frame) entries from which `pair_frame_ttc` culls pairs first


def _boxes_may_meet(x, y, vx, vy, valid, reach, i, j, horizon: float) -> np.ndarray:
    """(P,) False for pairs whose centres can never come within the two circumradii at any
    future frame within the horizon: a conservative cull of `pair_frame_ttc`'s per-frame test.

    At frame f agent a's centre moves along x[a, f] + vx[a, f] t, t in [0, horizon], inside the
    box spanned by its positions at t = 0 and t = horizon, so over all its observed frames it
    stays inside one axis-aligned box. Two centres at the same t lie in their own boxes, so their
    distance is at least the gap between the boxes; a pair whose gap exceeds the reach sum (with
    a margin far above rounding) fails the per-frame test at every frame. NaN keeps the pair.
    """
    if i.size == 0 or x.shape[1] == 0:
        return np.zeros(i.shape, dtype=bool)
    ex, ey = x + vx * horizon, y + vy * horizon
    with np.errstate(invalid="ignore"):
        if valid.all():  # predicted futures: every frame observed
            seen = np.ones(x.shape[0], dtype=bool)
            lox, hix = np.minimum(x.min(axis=1), ex.min(axis=1)), np.maximum(x.max(axis=1), ex.max(axis=1))
            loy, hiy = np.minimum(y.min(axis=1), ey.min(axis=1)), np.maximum(y.max(axis=1), ey.max(axis=1))
        else:
            seen = valid.any(axis=1)
            lox = np.where(valid, np.minimum(x, ex), np.inf).min(axis=1)
            hix = np.where(valid, np.maximum(x, ex), -np.inf).max(axis=1)
            loy = np.where(valid, np.minimum(y, ey), np.inf).min(axis=1)
            hiy = np.where(valid, np.maximum(y, ey), -np.inf).max(axis=1)
        scale = np.where(seen, np.maximum(np.maximum(np.abs(lox), np.abs(hix)),
                                          np.maximum(np.abs(loy), np.abs(hiy))), 0.0)
        margin = 1e-6 * (1.0 + np.maximum(scale[i], scale[j]))  # m, >> rounding of the test's arithmetic
        gx = np.maximum(np.maximum(lox[j] - hix[i], lox[i] - hix[j]) - margin, 0.0)
        gy = np.maximum(np.maximum(loy[j] - hiy[i], loy[i] - hiy[j]) - margin, 0.0)
        r = reach[i] + reach[j]
        far = gx * gx + gy * gy > r * r * (1.0 + 1e-9) + 1e-9
    return ~far & seen[i] & seen[j]


def pair_frame_ttc(tracks: WindowTracks, i: np.ndarray, j: np.ndarray, cfg: ConflictConfig) -> np.ndarray:
    """(P, F) TTC of each pair at each future frame (s), inf where not computed: a frame where either
    is unobserved, a parallel sideswipe, or a pair that cannot meet within the horizon.

    The cheap tests run on every (pair, frame): both observed, and the centres' closest approach
    within the horizon (constant relative velocity) no further apart than the two circumradii, a
    necessary condition for the boxes to touch. The sideswipe test and the exact box TTC run on
    the survivors only.
    """
    h = tracks.n_history
    sl = slice(h, tracks.num_frames)
    x, y = np.asarray(tracks.x)[:, sl], np.asarray(tracks.y)[:, sl]
    vx, vy = np.asarray(tracks.vx)[:, sl], np.asarray(tracks.vy)[:, sl]
    psi, valid = np.asarray(tracks.psi)[:, sl], np.asarray(tracks.valid)[:, sl]
    length, width = np.asarray(tracks.length), np.asarray(tracks.width)
    reach = np.hypot(length, width) / 2
    i, j = np.asarray(i, dtype=np.int64), np.asarray(j, dtype=np.int64)
    horizon = cfg.ttc_horizon_s
    ttc = np.full((i.size, x.shape[1]), np.inf)
    if i.size * x.shape[1] >= _CULL_MIN_ENTRIES:
        rows = np.flatnonzero(_boxes_may_meet(x, y, vx, vy, valid, reach, i, j, horizon))
    else:  # a few pairs (a batch of one): the cull's own calls would cost more than they save
        rows = np.arange(i.size)
    if rows.size == 0:
        return ttc
    ii, jj = i[rows], j[rows]
    ok = valid[ii] & valid[jj]
    state = np.stack([x, y, vx, vy], axis=1)  # (N, 4, F): one gather per side instead of four
    rel = state[jj]
    rel -= state[ii]  # (dx, dy, dvx, dvy) of j relative to i
    dx, dy, dvx, dvy = rel[:, 0], rel[:, 1], rel[:, 2], rel[:, 3]
    # closest approach within the horizon, t = clip(-(d . dv) / max(|dv|^2, 1e-12), 0, horizon), and
    # |d + dv t|^2, computed in place (the same operations in the same order as written out)
    t_near = dx * dvx
    t_near += dy * dvy
    np.negative(t_near, out=t_near)
    dv2 = dvx * dvx
    dv2 += dvy * dvy
    np.maximum(dv2, 1e-12, out=dv2)
    t_near /= dv2
    np.clip(t_near, 0.0, horizon, out=t_near)
    cx = dvx * t_near
    cx += dx
    cy = dvy * t_near
    cy += dy
    cx *= cx
    cy *= cy
    cx += cy
    r = (reach[ii] + reach[jj])[:, None]
    ok &= cx <= r * r * (1.0 + 1e-9) + 1e-9
    p, f = np.nonzero(ok)
    if p.size == 0:
        return ttc
    a, b = ii[p], jj[p]
    side = parallel_sideswipe(x[a, f], y[a, f], psi[a, f], width[a], x[b, f], y[b, f], psi[b, f],
                              width[b], cfg.parallel_heading_deg)
    p, f, a, b = rows[p[~side]], f[~side], a[~side], b[~side]
    ttc[p, f] = ttc_boxes(x[a, f], y[a, f], psi[a, f], length[a], width[a], vx[a, f], vy[a, f],
                          x[b, f], y[b, f], psi[b, f], length[b], width[b], vx[b, f], vy[b, f],
                          horizon=horizon)
    return ttc


def pair_min_ttc(tracks: WindowTracks, i: np.ndarray, j: np.ndarray, cfg: ConflictConfig) -> np.ndarray:
    """(P,) min over future frames of the pair's TTC, sideswipe frames excluded, inf above the horizon."""
    ttc = pair_frame_ttc(tracks, i, j, cfg)
    return ttc.min(axis=1) if ttc.shape[1] else np.full(i.shape, np.inf)


PET_PAIR_BLOCK = 256  # pairs whose T x T frame grids are examined at once (bounds memory)


def pair_pet(tracks: WindowTracks, i: np.ndarray, j: np.ndarray) -> np.ndarray:
    """(P,) observed PET (s) over all window frames: min |a - b| dt with box_i(a) overlapping box_j(b).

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


def decide(tracks: WindowTracks, i, j, ttc: np.ndarray, pet_of, cfg: ConflictConfig) -> ConflictResult:
    """Pick the deciding pair from per-pair TTC and a PET function (shared by fast and reference)."""
    if i.size == 0:
        return ConflictResult(False, None, math.inf, math.inf)
    cand = np.flatnonzero((ttc >= 0) & (ttc <= cfg.ttc_max_s))
    pet = np.full(i.shape, np.inf)
    if cand.size:
        pet[cand] = pet_of(i[cand], j[cand])
    conflict = cand[(pet[cand] >= 0) & (pet[cand] <= cfg.pet_max_s)]
    ids = tracks.agent_ids
    if conflict.size:
        k = conflict[np.lexsort((pet[conflict], ttc[conflict]))[0]]
        agents = tuple(sorted(set(i[conflict].tolist()) | set(j[conflict].tolist())))
        return ConflictResult(True, (ids[i[k]], ids[j[k]]), float(ttc[k]), float(pet[k]), agents)
    if not np.isfinite(ttc).any():
        return ConflictResult(False, None, math.inf, math.inf)
    k = int(np.argmin(ttc))
    pet_k = pet[k] if k in set(cand.tolist()) else float(pet_of(i[k:k + 1], j[k:k + 1])[0])
    return ConflictResult(False, (ids[i[k]], ids[j[k]]), float(ttc[k]), float(pet_k))


def label_window(tracks: WindowTracks, cfg: ConflictConfig | None = None) -> ConflictResult:
    """Conflict label of one window (vectorised over pairs and frames)."""
    cfg = cfg or ConflictConfig()
    i, j = vehicle_pairs(tracks, cfg)
    ttc = pair_min_ttc(tracks, i, j, cfg)
    return decide(tracks, i, j, ttc, lambda a, b: pair_pet(tracks, a, b), cfg)
