"""PODAR (Chen et al., Tsinghua), reimplemented to follow the official PODAR_v0.0.2 code step
for step, its "moving away" branch included (DESIGN.md section 3).

For an ego e and an object o of the same group (frame):

1. Both are predicted with constant acceleration `a` and yaw rate `w` (0 when not given) at the
   K = 41 times t_k = linspace(0, horizon_s, K), by the official recurrence:
   v_k = max(v + a t_k, 0); phi_k = phi + w t_k, except that every step with v_k = 0 gets
   phi_{k0 - 1}, k0 = the first such step (heading frozen once stopped; for an agent already
   stopped at t = 0, k0 = 0 and the official index -1 picks the last step's phi + w t_K, a quirk
   kept on purpose); x_{k+1} = x_k + (v_k dt + a dt^2 / 2) cos(phi_k), likewise y with sin (so
   after stopping under a < 0 an agent creeps back by |a| dt^2 / 2 per step, as officially).
   With INTERACTION's a = w = 0 all of this is plain constant velocity.
2. At each step k: d_k = distance between the predicted oriented boxes (0 when they overlap);
   dv_k = max over the ego's front and rear bumper centres (centre +- length/2 along its
   heading) of (v_o - v_e) . u, u = unit vector from the object's rear bumper centre to that
   ego bumper centre (norm + 1e-5); |v|_k = v_e + v_o (speeds); v'_k = 0.7 dv_k + 0.3 |v|_k;
   damage_k = 0.05 (m_e s_e + m_o s_o) v'_k |v'_k| (tonnes, sensitivity by type);
   risk_k = damage_k (exp(-1.94 d_k) exp(-1.04 t_k)).
3. Pair risk: max_k risk_k if some computed risk_k >= 0; otherwise ("the object is moving far
   away") max_k damage_k (2 - exp(-1.94 d_k) exp(-1.04 t_k)) 0.1, which is < 0. As officially,
   the test is on the floating-point products: beyond ~380 m a negative damage times an
   underflowed exponential is -0.0, which passes ">= 0", so such a pair scores 0 (reported as
   +0.0), not the negative branch.
4. Agent risk = max over the objects of its group (0 with none); negative when every object
   takes the moving-away branch.

With these readings the three reference values of the official code are reproduced (tests).

`podar` culls pairs exactly: from cheap per-step bounds (speed sums, centre distance minus
circumscribed / inscribed radii) it bounds each pair's risk, and skips a pair whose upper bound
is below a lower bound of the ego's maximum (see `_chunk_podar`), so the result is the same
maximum as evaluating every pair; there is no distance cut-off.
`podar_reference` (risk_labels/reference.py) is a plain loop over ego, object and step, the
oracle of the tests.
"""

from __future__ import annotations

import numpy as np

from risk_labels.config import PodarConfig
from risk_labels.geometry import (
    _distance_cs,
    same_group_pairs,
)
from risk_labels.types import AgentStates

BUMPER_NORM_EPS = 1e-5  # m, added to the bumper-to-bumper norm (as in the official code)
NEGATIVE_BRANCH_SCALE = 0.1  # factor of the all-negative branch
NEGATIVE_BRANCH_OFFSET = 2.0  # damage * (2 - exp(...)) in the all-negative branch
CULL_SLACK = 1e-9  # relative slack on the culling bounds (rounding of the bounds themselves)
UNDERFLOW_MARGIN = 1e-290  # |damage * closeness| below this may round to -0.0 at the exact closeness


def num_steps(cfg: PodarConfig) -> int:
    """Predicted states including t = 0 (41 for 4 s at 0.1 s)."""
    return int(round(cfg.horizon_s / cfg.step_s)) + 1


def _per_type(agent_type: np.ndarray, table: dict[str, float], name: str) -> np.ndarray:
    types = np.asarray(agent_type).astype(str)
    unique, inverse = np.unique(types, return_inverse=True)
    values = []
    for t in unique:
        if t not in table:
            known = ", ".join(sorted(table))
            raise ValueError(f"podar.{name}: no value for agent type {t!r} (known: {known})")
        values.append(float(table[t]))
    return np.asarray(values, dtype=np.float64)[inverse.reshape(-1)]


def _optional(a, n: int) -> np.ndarray:
    return np.zeros(n) if a is None else np.asarray(a, dtype=np.float64)


def step_times(cfg: PodarConfig) -> np.ndarray:
    """(K,) prediction times t_k, s (the official linspace(0, 4, 41))."""
    return np.linspace(0.0, cfg.horizon_s, num_steps(cfg))


def predict_motion(states: AgentStates, cfg: PodarConfig) -> tuple[np.ndarray, ...]:
    """Predicted (x, y, speed, heading), each (N, K), by the official recurrence (module docstring)."""
    n, dt = states.n, cfg.step_s
    t = step_times(cfg)[None, :]
    a = _optional(states.accel, n)[:, None]
    w = _optional(states.yaw_rate, n)[:, None]
    v = np.maximum(np.hypot(states.vx, states.vy)[:, None] + a * t, 0.0)
    phi = np.asarray(states.psi, dtype=np.float64)[:, None] + w * t
    stopped = v == 0.0
    rows = np.flatnonzero(stopped.any(axis=1))
    if rows.size:
        k0 = stopped[rows].argmax(axis=1)
        frozen = phi[rows, k0 - 1]  # k0 = 0 -> index -1, the last step, as in the official code
        phi[rows] = np.where(stopped[rows], frozen[:, None], phi[rows])
    ds = v[:, :-1] * dt + 0.5 * a * dt ** 2
    # running sums from the start point in the official order: x_{k+1} = x_k + step_k
    x0 = np.asarray(states.x, dtype=np.float64)[:, None]
    y0 = np.asarray(states.y, dtype=np.float64)[:, None]
    x = np.cumsum(np.concatenate([x0, ds * np.cos(phi[:, :-1])], axis=1), axis=1)
    y = np.cumsum(np.concatenate([y0, ds * np.sin(phi[:, :-1])], axis=1), axis=1)
    return x, y, v, phi


class _Chunk:
    """Predicted states and per-agent constants of a contiguous run of whole groups."""

    def __init__(self, states: AgentStates, cfg: PodarConfig) -> None:
        self.x, self.y, self.v, self.phi = predict_motion(states, cfg)
        self.c, self.s = np.cos(self.phi), np.sin(self.phi)
        self.hl = 0.5 * np.asarray(states.length, dtype=np.float64)
        self.hw = 0.5 * np.asarray(states.width, dtype=np.float64)
        self.weight = (_per_type(states.agent_type, cfg.masses_t, "masses_t")
                       * _per_type(states.agent_type, cfg.sensitivity, "sensitivity"))
        self.time_factor = np.exp(-cfg.time_decay * step_times(cfg))


def _damage(ch: _Chunk, e: np.ndarray, o: np.ndarray, cfg: PodarConfig) -> np.ndarray:
    """(P, K) damage of ego e against object o at every predicted step."""
    ce, se, co, so = ch.c[e], ch.s[e], ch.c[o], ch.s[o]
    ve, vo = ch.v[e], ch.v[o]
    rvx, rvy = vo * co - ve * ce, vo * so - ve * se
    hle, hlo = ch.hl[e][:, None], ch.hl[o][:, None]
    rear_x, rear_y = ch.x[o] - hlo * co, ch.y[o] - hlo * so
    dv = None
    for sign in (1.0, -1.0):  # ego front, then rear bumper centre
        ux = ch.x[e] + sign * hle * ce - rear_x
        uy = ch.y[e] + sign * hle * se - rear_y
        proj = (rvx * ux + rvy * uy) / (np.hypot(ux, uy) + BUMPER_NORM_EPS)
        dv = proj if dv is None else np.maximum(dv, proj)
    vp = cfg.dv_weight * dv + cfg.speed_weight * (ve + vo)
    return cfg.damage_gain * (ch.weight[e] + ch.weight[o])[:, None] * vp * np.abs(vp)


def _pair_value(damage: np.ndarray, closeness: np.ndarray) -> np.ndarray:
    """Pair risk from (P, K) damage and closeness = exp(-a d) exp(-b t), with the official branch test."""
    risk = damage * closeness
    first = risk.max(axis=1)
    second = (damage * (NEGATIVE_BRANCH_OFFSET - closeness) * NEGATIVE_BRANCH_SCALE).max(axis=1)
    return np.where((risk >= 0.0).any(axis=1), first, second) + 0.0  # + 0.0 turns -0.0 into 0.0


def _pair_bounds(damage: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Lower and upper bounds of `_pair_value` when closeness is only known to lie in [lo, hi].

    A damage_k >= 0 makes the first branch certain. With every damage_k < 0 it is the second
    branch unless a product underflows to -0.0 (then the value is 0); that is ruled out only
    while every damage_k * lo_k stays clear of the underflow, otherwise the bounds take both in.
    """
    positive = (damage >= 0.0).any(axis=1)
    a, b = damage * lo, damage * hi
    first_lo, first_hi = np.minimum(a, b).max(axis=1), np.maximum(a, b).max(axis=1)
    a = damage * (NEGATIVE_BRANCH_OFFSET - lo) * NEGATIVE_BRANCH_SCALE
    b = damage * (NEGATIVE_BRANCH_OFFSET - hi) * NEGATIVE_BRANCH_SCALE
    second_lo, second_hi = np.minimum(a, b).max(axis=1), np.maximum(a, b).max(axis=1)
    may_underflow = ~positive & (damage * lo > -UNDERFLOW_MARGIN).any(axis=1)
    second_hi = np.where(may_underflow, 0.0, second_hi)
    return np.where(positive, first_lo, second_lo), np.where(positive, first_hi, second_hi)


def _box_distance(ch: _Chunk, e: np.ndarray, o: np.ndarray) -> np.ndarray:
    """(P, K) distance between the predicted boxes."""
    return _distance_cs(ch.x[o] - ch.x[e], ch.y[o] - ch.y[e], ch.c[e], ch.s[e], ch.hl[e][:, None],
                        ch.hw[e][:, None], ch.c[o], ch.s[o], ch.hl[o][:, None], ch.hw[o][:, None])


def _exact_values(ch: _Chunk, e: np.ndarray, o: np.ndarray, cfg: PodarConfig, damage=None) -> np.ndarray:
    if damage is None:
        damage = _damage(ch, e, o, cfg)
    closeness = np.exp(-cfg.distance_decay * _box_distance(ch, e, o)) * ch.time_factor
    return _pair_value(damage, closeness)


def _ordered_pairs(group: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    i, j = same_group_pairs(group)
    return np.concatenate([i, j]), np.concatenate([j, i])


def _chunk_slices(group_sorted: np.ndarray, chunk_pairs: int):
    """Contiguous slices of whole groups with about `chunk_pairs` ordered pairs each."""
    n = group_sorted.shape[0]
    if n == 0:
        return
    starts = np.flatnonzero(np.r_[True, group_sorted[1:] != group_sorted[:-1]])
    ends = np.r_[starts[1:], n]
    sizes = ends - starts
    cost = np.cumsum(sizes * (sizes - 1))
    begin, done = 0, 0
    while begin < len(starts):
        stop = int(np.searchsorted(cost, done + max(chunk_pairs, 1), side="right"))
        stop = max(stop, begin + 1)
        yield int(starts[begin]), int(ends[stop - 1])
        done = int(cost[stop - 1])
        begin = stop


def _sorted(states: AgentStates):
    order = np.argsort(np.asarray(states.group), kind="stable")
    return order, states.take(order)


def _segment_max(index: np.ndarray, values: np.ndarray, n: int) -> np.ndarray:
    out = np.full(n, -np.inf)
    np.maximum.at(out, index, values)
    return out


def _chunk_podar(sub: AgentStates, cfg: PodarConfig) -> np.ndarray:
    """PODAR of the agents of a few whole groups, with exact three-stage pair culling.

    1. Symmetric upper bound per unordered pair: v' <= v_e + v_o (|dv| <= |v_o - v_e|), so
       V <= gain (w_e + w_o) max_k (v_e + v_o)_k^2 exp(-a d_lo,k) exp(-b t_k), with
       d_lo = centre distance - circumscribed radii <= d (a negative-branch V is < 0 <= bound).
    2. Floor per ego: the exact V of its object with the largest bound (a lower bound of the max).
    3. Objects whose bound is below the floor cannot be the max and are dropped; the rest get
       per-step damage, are bounded again with d_hi = centre distance - inscribed radii, and only
       those that can still beat the best lower bound get exact box distances.
    """
    i, j = same_group_pairs(sub.group)
    if i.shape[0] == 0:
        return np.zeros(sub.n)
    ch = _Chunk(sub, cfg)
    outer = np.hypot(ch.hl, ch.hw)
    inner = np.minimum(ch.hl, ch.hw)

    def closeness_bounds(e, o):
        centre = np.hypot(ch.x[o] - ch.x[e], ch.y[o] - ch.y[e])
        d_lo = np.maximum(centre - (outer[e] + outer[o])[:, None], 0.0)
        d_hi = np.maximum(centre - (inner[e] + inner[o])[:, None], 0.0)
        return (np.exp(-cfg.distance_decay * d_hi) * ch.time_factor,
                np.exp(-cfg.distance_decay * d_lo) * ch.time_factor)

    # stage 1, on unordered pairs
    centre = np.hypot(ch.x[j] - ch.x[i], ch.y[j] - ch.y[i])
    d_lo = np.maximum(centre - (outer[i] + outer[j])[:, None], 0.0)
    speed_sum = ch.v[i] + ch.v[j]
    bound = (cfg.damage_gain * (ch.weight[i] + ch.weight[j])
             * (speed_sum * speed_sum * np.exp(-cfg.distance_decay * d_lo) * ch.time_factor).max(axis=1))
    bound = bound + CULL_SLACK * bound
    e = np.concatenate([i, j])
    o = np.concatenate([j, i])
    bound = np.concatenate([bound, bound])
    # stage 2: exact value of each ego's most threatening object
    order = np.lexsort((-bound, e))
    first = order[np.r_[True, e[order][1:] != e[order][:-1]]]
    floor = np.full(sub.n, -np.inf)
    floor[e[first]] = _exact_values(ch, e[first], o[first], cfg)
    # stage 3
    rest = np.ones(e.shape[0], dtype=bool)
    rest[first] = False
    rest &= bound >= floor[e] - CULL_SLACK * np.abs(floor[e])
    k = np.flatnonzero(rest)
    result = floor.copy()
    if k.size:
        ek, ok = e[k], o[k]
        damage = _damage(ch, ek, ok, cfg)
        lower, upper = _pair_bounds(damage, *closeness_bounds(ek, ok))
        best = np.maximum(floor, _segment_max(ek, lower, sub.n))[ek]
        keep = np.flatnonzero(upper + CULL_SLACK * (np.abs(upper) + np.abs(best)) >= best)
        if keep.size:
            values = _exact_values(ch, ek[keep], ok[keep], cfg, damage[keep])
            result = np.maximum(result, _segment_max(ek[keep], values, sub.n))
    result[np.isneginf(result)] = 0.0  # agents alone in their group
    return result + 0.0


def podar(states: AgentStates, cfg: PodarConfig) -> np.ndarray:
    """(N,) PODAR risk of every agent: max over the objects of its group (0 with none)."""
    order, st = _sorted(states)
    out_sorted = np.zeros(st.n)
    for a, b in _chunk_slices(st.group, cfg.chunk_pairs):
        out_sorted[a:b] = _chunk_podar(st.take(np.arange(a, b)), cfg)
    out = np.empty(states.n)
    out[order] = out_sorted
    return out


def podar_pairwise(states: AgentStates, cfg: PodarConfig) -> np.ndarray:
    """(N, N) pair risk of ego i (row) against object j (column); 0 on the diagonal and across groups.

    Not symmetric. Note `podar(i)` is the max over j of the same group, which can be negative,
    so it equals the row max only when some pair value is >= 0.
    """
    out = np.zeros((states.n, states.n))
    e, o = _ordered_pairs(states.group)
    step = max(cfg.chunk_pairs, 1)
    ch = _Chunk(states, cfg)
    for k in range(0, e.shape[0], step):
        ek, ok = e[k:k + step], o[k:k + step]
        out[ek, ok] = _exact_values(ch, ek, ok, cfg)
    return out
