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

from risk_labels import pair_kernels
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


def pair_frame_ttc(tracks: WindowTracks, i: np.ndarray, j: np.ndarray, cfg: ConflictConfig) -> np.ndarray:
    """(P, F) TTC of each pair at each future frame (s), inf where not computed: a frame where either
    is unobserved, a parallel sideswipe, or centres that cannot come within the two circumradii.

    Per (pair, frame): both observed, the centres' closest approach within the horizon (constant
    relative velocity) no further apart than the two circumradii (a necessary condition for the
    boxes to touch), not a sideswipe, then the exact box TTC; a compiled loop
    (`risk_labels.pair_kernels`) that stops at the first failed test.
    """
    return pair_kernels.pair_frame_ttc(tracks.x, tracks.y, tracks.vx, tracks.vy, tracks.psi, tracks.valid,
                                       tracks.length, tracks.width, i, j, tracks.n_history,
                                       cfg.ttc_horizon_s, cfg.parallel_heading_deg)


def pair_min_ttc(tracks: WindowTracks, i: np.ndarray, j: np.ndarray, cfg: ConflictConfig) -> np.ndarray:
    """(P,) min over future frames of the pair's TTC, sideswipe frames excluded, inf above the horizon."""
    ttc = pair_frame_ttc(tracks, i, j, cfg)
    return ttc.min(axis=1) if ttc.shape[1] else np.full(i.shape, np.inf)


def pair_pet(tracks: WindowTracks, i: np.ndarray, j: np.ndarray) -> np.ndarray:
    """(P,) observed PET (s) over all window frames: min |a - b| dt with box_i(a) overlapping box_j(b).

    Frame pairs whose centres are further apart than the two half-diagonals (which never hold an
    overlap) are skipped before the separating-axis test (compiled loop, `risk_labels.pair_kernels`).
    """
    return pair_kernels.pair_pet(tracks.x, tracks.y, tracks.psi, tracks.valid, tracks.length, tracks.width,
                                 i, j, tracks.dt)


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
