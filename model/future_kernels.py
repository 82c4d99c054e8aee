"""Compiled (numba) forms of the predicted-future track set that `model.future_ssm` scores (each
selected agent's history followed by its predicted states, once per mode) and of the per-segment
measures it takes from the pairs' TTC and conflict flags.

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

from risk_labels.jit import compiled, inlined


@compiled(release_gil=False)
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


@compiled(release_gil=False)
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


PAIRWISE_BLOCK = 128  # numpy's PW_BLOCKSIZE: its float sums add blocks of this many with 8 partial sums


@inlined
def _block_sum(a, start, n):
    """numpy's pairwise_sum of n <= PAIRWISE_BLOCK values: in order below 8, else 8 partial sums."""
    if n < 8:
        res = 0.0
        for i in range(start, start + n):
            res += a[i]
        return res
    r0, r1, r2, r3 = a[start], a[start + 1], a[start + 2], a[start + 3]
    r4, r5, r6, r7 = a[start + 4], a[start + 5], a[start + 6], a[start + 7]
    i = 8
    while i < n - n % 8:
        j = start + i
        r0, r1, r2, r3 = r0 + a[j], r1 + a[j + 1], r2 + a[j + 2], r3 + a[j + 3]
        r4, r5, r6, r7 = r4 + a[j + 4], r5 + a[j + 5], r6 + a[j + 6], r7 + a[j + 7]
        i += 8
    res = ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))
    for j in range(start + i, start + n):
        res += a[j]
    return res


@compiled(release_gil=False)
def pairwise_sum(a, start, n):
    """np.sum(a[start:start + n]) for float64 a, added as numpy adds: `_block_sum` up to
    PAIRWISE_BLOCK values, above that the sum of two halves (each a multiple of 8 long where it
    can be), halved again as numpy's recursion halves them. Evaluated with an explicit stack: a
    recursive compiled function crashes when numba loads it from its disk cache."""
    if n <= PAIRWISE_BLOCK:
        return _block_sum(a, start, n)
    depth = 256  # each level halves n: far more than any array's levels
    t_start, t_n = np.empty(depth, np.int64), np.empty(depth, np.int64)
    t_join = np.empty(depth, np.bool_)
    values = np.empty(depth)
    top, n_values = 1, 0
    t_start[0], t_n[0], t_join[0] = start, n, False
    while top:
        top -= 1
        s, m, join = t_start[top], t_n[top], t_join[top]
        if join:  # both halves are summed: left + right, as the recursion returns them
            n_values -= 1
            values[n_values - 1] = values[n_values - 1] + values[n_values]
        elif m <= PAIRWISE_BLOCK:
            values[n_values] = _block_sum(a, s, m)
            n_values += 1
        else:
            half = m // 2
            half -= half % 8
            t_start[top], t_n[top], t_join[top] = s, m, True  # after both halves
            t_start[top + 1], t_n[top + 1], t_join[top + 1] = s + half, m - half, False
            t_start[top + 2], t_n[top + 2], t_join[top + 2] = s, half, False  # the left half first
            top += 3
    return values[0]


@compiled(release_gil=False)
def _measures_loop(n_seg, agents, probs, a, b, ttc, min_ttc, conflict, dt, min_ttc_s):
    """`future_ssm._segment_measures`' arithmetic, element by element in numpy's order: sums over
    modes (axis 0 of the (K, P) grids) in order, as numpy adds row after row, except for a single
    pair, where numpy's reduction runs along the modes and adds pairwise (`pairwise_sum`, as the
    whole-array sums); the first maximum / minimum as argmax / argmin take it (a NaN first)."""
    k_n, p_n, a_n = probs.size, a.size, agents.size
    for q in range(a_n):  # the loops below index without bounds checks
        if agents[q] < 0 or agents[q] >= n_seg:
            raise IndexError("segment_measures: an agent index lies outside the segment")
    for p in range(p_n):
        if a[p] < 0 or a[p] >= a_n or b[p] < 0 or b[p] >= a_n:
            raise IndexError("segment_measures: a pair names an agent outside `agents`")
    inv = np.empty(k_n * p_n)
    mode_conflict = np.zeros(k_n, np.bool_)
    for r in range(k_n * p_n):
        m = min_ttc[r]
        inv[r] = 1.0 / (m if m > min_ttc_s else min_ttc_s) if np.isfinite(m) else 0.0
        if conflict[r]:
            mode_conflict[r // p_n] = True
    agent_conflict = np.zeros(n_seg)
    if mode_conflict.any():
        in_mode = np.zeros((k_n, a_n), np.bool_)
        for r in range(k_n * p_n):
            if conflict[r]:
                in_mode[r // p_n, a[r % p_n]] = True
                in_mode[r // p_n, b[r % p_n]] = True
        total = np.zeros(a_n)
        for k in range(k_n):
            if mode_conflict[k]:
                for q in range(a_n):
                    if in_mode[k, q]:
                        total[q] += probs[k]
        for q in range(a_n):
            agent_conflict[agents[q]] = total[q]
    pair_conflict, pair_inv, peak = np.empty(p_n), np.empty(p_n), np.empty(p_n)
    c_terms, i_terms = np.empty(k_n), np.empty(k_n)
    for p in range(p_n):
        best, best_w, best_nan = 0, -math.inf, False
        acc_c = acc_i = 0.0
        for k in range(k_n):
            r = k * p_n + p
            closing = np.isfinite(min_ttc[r])
            w = probs[k] + 1.0 if conflict[r] else (probs[k] if closing else -1.0)
            if not best_nan and (w != w or w > best_w or k == 0):  # np.argmax: the first largest or NaN
                best, best_w, best_nan = k, w, w != w
            c_terms[k], i_terms[k] = probs[k] * (1.0 if conflict[r] else 0.0), probs[k] * inv[r]
            acc_c, acc_i = (c_terms[k], i_terms[k]) if k == 0 else (acc_c + c_terms[k], acc_i + i_terms[k])
        if p_n == 1:  # a (K, 1) grid: numpy's sum over modes runs along the contiguous axis, pairwise
            acc_c, acc_i = pairwise_sum(c_terms, 0, k_n), pairwise_sum(i_terms, 0, k_n)
        pair_conflict[p], pair_inv[p] = acc_c, acc_i
        r = best * p_n + p
        if np.isfinite(min_ttc[r]):
            arg, least = 0, ttc[r, 0]
            for f in range(ttc.shape[1]):  # np.argmin: the first smallest, or the first NaN
                v = ttc[r, f]
                if v != v:
                    arg = f
                    break
                if v < least:
                    arg, least = f, v
            peak[p] = (arg + 1) * dt
        else:
            peak[p] = math.nan
    chosen = np.empty(k_n)
    n_chosen = 0
    for k in range(k_n):
        if mode_conflict[k]:
            chosen[n_chosen] = probs[k]
            n_chosen += 1
    weighted_max = np.empty(k_n)
    for k in range(k_n):
        top = inv[k * p_n]
        for p in range(1, p_n):
            top = top if top >= inv[k * p_n + p] else inv[k * p_n + p]
        weighted_max[k] = probs[k] * top
    return (pairwise_sum(chosen, 0, n_chosen), pairwise_sum(weighted_max, 0, k_n), agent_conflict,
            agents[a], agents[b], pair_conflict, pair_inv, peak)


def segment_measures(n_seg: int, agents: np.ndarray, probs: np.ndarray, a: np.ndarray, b: np.ndarray,
                     ttc: np.ndarray, min_ttc: np.ndarray, conflict: np.ndarray, dt: float, min_ttc_s: float):
    """One segment's predicted-future measures (`future_ssm._segment_measures`, whose numpy form is
    kept in tests/fast_path_reference.py): (conflict probability, expected max 1/TTC, per-agent
    conflict probability, pair agents a and b, per-pair conflict probability, expected 1/TTC and
    peak time). `agents` (A,) the paired agents' indices in the segment, `probs` (K,), `a`, `b`
    (P >= 1,) indices into `agents`, `ttc` (K P, F) mode-major, `min_ttc` and `conflict` (K P,)."""
    k_n, p_n = np.asarray(probs).size, np.asarray(a).size
    ttc = np.ascontiguousarray(ttc, dtype=np.float64)
    if k_n < 1 or p_n < 1 or ttc.ndim != 2 or ttc.shape[0] != k_n * p_n or ttc.shape[1] < 1 or (
            np.shape(min_ttc) != (k_n * p_n,) or np.shape(conflict) != (k_n * p_n,) or np.shape(b) != (p_n,)):
        raise ValueError(f"segment_measures: {k_n} modes and {p_n} pairs, ttc {ttc.shape}, min_ttc "
                         f"{np.shape(min_ttc)}, conflict {np.shape(conflict)}, b {np.shape(b)}")
    agents, a, b = (np.ascontiguousarray(v, dtype=np.int64) for v in (agents, a, b))
    probs, min_ttc = (np.ascontiguousarray(v, dtype=np.float64) for v in (probs, min_ttc))
    return _measures_loop(int(n_seg), agents, probs, a, b, ttc, min_ttc,
                          np.ascontiguousarray(conflict, dtype=np.bool_), float(dt), float(min_ttc_s))


def warm_up() -> None:
    """Compile (or load from the disk cache) the loops now, so that no request pays for them."""
    one = np.zeros((1, 2))
    expand_tracks({n: one for n in ("x", "y", "vx", "vy", "heading")}, np.ones((1, 2), bool),
                  np.ones((1, 1, 3, 2)), 0.1, 0.5)
    segment_measures(2, np.arange(2), np.ones(1), np.zeros(1, np.int64), np.ones(1, np.int64),
                     np.ones((1, 2)), np.ones(1), np.ones(1, bool), 0.1, 0.1)
