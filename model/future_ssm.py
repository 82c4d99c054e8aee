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


def predicted_states(xy: np.ndarray, last_xy: np.ndarray, last_psi: np.ndarray, dt: float):
    """(vx, vy, psi) (n, K, F) of predicted positions xy (n, K, F, 2) after the last observed state."""
    prev = np.concatenate([np.broadcast_to(last_xy[:, None, None, :], xy[:, :, :1].shape), xy[:, :, :-1]], 2)
    v = (xy - prev) / dt
    speed = np.hypot(v[..., 0], v[..., 1])
    moving = speed >= MIN_HEADING_SPEED
    psi = np.where(moving, np.arctan2(v[..., 1], v[..., 0]), np.nan)
    # carry the last moving heading forward (the observed heading before the first one)
    f = psi.shape[-1]
    idx = np.where(moving, np.arange(f), -1)
    idx = np.maximum.accumulate(idx, axis=-1)
    start = np.broadcast_to(last_psi[:, None, None], psi.shape[:-1] + (1,))
    filled = np.take_along_axis(np.concatenate([start, np.nan_to_num(psi)], -1), idx + 1, axis=-1)
    return v[..., 0], v[..., 1], filled


def expanded_tracks(segment, future_xy: np.ndarray, agents: np.ndarray, dt: float) -> WindowTracks:
    """History + mode-k future of `agents` (indices into the segment) for every mode, stacked.

    future_xy (n_seg, K, F, 2) in the input frame; rows k * len(agents) + a of the result.
    """
    agents = np.asarray(agents, dtype=np.int64)
    n, k_modes = agents.size, future_xy.shape[1]
    hx, hy = np.asarray(segment.x)[agents], np.asarray(segment.y)[agents]
    hvx, hvy = np.asarray(segment.vx)[agents], np.asarray(segment.vy)[agents]
    hpsi, hvalid = np.asarray(segment.heading)[agents], np.asarray(segment.valid, bool)[agents]
    xy = np.asarray(future_xy, dtype=np.float64)[agents]  # (n, K, F, 2)
    last = hvalid.shape[1] - 1
    vx, vy, psi = predicted_states(xy, np.stack([hx[:, last], hy[:, last]], -1), hpsi[:, last], dt)

    def stack(hist: np.ndarray, fut: np.ndarray) -> np.ndarray:  # (n, H), (n, K, F) -> (K n, H + F)
        h = np.broadcast_to(hist[None], (k_modes,) + hist.shape)
        return np.concatenate([h, fut.transpose(1, 0, 2)], axis=2).reshape(k_modes * n, -1)

    f = xy.shape[2]
    types = [segment.agent_types[a] for a in agents.tolist()]
    return WindowTracks(
        agent_ids=[f"{k}:{a}" for k in range(k_modes) for a in agents.tolist()],
        agent_types=types * k_modes,
        length=np.tile(np.asarray(segment.length, dtype=np.float64)[agents], k_modes),
        width=np.tile(np.asarray(segment.width, dtype=np.float64)[agents], k_modes),
        x=stack(hx, xy[..., 0]), y=stack(hy, xy[..., 1]), vx=stack(hvx, vx), vy=stack(hvy, vy),
        psi=stack(hpsi, psi), valid=stack(hvalid, np.ones((n, k_modes, f), bool)),
        n_history=hvalid.shape[1], dt=dt,
    )


def mode_pairs(types: list[str], n: int, k_modes: int, cfg: ConflictConfig):
    """Vehicle pairs (a < b, (P,) indices among the n agents) and, mode-major over K modes, each
    pair-mode's mode (P K,) and rows in the expanded tracks (P K,)."""
    veh = np.flatnonzero([t in cfg.vehicle_types for t in types[:n]])
    a, b = np.triu_indices(veh.size, k=1)
    a, b = veh[a], veh[b]
    k = np.repeat(np.arange(k_modes), a.size)
    return a, b, k, np.tile(a, k_modes) + k * n, np.tile(b, k_modes) + k * n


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


def _concat_tracks(parts: list[WindowTracks], dt: float) -> WindowTracks:
    def cat(name):
        return np.concatenate([np.asarray(getattr(t, name)) for t in parts], axis=0)

    return WindowTracks(
        agent_ids=[i for t in parts for i in t.agent_ids],
        agent_types=[i for t in parts for i in t.agent_types],
        length=cat("length"), width=cat("width"), x=cat("x"), y=cat("y"), vx=cat("vx"), vy=cat("vy"),
        psi=cat("psi"), valid=cat("valid"), n_history=parts[0].n_history, dt=dt)


def future_ssm_batch(items, dt: float, cfg: ConflictConfig | None = None) -> list[FutureSSM]:
    """`future_ssm` of many segments [(segment, future_xy, probs, real), ...] in one vectorised pass:
    their expanded tracks are stacked, so the TTC and PET kernels run once per batch."""
    cfg = cfg or FUTURE_CONFLICTS
    out: list[FutureSSM | None] = [None] * len(items)
    parts, jobs, offset = [], [], 0
    for s, (segment, future_xy, probs, real) in enumerate(items):
        n_seg = len(segment.agent_ids)
        agents = np.flatnonzero(np.asarray(real, dtype=bool))
        probs = np.asarray(probs, dtype=np.float64)
        if agents.size < 2:
            out[s] = _empty(n_seg)
            continue
        tracks = expanded_tracks(segment, future_xy, agents, dt)
        a, b, mode, rows_a, rows_b = mode_pairs(tracks.agent_types, agents.size, probs.size, cfg)
        if a.size == 0:
            out[s] = _empty(n_seg)
            continue
        parts.append(tracks)
        jobs.append((s, n_seg, agents, probs, a, b, mode, rows_a + offset, rows_b + offset))
        offset += len(tracks.agent_ids)
    if not jobs:
        return out  # type: ignore[return-value]
    tracks = _concat_tracks(parts, dt)
    rows_a = np.concatenate([j[7] for j in jobs])
    rows_b = np.concatenate([j[8] for j in jobs])
    ttc = pair_frame_ttc(tracks, rows_a, rows_b, cfg)  # (sum of K P, F)
    min_ttc = ttc.min(axis=1)
    cand = np.flatnonzero((min_ttc >= 0) & (min_ttc <= cfg.ttc_max_s))
    conflict = np.zeros(min_ttc.shape, bool)
    if cand.size:
        pet = pair_pet(tracks, rows_a[cand], rows_b[cand])
        conflict[cand] = (pet >= 0) & (pet <= cfg.pet_max_s)
    start = 0
    for s, n_seg, agents, probs, a, b, _mode, ra, _rb in jobs:
        stop = start + ra.size
        out[s] = _segment_measures(n_seg, agents, probs, a, b, ttc[start:stop], min_ttc[start:stop],
                                   conflict[start:stop], dt)
        start = stop
    return out  # type: ignore[return-value]


def _segment_measures(n_seg, agents, probs, a, b, ttc, min_ttc, conflict, dt) -> FutureSSM:
    """One segment's measures from its pair-mode TTC (K P, F) and conflict flags (mode-major)."""
    k_modes, n_pairs = probs.size, a.size
    conflict_km = conflict.reshape(k_modes, n_pairs)
    inv = np.where(np.isfinite(min_ttc), 1.0 / np.maximum(min_ttc, MIN_TTC_S), 0.0)
    inv_km = inv.reshape(k_modes, n_pairs)
    mode_conflict = conflict_km.any(1)
    agent_conflict = np.zeros(n_seg)
    for k in np.flatnonzero(mode_conflict):
        members = np.unique(np.concatenate([a[conflict_km[k]], b[conflict_km[k]]]))
        agent_conflict[agents[members]] += probs[k]
    # each pair's explaining mode: likeliest conflicting one, else likeliest closing one
    closing = np.isfinite(min_ttc.reshape(k_modes, n_pairs))
    weight = np.where(conflict_km, probs[:, None] + 1.0, np.where(closing, probs[:, None], -1.0))
    best_mode = np.argmax(weight, axis=0)  # (P,)
    best_rows = best_mode * n_pairs + np.arange(n_pairs)
    peak = (np.argmin(ttc[best_rows], axis=1) + 1) * dt
    peak = np.where(closing[best_mode, np.arange(n_pairs)], peak, np.nan)
    return FutureSSM(
        conflict_probability=float(probs[mode_conflict].sum()),
        inv_ttc=float((probs * inv_km.max(1)).sum()),
        agent_conflict=agent_conflict,
        pair_a=agents[a], pair_b=agents[b],
        pair_conflict=(probs[:, None] * conflict_km).sum(0),
        pair_inv_ttc=(probs[:, None] * inv_km).sum(0),
        pair_peak_t_s=peak.astype(np.float64),
    )
