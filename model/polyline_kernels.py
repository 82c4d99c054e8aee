"""Compiled (numba) forms of the map-feature steps that touch every point a segment sends:
dropping repeated points and clipping to the disk, arc lengths, cutting polylines into pieces and
resampling them, cutting the kept pieces out with their middle poses' points, and the distance
from every resampled polyline to the agents (which polylines a full map keeps).

Why compiled: a segment's map arrives as tens of thousands of points, most of them outside the
disk, and the service builds features for batches of one or two segments. The vectorised forms
in `model.polylines` make a few dozen numpy passes over all points (each a temporary array) and
pay a fixed cost per call; a loop touches each point once (and keeps the GIL: risk_labels.jit says why).

Each loop repeats the arithmetic of the vectorised form it replaces, operation for operation
(IEEE double, no fast-math; np.interp's interval search and slope, numpy's order of additions),
so results are equal bit for bit; `tests/test_features.py` checks them against those forms,
which stay in `model.polylines` as the reference (and as the per-segment path of
`prepare_polylines`). Trigonometry stays in numpy (its SIMD sin / cos / arctan2 and the C
library's, which a loop would call, may differ in the last bit).
"""

from __future__ import annotations

import math

import numpy as np

from model.polylines import CLIP_MARGIN_M
from risk_labels.jit import compiled, inlined


@compiled(release_gil=False)
def _clip_loop(points, offsets, centres, radius, reach, out, out_off, parent):
    """Repeated points dropped, then every segment's part inside its polyline's disk; fills
    out / out_off / parent and returns (points written, pieces written)."""
    n_pts = 0
    n_pieces = 0
    r2 = radius * radius
    for q in range(len(offsets) - 1):
        cx, cy = centres[q, 0], centres[q, 1]
        prev_hit = -2  # local index of the last hit segment that reached its end inside the disk
        k = -1  # local index of the current segment among the kept points
        have = False
        px = py = 0.0
        for z in range(offsets[q], offsets[q + 1]):
            x, y = points[z, 0], points[z, 1]
            if have and x == px and y == py:
                continue  # equal to its predecessor (a zero-length segment): dropped
            if not have:
                have, px, py = True, x, y
                continue
            k += 1
            ax0, ay0, ax1, ay1 = px - cx, py - cy, x - cx, y - cy
            sx, sy = px, py
            px, py = x, y
            if not ((ax0 if ax0 < ax1 else ax1) <= reach and (ax0 if ax0 > ax1 else ax1) >= -reach
                    and (ay0 if ay0 < ay1 else ay1) <= reach and (ay0 if ay0 > ay1 else ay1) >= -reach):
                continue
            dx, dy = ax1 - ax0, ay1 - ay0
            a = dx * dx + dy * dy
            b = ax0 * dx + ay0 * dy
            c = (ax0 * ax0 + ay0 * ay0) - r2
            disc = b * b - a * c
            if a > 0:
                sq = math.sqrt(disc if disc >= 0.0 else 0.0)  # np.maximum(disc, 0.0)
                lo = (-b - sq) / a
                hi = (-b + sq) / a
            else:
                lo, hi = 0.0, 1.0
            t0 = lo if lo > 0.0 else 0.0
            t0 = t0 if t0 < 1.0 else 1.0
            t1 = hi if hi > 0.0 else 0.0
            t1 = t1 if t1 < 1.0 else 1.0
            hit = (disc >= 0 and hi >= 0.0 and lo <= 1.0 and t1 > t0) if a > 0 else c <= 0
            if not hit:
                continue
            if not (prev_hit == k - 1 and t0 == 0.0):  # a new piece: its start point first
                out[n_pts, 0], out[n_pts, 1] = sx + t0 * dx, sy + t0 * dy
                n_pts += 1
                if n_pieces:
                    out_off[n_pieces] = n_pts - 1
                parent[n_pieces] = q
                n_pieces += 1
            out[n_pts, 0], out[n_pts, 1] = sx + t1 * dx, sy + t1 * dy
            n_pts += 1
            prev_hit = k if t1 == 1.0 else -2
    out_off[n_pieces] = n_pts
    return n_pts, n_pieces


def clip_to_disks(points: np.ndarray, offsets: np.ndarray, centres: np.ndarray,
                  radius: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """`polylines.clip_to_disk(*polylines.drop_repeated_points(points, offsets), centres, radius)`:
    (points, offsets, parent polyline of each piece), with `centres` one (2,) per polyline (Q, 2);
    the same bounding-box cull (radius + CLIP_MARGIN_M)."""
    points, offsets = _f64_points(points), _i64_offsets(offsets, len(points))
    centres = np.ascontiguousarray(np.broadcast_to(centres, (len(offsets) - 1, 2)), dtype=np.float64)
    out = np.empty((2 * len(points), 2))
    out_off = np.zeros(len(points) + 1, dtype=np.int64)
    parent = np.empty(len(points), dtype=np.int64)
    n_pts, n_pieces = _clip_loop(points, offsets, centres, float(radius), float(radius) + CLIP_MARGIN_M, out,
                                  out_off, parent)
    return out[:n_pts].copy(), out_off[: n_pieces + 1].copy(), parent[:n_pieces].copy()


@compiled(release_gil=False)
def _segment_arc_loop(points, offsets, seg_of, out):
    """Arc length from each polyline's start, as the numpy form it replaced
    (`tests/fast_path_reference.segment_arc_reference`): one running sum over
    all points of a segment's polylines (restarted per segment), minus its value at the start of
    the point's polyline."""
    total = 0.0
    current = -1
    for q in range(len(offsets) - 1):
        if seg_of[q] != current:  # a new segment's polylines: a new sum
            total, current = 0.0, seg_of[q]
        p0, p1 = offsets[q], offsets[q + 1]
        if p1 == p0:
            continue
        start = total  # the start point's step is zero: the sum stays where it was
        out[p0] = start - start
        for z in range(p0 + 1, p1):
            total += math.hypot(points[z, 0] - points[z - 1, 0], points[z, 1] - points[z - 1, 1])
            out[z] = total - start


def segment_arc(points: np.ndarray, offsets: np.ndarray, seg_of: np.ndarray) -> np.ndarray:
    """(Z,) arc length of every point within its polyline, summed per
    segment (`seg_of`: each polyline's segment, non-decreasing) as the per-segment form sums."""
    points, offsets = _f64_points(points), _i64_offsets(offsets, len(points))
    seg_of = np.ascontiguousarray(seg_of, dtype=np.int64)
    if len(seg_of) != len(offsets) - 1:
        raise ValueError(f"segment_arc: {len(seg_of)} segment indices for {len(offsets) - 1} polylines")
    out = np.zeros(len(points))
    _segment_arc_loop(points, offsets, seg_of, out)
    return out


@inlined
def _polyline_arc(points, offsets, s):
    """Arc length from each polyline's start, summed point by point (the intervals' own keys)."""
    for z in range(len(points)):
        s[z] = 0.0
    for q in range(len(offsets) - 1):
        acc = 0.0
        for z in range(offsets[q] + 1, offsets[q + 1]):
            acc += math.hypot(points[z, 0] - points[z - 1, 0], points[z, 1] - points[z - 1, 1])
            s[z] = acc


@compiled(release_gil=False)
def _interval_loop(points, offsets, piece, lo, hi, s, out_off, out, fill):
    """Counts (fill False) or writes (fill True) every interval's points, `s` the
    `_polyline_arc` of the points."""
    for k in range(len(piece)):
        first, last = offsets[piece[k]], offsets[piece[k] + 1] - 1
        count = last - first + 1
        total = s[last]
        eps = 1e-9 * (total if total > 1.0 else 1.0)
        full = lo[k] <= eps and hi[k] >= total - eps
        w = out_off[k]
        if not full:
            if fill:
                j = _after_last_at_most(s, first, count, lo[k]) - 1
                out[w, 0] = _interp_from(s, points, 0, first, count, lo[k], j)
                out[w, 1] = _interp_from(s, points, 1, first, count, lo[k], j)
            w += 1
        for z in range(first, last + 1):
            if full or (s[z] > lo[k] + eps and s[z] < hi[k] - eps):
                if fill:
                    out[w, 0], out[w, 1] = points[z, 0], points[z, 1]
                w += 1
        if not full:
            if fill:
                j = _after_last_at_most(s, first, count, hi[k]) - 1
                out[w, 0] = _interp_from(s, points, 0, first, count, hi[k], j)
                out[w, 1] = _interp_from(s, points, 1, first, count, hi[k], j)
            w += 1
        if not fill:
            out_off[k + 1] = w


@compiled(release_gil=False)
def _arc_loop(points, offsets, s):
    _polyline_arc(points, offsets, s)


def interval_points(points: np.ndarray, offsets: np.ndarray, piece: np.ndarray, lo: np.ndarray,
                    hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """`polylines.interval_points_flat`: the vertices of polyline piece[k] between arc lengths
    lo[k] and hi[k] (ends interpolated), for every k, as one flat (points, offsets) pair."""
    points, offsets = _f64_points(points), _i64_offsets(offsets, len(points))
    piece = np.ascontiguousarray(piece, dtype=np.int64)
    lo, hi = np.ascontiguousarray(lo, dtype=np.float64), np.ascontiguousarray(hi, dtype=np.float64)
    if not len(piece) == len(lo) == len(hi):
        raise ValueError(f"interval_points: {len(piece)} pieces, {len(lo)} starts, {len(hi)} ends")
    if len(piece) and (piece.min() < 0 or piece.max() >= len(offsets) - 1 or
                       (offsets[piece + 1] - offsets[piece]).min() < 1):
        raise IndexError("interval_points: a piece names a polyline that does not exist or is empty")
    s, out_off = np.empty(len(points)), np.zeros(len(piece) + 1, dtype=np.int64)
    _arc_loop(points, offsets, s)
    _interval_loop(points, offsets, piece, lo, hi, s, out_off, np.empty((0, 2)), False)
    out = np.empty((int(out_off[-1]), 2))
    _interval_loop(points, offsets, piece, lo, hi, s, out_off, out, True)
    return out, out_off


@inlined
def _after_last_at_most(s, first, count, x):
    """First index in [first, first + count) whose key exceeds x (first + count if none), for
    non-decreasing keys: `first + np.searchsorted(s[first:first + count], x, side="right")`."""
    lo, hi = first, first + count
    while lo < hi:
        mid = lo + (hi - lo) // 2
        if s[mid] <= x:
            lo = mid + 1
        else:
            hi = mid
    return lo


@inlined
def _last_at_most_from(s, first, count, x, guess):
    """The last index in [first, first + count) whose key is <= x (first - 1 if none), for
    non-decreasing keys, walking on from `guess` when its key is <= x (the queries of a piece
    rise, so the walks over a piece cross its points about once) and by binary search otherwise."""
    if guess < first or guess >= first + count or not s[guess] <= x:
        return _after_last_at_most(s, first, count, x) - 1
    j, end = guess, first + count
    while j + 1 < end and s[j + 1] <= x:
        j += 1
    return j


@inlined
def _interp_from(s, v, col, first, count, x, j):
    """np.interp(x, s[first:first + count], v[first:first + count, col]) for non-decreasing keys s,
    given j, the last index whose key is <= x (`_last_at_most_from`): numpy's binary search finds
    the same interval, and this is its arithmetic after it, the same slope and the same NaN
    fall-backs (one key: its value, even for x NaN)."""
    last = first + count - 1
    if count == 1:
        return v[first, col]
    if x != x:
        return x
    if x < s[first]:
        return v[first, col]
    if x > s[last]:
        return v[last, col]
    if j == last or s[j] == x:
        return v[j, col]
    slope = (v[j + 1, col] - v[j, col]) / (s[j + 1] - s[j])
    out = slope * (x - s[j]) + v[j, col]
    if out != out:
        out = slope * (x - s[j + 1]) + v[j + 1, col]
        if out != out and v[j, col] == v[j + 1, col]:
            out = v[j, col]
    return out


@inlined
def _lengths_and_keys(offsets, arc, seg_of, totals, base, keys):
    """Per polyline its length (`polylines.polyline_lengths`) and the base of its segment-local
    key (as `polylines._global_keys` on the segment's own polylines: the running sum of length +
    1 m over the segment's earlier polylines, added in order), per point its key (arc + base)."""
    acc = 0.0
    for q in range(len(offsets) - 1):
        p0, p1 = offsets[q], offsets[q + 1]
        totals[q] = arc[p1 - 1] if p1 > p0 else 0.0
        if q == 0 or seg_of[q] != seg_of[q - 1]:
            acc = 0.0
        base[q] = acc
        acc += totals[q] + 1.0
        for z in range(p0, p1):
            keys[z] = arc[z] + base[q]


@inlined
def _group_bounds(group_of, n_groups, out):
    """out[g] = first index i with group_of[i] >= g, for g in 0..n_groups (np.searchsorted)."""
    i = 0
    for g in range(n_groups + 1):
        while i < len(group_of) and group_of[i] < g:
            i += 1
        out[g] = i


@compiled(release_gil=False)
def _resample_loop(points, offsets, seg_of, arc, n_seg, max_length, steps):
    """The clipped polylines of many segments cut into pieces of at most max_length and every piece
    resampled at `steps` (fractions of its length) on its segment's own arc-length keys."""
    n_poly = len(offsets) - 1
    totals, base, keys = np.empty(n_poly), np.empty(n_poly), np.empty(len(points))
    _lengths_and_keys(offsets, arc, seg_of, totals, base, keys)
    parts = np.empty(n_poly, np.int64)
    for q in range(n_poly):  # `polylines.split_intervals`
        c = np.ceil(totals[q] / max_length - 1e-9)
        parts[q] = int(c) if c > 1.0 else 1
    n_pieces = parts.sum()
    piece, lo, hi = np.empty(n_pieces, np.int64), np.empty(n_pieces), np.empty(n_pieces)
    k = 0
    for q in range(n_poly):
        n = parts[q]
        step = totals[q] / n
        for j in range(n):
            piece[k], lo[k] = q, j * step
            hi[k] = totals[q] if j == n - 1 else (j + 1) * step
            k += 1
    q_bounds, k_bounds = np.empty(n_seg + 1, np.int64), np.empty(n_seg + 1, np.int64)
    _group_bounds(seg_of, n_seg, q_bounds)
    for g in range(n_seg + 1):  # np.searchsorted(piece, q_bounds)
        k_bounds[g] = _after_last_at_most(piece, 0, n_pieces, q_bounds[g] - 1)
    res = np.empty((n_pieces, len(steps), 2))
    for g in range(n_seg):
        p0 = offsets[q_bounds[g]]
        count = offsets[q_bounds[g + 1]] - p0
        j = p0
        for k in range(k_bounds[g], k_bounds[g + 1]):
            start = base[piece[k]] + lo[k]
            width = hi[k] - lo[k]
            if k == k_bounds[g] or piece[k] != piece[k - 1]:
                j = offsets[piece[k]]  # a new polyline: its first key is <= all its queries
            for p in range(len(steps)):
                x = start + width * steps[p]
                j = _last_at_most_from(keys, p0, count, x, j)
                res[k, p, 0] = _interp_from(keys, points, 0, p0, count, x, j)
                res[k, p, 1] = _interp_from(keys, points, 1, p0, count, x, j)
    return piece, lo, hi, res, k_bounds


def resample_pieces(points: np.ndarray, offsets: np.ndarray, seg_of: np.ndarray, arc: np.ndarray, n_seg: int,
                    max_length: float, steps: np.ndarray):
    """Clipped polylines (`clip_to_disks`, their `segment_arc`, `seg_of` each one's segment,
    non-decreasing) -> (piece, lo, hi, res, k_bounds): `polylines.split_intervals` of their
    lengths, each interval resampled at `steps` (P,) as `polylines.resample_intervals` resamples
    it on the segment's own polylines (np.interp over the segment's keys), res (K, P, 2), and the
    pieces of segment g are k_bounds[g]:k_bounds[g + 1]. Empty polylines are refused (clipping
    never makes one; the loop would read past their segment's points)."""
    points, offsets = _f64_points(points), _i64_offsets(offsets, len(points))
    if len(offsets) > 1 and (offsets[1:] == offsets[:-1]).any():
        raise ValueError("resample_pieces: an empty polyline (clipped polylines have >= 2 points)")
    seg_of = np.ascontiguousarray(seg_of, dtype=np.int64)
    if len(seg_of) != len(offsets) - 1 or len(arc) != len(points):
        raise ValueError(f"resample_pieces: {len(seg_of)} segment indices and {len(arc)} arc lengths for "
                         f"{len(offsets) - 1} polylines of {len(points)} points")
    return _resample_loop(points, offsets, seg_of, np.ascontiguousarray(arc, dtype=np.float64), int(n_seg),
                          float(max_length), np.ascontiguousarray(steps, dtype=np.float64))


@compiled(release_gil=False)
def _middle_loop(points, offsets, piece, lo, hi, kept_seg, n_seg):
    """Every kept interval's points (`interval_points`, repeated points dropped), and where its
    middle lies on its segment's keys: (x, y) and the indices of the points around it."""
    s, cut_off = np.empty(len(points)), np.zeros(len(piece) + 1, np.int64)
    _polyline_arc(points, offsets, s)
    _interval_loop(points, offsets, piece, lo, hi, s, cut_off, np.empty((0, 2)), False)
    cut = np.empty((cut_off[-1], 2))
    _interval_loop(points, offsets, piece, lo, hi, s, cut_off, cut, True)
    m_count = len(piece)
    pts = np.empty_like(cut)  # `polylines.drop_repeated_points`
    off = np.zeros(m_count + 1, np.int64)
    w = 0
    for m in range(m_count):
        for z in range(cut_off[m], cut_off[m + 1]):
            if z == cut_off[m] or cut[z, 0] != cut[z - 1, 0] or cut[z, 1] != cut[z - 1, 1]:
                pts[w, 0], pts[w, 1] = cut[z, 0], cut[z, 1]
                w += 1
        off[m + 1] = w
    pts = pts[:w].copy()
    arc = np.zeros(w)
    _segment_arc_loop(pts, off, kept_seg, arc)
    totals, base, keys = np.empty(m_count), np.empty(m_count), np.empty(w)
    _lengths_and_keys(off, arc, kept_seg, totals, base, keys)
    m_bounds = np.empty(n_seg + 1, np.int64)
    _group_bounds(kept_seg, n_seg, m_bounds)
    x_mid, y_mid = np.empty(m_count), np.empty(m_count)
    i_mid, j_mid = np.empty(m_count, np.int64), np.empty(m_count, np.int64)
    for g in range(n_seg):
        p0 = off[m_bounds[g]]
        count = off[m_bounds[g + 1]] - p0
        for m in range(m_bounds[g], m_bounds[g + 1]):
            q = base[m] + 0.5 * (0.0 + totals[m])  # `pose_at_middle`'s 0.5 * (lo + hi) with lo = 0
            first, last = off[m], off[m + 1] - 1
            i = _last_at_most_from(keys, p0, count, q, first)  # np.searchsorted(side="right") - 1
            x_mid[m] = _interp_from(keys, pts, 0, p0, count, q, i)
            y_mid[m] = _interp_from(keys, pts, 1, p0, count, q, i)
            i = i if i > first else first  # np.clip(i, first, max(first, last - 1))
            top = last - 1 if last - 1 > first else first
            i = i if i < top else top
            i_mid[m], j_mid[m] = i, (i + 1 if i + 1 < last else last)
    return pts, off, x_mid, y_mid, i_mid, j_mid, m_bounds


def piece_middles(points: np.ndarray, offsets: np.ndarray, piece: np.ndarray, lo: np.ndarray, hi: np.ndarray,
                  kept_seg: np.ndarray, n_seg: int):
    """The kept pieces (piece[k], lo[k], hi[k]) of clipped polylines -> (points, offsets, x_mid,
    y_mid, i_mid, j_mid, m_bounds): their points as `interval_points` then
    `polylines.drop_repeated_points` give them, the middle of each (its segment's keys, as
    `polylines.pose_at_middle` finds it) and the points on either side of it (the direction's),
    and the pieces of segment g are m_bounds[g]:m_bounds[g + 1] (`kept_seg` non-decreasing)."""
    points, offsets = _f64_points(points), _i64_offsets(offsets, len(points))
    piece = np.ascontiguousarray(piece, dtype=np.int64)
    lo, hi = np.ascontiguousarray(lo, dtype=np.float64), np.ascontiguousarray(hi, dtype=np.float64)
    kept_seg = np.ascontiguousarray(kept_seg, dtype=np.int64)
    if not len(piece) == len(lo) == len(hi) == len(kept_seg):
        raise ValueError(f"piece_middles: {len(piece)} pieces, {len(lo)} starts, {len(hi)} ends, "
                         f"{len(kept_seg)} segment indices")
    if len(piece) and (piece.min() < 0 or piece.max() >= len(offsets) - 1 or
                       (offsets[piece + 1] - offsets[piece]).min() < 1):
        raise IndexError("piece_middles: a piece names a polyline that does not exist or is empty")
    return _middle_loop(points, offsets, piece, lo, hi, kept_seg, int(n_seg))


NEAR_TIE_REL = 1e-9  # squared distances this close to a polyline's least one get their exact hypot


@compiled(release_gil=False)
def _nearest_gap_loop(res, agent_xy, out):
    """Per polyline, the least hypot over its points and the agents. hypot is slow, so a first pass
    finds the least squared distance and only entries within NEAR_TIE_REL of it (rounding cannot
    reorder values further apart) get the exact hypot, whose minimum is numpy's bit for bit."""
    for m in range(res.shape[0]):
        least_sq = math.inf
        has_nan = False
        for p in range(res.shape[1]):
            for a in range(agent_xy.shape[0]):
                dx, dy = res[m, p, 0] - agent_xy[a, 0], res[m, p, 1] - agent_xy[a, 1]
                sq = dx * dx + dy * dy
                if sq < least_sq:
                    least_sq = sq
                elif sq != sq:
                    has_nan = True
        if has_nan:
            out[m] = math.nan  # numpy's min propagates NaN
            continue
        bound = least_sq * (1.0 + NEAR_TIE_REL) if least_sq < math.inf else math.inf
        best = math.inf
        for p in range(res.shape[1]):
            for a in range(agent_xy.shape[0]):
                dx, dy = res[m, p, 0] - agent_xy[a, 0], res[m, p, 1] - agent_xy[a, 1]
                if dx * dx + dy * dy <= bound:
                    gap = math.hypot(dx, dy)
                    if gap < best:
                        best = gap
        out[m] = best


def nearest_gaps(res: np.ndarray, agent_xy: np.ndarray) -> np.ndarray:
    """(M,) least distance from any of the P points of each resampled polyline res (M, P, 2) to
    any agent position agent_xy (A, 2), A >= 1: the min over an (M, P, A) grid of hypot, without
    the grid."""
    res = np.ascontiguousarray(res, dtype=np.float64)
    agent_xy = np.ascontiguousarray(agent_xy, dtype=np.float64)
    if res.ndim != 3 or res.shape[2] != 2 or agent_xy.ndim != 2 or agent_xy.shape[1] != 2 or (
            not len(agent_xy)):
        raise ValueError(f"nearest_gaps needs (M, P, 2) points and (A >= 1, 2) agents, got {res.shape}, "
                         f"{agent_xy.shape}")
    out = np.empty(res.shape[0])
    _nearest_gap_loop(res, agent_xy, out)
    return out


def _f64_points(points: np.ndarray) -> np.ndarray:
    points = np.ascontiguousarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 2:
        raise ValueError(f"points must be (Z, 2), got {points.shape}")
    return points


def _i64_offsets(offsets: np.ndarray, z: int) -> np.ndarray:
    """Offsets the loops can trust: they index without bounds checks."""
    offsets = np.ascontiguousarray(offsets, dtype=np.int64).reshape(-1)
    if len(offsets) == 0 or offsets[0] != 0 or offsets[-1] != z or (np.diff(offsets) < 0).any():
        raise ValueError(f"offsets must rise from 0 to the {z} points, got {offsets[:4]}...{offsets[-2:]}")
    return offsets


def warm_up() -> None:
    """Compile (or load from the disk cache) the loops now, so that no request pays for it."""
    pts, off = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 0.0], [30.0, 5.0]]), np.array([0, 4])
    cp, co, _ = clip_to_disks(pts, off, np.zeros((1, 2)), 20.0)
    segment_arc(cp, co, np.zeros(len(co) - 1, dtype=np.int64))
    interval_points(cp, co, np.array([0]), np.array([1.0]), np.array([5.0]))
    arc = segment_arc(cp, co, np.zeros(len(co) - 1, dtype=np.int64))
    piece, lo, hi, _res, _k = resample_pieces(cp, co, np.zeros(len(co) - 1, dtype=np.int64), arc, 1, 8.0,
                                              np.linspace(0.0, 1.0, 3))
    piece_middles(cp, co, piece, lo, hi, np.zeros(len(piece), dtype=np.int64), 1)
    nearest_gaps(np.zeros((1, 2, 2)), np.ones((1, 2)))
