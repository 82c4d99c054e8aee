"""Polyline geometry for map features: arc-length resampling, clipping to a disk, splitting.

Two forms of each operation: a per-polyline reference (short loops, obviously correct; kept for
the oracle tests and for building map centerlines) and a flat vectorised form over many
polylines at once (points (Z, 2) plus offsets (Q + 1,): polyline q is points[off[q]:off[q+1]]),
which the feature builder uses because it runs for every segment of every batch.
"""

from __future__ import annotations

import math

import numpy as np

# ---------------------------------------------------------------------------------------------
# Per-polyline reference forms
# ---------------------------------------------------------------------------------------------


def _arc_length(points: np.ndarray) -> np.ndarray:
    seg = np.hypot(*np.diff(points, axis=0).T) if len(points) > 1 else np.zeros(0)
    return np.concatenate([[0.0], np.cumsum(seg)])


def resample_polyline(points: np.ndarray, n: int) -> np.ndarray:
    """`n` points equally spaced by arc length from the first to the last point (float64)."""
    pts = np.asarray(points, dtype=np.float64)
    s = _arc_length(pts)
    if s[-1] <= 0.0:
        return np.repeat(pts[:1], n, axis=0)
    keep = np.concatenate([[True], np.diff(s) > 0])  # drop repeated points (np.interp needs increasing s)
    s, pts = s[keep], pts[keep]
    q = np.linspace(0.0, s[-1], n)
    return np.stack([np.interp(q, s, pts[:, 0]), np.interp(q, s, pts[:, 1])], axis=-1)


def polyline_pose(points: np.ndarray) -> np.ndarray:
    """(x, y, direction) at the arc-length midpoint of a polyline (direction 0 if it has no length)."""
    pts = np.asarray(points, dtype=np.float64)
    s = _arc_length(pts)
    if s[-1] <= 0.0:
        return np.array([pts[0, 0], pts[0, 1], 0.0])
    half = 0.5 * s[-1]
    i = int(np.clip(np.searchsorted(s, half, side="right") - 1, 0, len(pts) - 2))
    while i < len(pts) - 2 and s[i + 1] - s[i] <= 0.0:
        i += 1
    seg_len = s[i + 1] - s[i]
    u = 0.0 if seg_len <= 0 else (half - s[i]) / seg_len
    p = pts[i] + u * (pts[i + 1] - pts[i])
    d = pts[i + 1] - pts[i]
    return np.array([p[0], p[1], math.atan2(d[1], d[0])])


def clip_polyline_to_disk(points: np.ndarray, center: np.ndarray, radius: float) -> list[np.ndarray]:
    """The pieces of a polyline inside the disk (boundary crossings interpolated), in order.

    Works segment by segment, so long straight segments that cross the disk are kept too.
    """
    pts = np.asarray(points, dtype=np.float64)
    if len(pts) == 1:
        return [pts.copy()] if np.hypot(*(pts[0] - center)) <= radius else []
    a, b = pts[:-1] - center, pts[1:] - center
    d = b - a
    # |a + t d|^2 = r^2  ->  A t^2 + 2 B t + C = 0
    A = np.einsum("ij,ij->i", d, d)
    B = np.einsum("ij,ij->i", a, d)
    C = np.einsum("ij,ij->i", a, a) - radius * radius
    disc = B * B - A * C
    moving = A > 0
    with np.errstate(invalid="ignore", divide="ignore"):
        sq = np.sqrt(np.maximum(disc, 0.0))
        lo = np.where(moving, (-B - sq) / np.where(moving, A, 1.0), 0.0)
        hi = np.where(moving, (-B + sq) / np.where(moving, A, 1.0), 1.0)
    t0 = np.clip(lo, 0.0, 1.0)
    t1 = np.clip(hi, 0.0, 1.0)
    hit = np.where(moving, (disc >= 0) & (hi >= 0.0) & (lo <= 1.0) & (t1 > t0), C <= 0)
    pieces: list[np.ndarray] = []
    current: list[np.ndarray] = []
    previous = -2
    for i in np.flatnonzero(hit):
        start = pts[i] + t0[i] * (pts[i + 1] - pts[i])
        end = pts[i] + t1[i] * (pts[i + 1] - pts[i])
        if current and previous == i - 1 and t0[i] == 0.0:
            current.append(end)  # continues the piece through the shared vertex
        else:
            if len(current) >= 2:
                pieces.append(np.asarray(current))
            current = [start, end]
        previous = i if t1[i] == 1.0 else -2
    if len(current) >= 2:
        pieces.append(np.asarray(current))
    return pieces


def split_polyline(points: np.ndarray, max_length: float) -> list[np.ndarray]:
    """Split a polyline into consecutive pieces no longer than `max_length` (equal lengths)."""
    pts = np.asarray(points, dtype=np.float64)
    s = _arc_length(pts)
    total = s[-1]
    if total <= max_length or len(pts) < 2:
        return [pts]
    n = int(math.ceil(total / max_length - 1e-9))
    cuts = np.linspace(0.0, total, n + 1)
    pieces = []
    for lo, hi in zip(cuts[:-1], cuts[1:], strict=True):
        inner = (s > lo) & (s < hi)
        start = np.array([np.interp(lo, s, pts[:, 0]), np.interp(lo, s, pts[:, 1])])
        end = np.array([np.interp(hi, s, pts[:, 0]), np.interp(hi, s, pts[:, 1])])
        pieces.append(np.vstack([start, pts[inner], end]))
    return pieces


# ---------------------------------------------------------------------------------------------
# Flat vectorised forms
# ---------------------------------------------------------------------------------------------


CLIP_MARGIN_M = 1.0  # m, far above float64 rounding of the disk test for |coordinates| <= 1e6 m


def drop_repeated_points(points: np.ndarray, offsets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Remove points equal to their predecessor in the same polyline (zero-length segments)."""
    z = len(points)
    if z == 0:
        return points, offsets
    start = np.zeros(z, dtype=bool)
    start[offsets[:-1][offsets[:-1] < z]] = True
    same = np.zeros(z, dtype=bool)
    same[1:] = np.all(points[1:] == points[:-1], axis=1)
    keep = start | ~same
    if keep.all():
        return points, offsets
    counts = (
        np.add.reduceat(keep.astype(np.int64), offsets[:-1]) if len(offsets) > 1 else np.zeros(0, np.int64)
    )
    counts = np.where(np.diff(offsets) > 0, counts, 0)
    return points[keep], np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)


def _point_polyline(offsets: np.ndarray, z: int) -> np.ndarray:
    return np.repeat(np.arange(len(offsets) - 1), np.diff(offsets)) if z else np.zeros(0, np.int64)


def local_arc_length(points: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """(Z,) arc length of every point from the start of its polyline."""
    z = len(points)
    if z == 0:
        return np.zeros(0)
    d = np.zeros(z)
    d[1:] = np.hypot(points[1:, 0] - points[:-1, 0], points[1:, 1] - points[:-1, 1])
    starts = offsets[:-1][np.diff(offsets) > 0]
    d[starts] = 0.0
    c = np.cumsum(d)
    return c - np.repeat(c[starts], np.diff(offsets)[np.diff(offsets) > 0])


def polyline_lengths(points: np.ndarray, offsets: np.ndarray, arc: np.ndarray | None = None) -> np.ndarray:
    """(Q,) total length of every polyline (`arc`: `local_arc_length` if already computed)."""
    s = local_arc_length(points, offsets) if arc is None else arc
    lengths = np.diff(offsets)
    out = np.zeros(len(lengths))
    nz = lengths > 0
    out[nz] = s[offsets[1:][nz] - 1]
    return out


def clip_to_disk(
    points: np.ndarray, offsets: np.ndarray, center: np.ndarray, radius: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """All polylines clipped to the disk: (points, offsets, parent polyline index of each piece).

    Same result as `clip_polyline_to_disk` on each polyline, in order. The quadratic runs only on
    segments whose bounding box comes within `CLIP_MARGIN_M` of the disk's (the others cannot
    touch it), which is most of the work saved when a client sends a larger map than the disk.
    `center` is one (2,) centre or one per polyline (Q, 2) (many segments' maps clipped at once).
    """
    z = len(points)
    empty = (np.zeros((0, 2)), np.zeros(1, dtype=np.int64), np.zeros(0, dtype=np.int64))
    if z < 2:
        return empty
    counts = np.diff(offsets)
    has_next = np.ones(z, dtype=bool)
    has_next[offsets[1:][counts > 0] - 1] = False  # the last point of a polyline starts no segment
    center = np.asarray(center, dtype=np.float64)
    if center.ndim == 2:  # per polyline: each point gets its polyline's centre
        center = np.repeat(center, counts, axis=0).T
    ax, ay = points[:, 0] - center[0], points[:, 1] - center[1]
    reach = radius + CLIP_MARGIN_M
    near_x = (np.minimum(ax[:-1], ax[1:]) <= reach) & (np.maximum(ax[:-1], ax[1:]) >= -reach)
    near_y = (np.minimum(ay[:-1], ay[1:]) <= reach) & (np.maximum(ay[:-1], ay[1:]) >= -reach)
    cand = np.flatnonzero(has_next[:-1] & near_x & near_y)
    if len(cand) == 0:
        return empty
    a = np.stack([ax[cand], ay[cand]], axis=-1)
    d = np.stack([ax[cand + 1], ay[cand + 1]], axis=-1) - a
    A = np.einsum("ij,ij->i", d, d)
    B = np.einsum("ij,ij->i", a, d)
    C = np.einsum("ij,ij->i", a, a) - radius * radius
    disc = B * B - A * C
    moving = A > 0
    safe_a = np.where(moving, A, 1.0)
    sq = np.sqrt(np.maximum(disc, 0.0))
    lo = np.where(moving, (-B - sq) / safe_a, 0.0)
    hi = np.where(moving, (-B + sq) / safe_a, 1.0)
    t0c, t1c = np.clip(lo, 0.0, 1.0), np.clip(hi, 0.0, 1.0)
    hit_c = np.where(moving, (disc >= 0) & (hi >= 0.0) & (lo <= 1.0) & (t1c > t0c), C <= 0)
    if not hit_c.any():
        return empty
    idx = cand[hit_c]
    t0, t1, dh = t0c[hit_c], t1c[hit_c], d[hit_c]
    # a segment continues the previous piece if it follows a hit segment of the same polyline
    # that reached its end inside the disk and it starts at that shared vertex
    prev_run = np.zeros(len(idx), dtype=bool)
    prev_run[1:] = (idx[1:] == idx[:-1] + 1) & (t1[:-1] == 1.0) & (t0[1:] == 0.0)
    starts = ~prev_run
    seg_start = points[idx] + t0[:, None] * dh
    seg_end = points[idx] + t1[:, None] * dh
    both = np.stack([seg_start, seg_end], axis=1).reshape(-1, 2)
    keep = np.stack([starts, np.ones(len(idx), dtype=bool)], axis=1).reshape(-1)
    out = both[keep]
    piece_of_seg = np.cumsum(starts) - 1
    counts_out = np.bincount(piece_of_seg, minlength=int(piece_of_seg[-1]) + 1) + 1  # segments + 1 point
    new_off = np.concatenate([[0], np.cumsum(counts_out)]).astype(np.int64)
    parent = np.searchsorted(offsets, idx[starts], side="right") - 1
    return out, new_off, parent.astype(np.int64)


def split_intervals(lengths: np.ndarray, max_length: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Arc-length intervals splitting each polyline into ceil(L / max_length) equal parts:
    (polyline index, start s, end s), in order. Same cuts as `split_polyline`."""
    n = np.maximum(1, np.ceil(lengths / max_length - 1e-9)).astype(np.int64)
    piece = np.repeat(np.arange(len(lengths)), n)
    first = np.repeat(np.cumsum(n) - n, n)
    j = np.arange(len(piece)) - first
    step = lengths[piece] / n[piece]
    lo = j * step
    hi = np.where(j == n[piece] - 1, lengths[piece], (j + 1) * step)
    return piece, lo, hi


def _global_keys(
    points: np.ndarray, offsets: np.ndarray, arc: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Per point a key increasing over all polylines (local s + base of its polyline), and the bases."""
    s = local_arc_length(points, offsets) if arc is None else arc
    totals = polyline_lengths(points, offsets, s)
    base = np.concatenate([[0.0], np.cumsum(totals + 1.0)[:-1]])  # 1 m gap keeps polylines apart
    return s + base[_point_polyline(offsets, len(points))], base


def resample_intervals(
    points: np.ndarray,
    offsets: np.ndarray,
    piece: np.ndarray,
    lo: np.ndarray,
    hi: np.ndarray,
    n: int,
    arc: np.ndarray | None = None,
) -> np.ndarray:
    """(len(piece), n, 2): n points equally spaced by arc length over [lo, hi] of each polyline
    (`arc`: `local_arc_length(points, offsets)` if the caller already has it)."""
    if len(piece) == 0:
        return np.zeros((0, n, 2))
    key, base = _global_keys(points, offsets, arc)
    q = base[piece, None] + lo[:, None] + (hi - lo)[:, None] * np.linspace(0.0, 1.0, n)[None, :]
    return np.stack([np.interp(q, key, points[:, 0]), np.interp(q, key, points[:, 1])], axis=-1)


def pose_at_middle(
    points: np.ndarray,
    offsets: np.ndarray,
    piece: np.ndarray,
    lo: np.ndarray,
    hi: np.ndarray,
    arc: np.ndarray | None = None,
) -> np.ndarray:
    """(len(piece), 3): (x, y, direction) at the middle of each interval, as `polyline_pose`
    (`arc`: `local_arc_length(points, offsets)` if the caller already has it)."""
    if len(piece) == 0:
        return np.zeros((0, 3))
    key, base = _global_keys(points, offsets, arc)
    q = base[piece] + 0.5 * (lo + hi)
    x, y = np.interp(q, key, points[:, 0]), np.interp(q, key, points[:, 1])
    i = np.searchsorted(key, q, side="right") - 1
    first, last = offsets[piece], offsets[piece + 1] - 1
    i = np.clip(i, first, np.maximum(first, last - 1))
    j = np.minimum(i + 1, last)
    direction = np.where(j > i, np.arctan2(points[j, 1] - points[i, 1], points[j, 0] - points[i, 0]), 0.0)
    return np.stack([x, y, direction], axis=-1)


def interval_points(points: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """The vertices of one polyline between arc lengths lo and hi (ends interpolated)."""
    s = _arc_length(points)
    eps = 1e-9 * max(1.0, s[-1])  # arc lengths computed another way differ by rounding
    if lo <= eps and hi >= s[-1] - eps:
        return points.copy()
    inner = (s > lo + eps) & (s < hi - eps)
    start = [np.interp(lo, s, points[:, 0]), np.interp(lo, s, points[:, 1])]
    end = [np.interp(hi, s, points[:, 0]), np.interp(hi, s, points[:, 1])]
    return np.vstack([start, points[inner], end])


def exact_local_arc_length(points: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """(Z,) arc length of every point from the start of its polyline, bit-identical to
    `_arc_length` on each polyline (sums run point by point within each polyline, unlike the
    flat cumsum of `local_arc_length`), so flat code can make the same eps decisions as the loop."""
    z = len(points)
    counts = np.diff(offsets)
    if z == 0:
        return np.zeros(0)
    seg = np.zeros(z)
    seg[1:] = np.hypot(points[1:, 0] - points[:-1, 0], points[1:, 1] - points[:-1, 1])
    seg[offsets[:-1][counts > 0]] = 0.0
    q, width = len(counts), int(counts.max())
    if q * width > 8 * z + 4096:  # very uneven lengths: a padded grid would waste memory
        return np.concatenate([np.cumsum(seg[a:b]) for a, b in zip(offsets[:-1], offsets[1:], strict=True)])
    row = _point_polyline(offsets, z)
    col = np.arange(z) - offsets[row]
    grid = np.zeros((q, width))
    grid[row, col] = seg
    return np.cumsum(grid, axis=1)[row, col]  # cumsum along a row adds in order, as on one polyline


def _interp_rows(
    s: np.ndarray, values: np.ndarray, first: np.ndarray, count: np.ndarray, x: np.ndarray
) -> np.ndarray:
    """np.interp(x[k], s[first[k]:first[k]+count[k]], values[...]) for every k, with np.interp's
    exact arithmetic (index j with s[j] <= x < s[j+1], then slope * (x - s[j]) + v[j])."""
    if len(x) == 0:
        return np.zeros((0,) + values.shape[1:])
    width = int(count.max())
    cols = np.arange(width)
    idx = first[:, None] + np.minimum(cols[None, :], count[:, None] - 1)
    rows = np.where(cols[None, :] < count[:, None], s[idx], np.inf)
    j = (rows <= x[:, None]).sum(axis=1) - 1  # local index, -1 left of the first point
    last = first + count - 1
    jg = first + np.clip(j, 0, count - 1)
    nxt = np.minimum(jg + 1, last)
    with np.errstate(invalid="ignore", divide="ignore"):
        slope = (values[nxt] - values[jg]) / (s[nxt] - s[jg])[:, None]
        mid = slope * (x - s[jg])[:, None] + values[jg]
    out = np.where((j >= count - 1)[:, None], values[last], mid)
    out = np.where((s[jg] == x)[:, None] & (j >= 0)[:, None] & (j < count - 1)[:, None], values[jg], out)
    return np.where((j < 0)[:, None], values[first], out)


def interval_points_flat(
    points: np.ndarray, offsets: np.ndarray, piece: np.ndarray, lo: np.ndarray, hi: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """`interval_points(points[offsets[q]:offsets[q+1]], lo, hi)` for every (q, lo, hi), as one
    flat (points, offsets) pair; bit-identical to the loop."""
    k = len(piece)
    if k == 0:
        return np.zeros((0, 2)), np.zeros(1, dtype=np.int64)
    s = exact_local_arc_length(points, offsets)
    first = offsets[piece]
    count = offsets[piece + 1] - first
    last = first + count - 1
    total = s[last]
    eps = 1e-9 * np.maximum(1.0, total)
    full = (lo <= eps) & (hi >= total - eps)
    owner = np.repeat(np.arange(k), count)
    src = np.arange(int(count.sum())) - np.repeat(np.cumsum(count) - count, count) + np.repeat(first, count)
    sv = s[src]
    keep = full[owner] | ((sv > (lo + eps)[owner]) & (sv < (hi - eps)[owner]))
    kept_n = np.bincount(owner, weights=keep, minlength=k).astype(np.int64)
    ends = (~full).astype(np.int64)
    n_out = kept_n + 2 * ends
    out_off = np.concatenate([[0], np.cumsum(n_out)]).astype(np.int64)
    out = np.empty((int(out_off[-1]), 2))
    rank = np.cumsum(keep) - 1 - np.repeat(np.cumsum(kept_n) - kept_n, count)
    out[(out_off[:-1][owner] + ends[owner] + rank)[keep]] = points[src[keep]]
    cut = np.flatnonzero(~full)
    if len(cut):
        out[out_off[cut]] = _interp_rows(s, points, first[cut], count[cut], lo[cut])
        out[out_off[cut + 1] - 1] = _interp_rows(s, points, first[cut], count[cut], hi[cut])
    return out, out_off
