"""Predicted-future surrogate safety measures: the FLUID conflict rule applied to the K predicted
joint futures, weighted by their probabilities (numpy only; the service's decoder calls it).

The seed paper keeps its trajectories only for "consistency checks"; here they carry weight.
Mode k of a scene is one joint future of every agent. Each agent's predicted positions give its
velocity by finite differences (the first step from its last observed position) and its heading
from that velocity (kept from the previous step while it moves slower than `MIN_HEADING_SPEED`).
On every mode, exactly the label's rule (`risk_labels.conflict_rule`) is evaluated: box TTC at
each future frame, observed PET over history + predicted future, parallel sideswipes excluded.
All modes and pairs are one vectorised problem: the agents of mode k are rows k*n .. k*n + n - 1
of one expanded track set and pairs are formed within a mode only.

Measures (per segment; p_k = probability of mode k):
- `conflict_probability` = sum_k p_k [some vehicle pair conflicts in mode k];
- `inv_ttc` = sum_k p_k max over pairs of 1 / max(TTC_k, MIN_TTC_S) (0 when no pair closes);
- per agent, the probability of being in a conflicting pair; per pair the same, its expected
  1/TTC and the time of its smallest TTC, which explain a score (`FutureSSM.best_pair`).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from model.future_kernels import expand_tracks, segment_measures
from risk_labels.conflict_rule import ConflictConfig, WindowTracks, pair_frame_ttc, pair_pet

MIN_HEADING_SPEED = 0.5  # m/s, below this a predicted step keeps the previous heading
MIN_TTC_S = 0.1  # s, 1/TTC is capped at 1 / MIN_TTC_S (touching boxes would give inf)
FUTURE_TTC_HORIZON_S = 4.0  # s, predicted TTC above this counts as no closing (the rule needs <= 2 s)
FUTURE_CONFLICTS = ConflictConfig(ttc_horizon_s=FUTURE_TTC_HORIZON_S)
"""The label's rule with a shorter TTC horizon: the same conflicts (TTC <= 2 s decides), a tighter
pair cull, and 1/TTC below 0.25 1/s read as 0."""


@dataclasses.dataclass(frozen=True)
class FutureSSM:
    """Predicted-future measures of one segment (agent indices into the segment's agents)."""

    conflict_probability: float
    inv_ttc: float  # 1/s
    agent_conflict: np.ndarray  # (n,) probability of being in a conflicting pair
    pair_a: np.ndarray  # (P,) vehicle pairs (a < b) among the real agents, segment indices
    pair_b: np.ndarray  # (P,)
    pair_conflict: np.ndarray  # (P,) probability that the pair conflicts
    pair_inv_ttc: np.ndarray  # (P,) expected 1 / max(TTC, MIN_TTC_S), 1/s
    pair_peak_t_s: np.ndarray  # (P,) s after the last history frame of the pair's smallest TTC in its
    # likeliest conflicting mode (else its likeliest closing mode); NaN when it never closes

    def best_pair(self, involving: int | None = None) -> int | None:
        """Index of the pair that explains the score (most likely to conflict, then the highest
        expected 1/TTC), optionally among pairs with agent `involving`; None when none closes."""
        sel = np.arange(self.pair_a.size)
        if involving is not None:
            sel = sel[(self.pair_a == involving) | (self.pair_b == involving)]
        sel = sel[self.pair_inv_ttc[sel] > 0]
        if sel.size == 0:
            return None
        return int(sel[np.lexsort((-self.pair_inv_ttc[sel], -self.pair_conflict[sel]))[0]])


def future_ssm(segment, future_xy: np.ndarray, probs: np.ndarray, real: np.ndarray, dt: float,
               cfg: ConflictConfig | None = None) -> FutureSSM:
    """The measures of one segment from its K predicted futures (see the module docstring).

    `future_xy` (n, K, F, 2) in the input frame, `probs` (K,) mode probabilities, `real` (n,) the
    agents present at the last history frame (only they are predicted and paired).
    """
    return future_ssm_batch([(segment, future_xy, probs, real)], dt, cfg)[0]


def _empty(n_seg: int) -> FutureSSM:
    e_i, e_f = np.zeros(0, np.int64), np.zeros(0)
    return FutureSSM(0.0, 0.0, np.zeros(n_seg), e_i, e_i, e_f, e_f, e_f)


_TRIU: dict[int, tuple[np.ndarray, np.ndarray]] = {}


def _triu(n: int) -> tuple[np.ndarray, np.ndarray]:
    """np.triu_indices(n, k=1) as int64, cached (the same few sizes come back every batch)."""
    if n not in _TRIU:
        a, b = np.triu_indices(n, k=1)
        _TRIU[n] = (a.astype(np.int64), b.astype(np.int64))
    return _TRIU[n]


def _batch_tracks(segments, futures, agents_of, dt: float) -> WindowTracks:
    """History + every mode's predicted future of the given agents of all segments, as one track set.

    Agent-major rows: agent g (the g-th selected agent over all segments, in order) in mode k is
    row g * K + k. The same states as the per-segment stacking it replaced (mode-major rows,
    `tests/fast_path_reference.expanded_tracks`):
    only the row order differs, which the per-row kernels do not see. Ids and types are left
    empty (the kernels use neither).
    """
    def gather(name: str, dtype=np.float64) -> np.ndarray:  # the selected agents' rows, all segments
        return np.concatenate([np.asarray(getattr(seg, name), dtype=dtype)[ag]
                               for seg, ag in zip(segments, agents_of, strict=True)])

    hist = {name: gather(name) for name in ("x", "y", "vx", "vy", "heading")}
    hvalid = gather("valid", bool)
    size = {name: gather(name) for name in ("length", "width")}
    xy = np.concatenate([np.asarray(fut, dtype=np.float64)[ag]
                         for fut, ag in zip(futures, agents_of, strict=True)])  # (G, K, F, 2)
    k_modes = xy.shape[1]
    rows = xy.shape[0] * k_modes
    t = expand_tracks(hist, hvalid, xy, dt, MIN_HEADING_SPEED)  # compiled (oracle: fast_path_reference)
    return WindowTracks(
        agent_ids=[""] * rows, agent_types=[""] * rows,
        length=np.repeat(size["length"], k_modes), width=np.repeat(size["width"], k_modes),
        x=t["x"], y=t["y"], vx=t["vx"], vy=t["vy"], psi=t["psi"], valid=t["valid"],
        n_history=hvalid.shape[1], dt=dt,
    )


def future_ssm_batch(items, dt: float, cfg: ConflictConfig | None = None) -> list[FutureSSM]:
    """`future_ssm` of many segments [(segment, future_xy, probs, real), ...] in one vectorised pass:
    their expanded tracks are stacked, so the TTC and PET kernels run once per batch."""
    cfg = cfg or FUTURE_CONFLICTS
    sizes = [np.asarray(probs).size for _seg, _fut, probs, _real in items]
    if len(set(sizes)) > 1:  # rows are agent * K + mode: one pass per number of modes
        merged: list[FutureSSM | None] = [None] * len(items)
        for k_modes in sorted(set(sizes)):
            idx = [s for s, k in enumerate(sizes) if k == k_modes]
            for s, m in zip(idx, future_ssm_batch([items[s] for s in idx], dt, cfg), strict=True):
                merged[s] = m
        return merged  # type: ignore[return-value]
    out: list[FutureSSM | None] = [None] * len(items)
    segments, futures, agents_of, jobs, rows_a, rows_b = [], [], [], [], [], []
    offset = 0  # selected agents so far
    for s, (segment, future_xy, probs, real) in enumerate(items):
        n_seg = len(segment.agent_ids)
        agents = np.flatnonzero(np.asarray(real, dtype=bool))
        probs = np.asarray(probs, dtype=np.float64)
        types = segment.agent_types
        veh = np.flatnonzero([types[a] in cfg.vehicle_types for a in agents.tolist()])
        if agents.size < 2 or veh.size < 2:
            out[s] = _empty(n_seg)
            continue
        k_modes = probs.size
        a, b = _triu(veh.size)
        a, b = veh[a], veh[b]
        modes = np.arange(k_modes)[:, None]  # pair-modes mode-major, as `mode_pairs`
        rows_a.append(((offset + a)[None, :] * k_modes + modes).reshape(-1))
        rows_b.append(((offset + b)[None, :] * k_modes + modes).reshape(-1))
        segments.append(segment)
        futures.append(future_xy)
        agents_of.append(agents)
        jobs.append((s, n_seg, agents, probs, a, b))
        offset += agents.size
    if not jobs:
        return out  # type: ignore[return-value]
    tracks = _batch_tracks(segments, futures, agents_of, dt)
    rows_a_all, rows_b_all = np.concatenate(rows_a), np.concatenate(rows_b)
    ttc = pair_frame_ttc(tracks, rows_a_all, rows_b_all, cfg)  # (sum of K P, F)
    min_ttc = ttc.min(axis=1)
    cand = np.flatnonzero((min_ttc >= 0) & (min_ttc <= cfg.ttc_max_s))
    conflict = np.zeros(min_ttc.shape, bool)
    if cand.size:
        pet = pair_pet(tracks, rows_a_all[cand], rows_b_all[cand])
        conflict[cand] = (pet >= 0) & (pet <= cfg.pet_max_s)
    start = 0
    for s, n_seg, agents, probs, a, b in jobs:
        stop = start + a.size * probs.size
        out[s] = _segment_measures(n_seg, agents, probs, a, b, ttc[start:stop], min_ttc[start:stop],
                                   conflict[start:stop], dt)
        start = stop
    return out  # type: ignore[return-value]


def _segment_measures(n_seg, agents, probs, a, b, ttc, min_ttc, conflict, dt) -> FutureSSM:
    """One segment's measures from its pair-mode TTC (K P, F) and conflict flags (mode-major), in a
    compiled loop (`future_kernels.segment_measures`; its numpy form is
    `tests/fast_path_reference.segment_measures_reference`)."""
    (conflict_probability, inv_ttc, agent_conflict, pair_a, pair_b, pair_conflict, pair_inv_ttc,
     peak) = segment_measures(n_seg, agents, probs, a, b, ttc, min_ttc, conflict, dt, MIN_TTC_S)
    return FutureSSM(
        conflict_probability=conflict_probability, inv_ttc=inv_ttc, agent_conflict=agent_conflict,
        pair_a=pair_a, pair_b=pair_b, pair_conflict=pair_conflict, pair_inv_ttc=pair_inv_ttc,
        pair_peak_t_s=peak,
    )
