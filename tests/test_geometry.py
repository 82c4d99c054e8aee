"""Oriented-box geometry: corners, overlap, exact distance and first-contact time."""

from __future__ import annotations

import math

import numpy as np
import pytest

from risk_labels.geometry import (
    box_box_closest,
    box_box_distance,
    box_corners,
    box_overlap,
    same_group_pairs,
    ttc_boxes,
)
from risk_labels.reference import box_corners_loop, convex_polygon_distance_loop, convex_polygons_overlap_loop

CAR = (4.5, 1.8)


def random_boxes(rng, n, spread=8.0):
    return (rng.uniform(-spread, spread, n), rng.uniform(-spread, spread, n), rng.uniform(-np.pi, np.pi, n),
            rng.uniform(1.0, 6.0, n), rng.uniform(0.5, 2.5, n))


def boundary_samples(x, y, psi, length, width, per_edge=250):
    corners = box_corners_loop(x, y, psi, length, width)
    pts = []
    for k in range(4):
        a, b = np.array(corners[k]), np.array(corners[(k + 1) % 4])
        t = np.linspace(0.0, 1.0, per_edge)[:, None]
        pts.append(a + t * (b - a))
    return np.concatenate(pts)


def test_corners_of_an_axis_aligned_box_are_counter_clockwise():
    c = box_corners(1.0, 2.0, 0.0, 4.0, 2.0)
    np.testing.assert_allclose(c, [[3, 3], [-1, 3], [-1, 1], [3, 1]])
    rng = np.random.default_rng(0)
    many = box_corners(*random_boxes(rng, 50))
    x, y = many[..., 0], many[..., 1]
    area = 0.5 * (x * np.roll(y, -1, axis=-1) - np.roll(x, -1, axis=-1) * y).sum(axis=-1)
    assert many.shape == (50, 4, 2)
    assert (area > 0).all()


def test_distance_matches_point_sampling_oracle():
    rng = np.random.default_rng(1)
    a, b = random_boxes(rng, 40), random_boxes(rng, 40)
    fast = box_box_distance(*a, *b)
    for k in range(40):
        pa = boundary_samples(*(v[k] for v in a))
        pb = boundary_samples(*(v[k] for v in b))
        sampled = np.sqrt(((pa[:, None, :] - pb[None, :, :]) ** 2).sum(-1)).min()
        spacing = 6.0 / 249  # longest edge over the samples per edge
        if fast[k] == 0.0:
            # overlapping: the boundaries cross, or one box holds the other's centre
            inside = convex_polygons_overlap_loop(box_corners_loop(*(v[k] for v in a)),
                                                  box_corners_loop(*(v[k] for v in b)))
            assert inside
        else:
            assert fast[k] <= sampled + 1e-12
            assert sampled - fast[k] <= spacing
    assert (fast == 0).sum() >= 3 and (fast > 0).sum() >= 10


def test_distance_and_overlap_match_loop_oracle():
    rng = np.random.default_rng(2)
    a, b = random_boxes(rng, 400), random_boxes(rng, 400)
    fast = box_box_distance(*a, *b)
    over = box_overlap(*a, *b)
    for k in range(400):
        ca = box_corners_loop(*(v[k] for v in a))
        cb = box_corners_loop(*(v[k] for v in b))
        assert over[k] == convex_polygons_overlap_loop(ca, cb)
        assert fast[k] == pytest.approx(convex_polygon_distance_loop(ca, cb), rel=1e-12, abs=1e-12)
    assert over.any() and (~over).any()


def test_distance_is_symmetric_and_invariant():
    rng = np.random.default_rng(3)
    a, b = random_boxes(rng, 200), random_boxes(rng, 200)
    d = box_box_distance(*a, *b)
    np.testing.assert_allclose(box_box_distance(*b, *a), d, rtol=1e-12, atol=1e-12)
    theta, tx, ty = 0.7, 123.0, -45.0
    c, s = math.cos(theta), math.sin(theta)

    def move(box):
        x, y, psi, length, width = box
        return (c * x - s * y + tx, s * x + c * y + ty, psi + theta, length, width)

    np.testing.assert_allclose(box_box_distance(*move(a), *move(b)), d, rtol=1e-9, atol=1e-9)


def test_closest_direction_points_from_first_to_second_box():
    d, nx, ny = box_box_closest(0.0, 0.0, 0.0, *CAR, 10.0, 0.0, 0.0, *CAR)
    assert d == pytest.approx(5.5)
    assert (nx, ny) == pytest.approx((1.0, 0.0))
    d, nx, ny = box_box_closest(0.0, 0.0, 0.0, *CAR, 1.0, 0.5, 0.3, *CAR)
    assert d == 0.0 and math.isnan(nx)


def car_ttc(p1, v1, p2, v2, horizon=np.inf):
    (x1, y1, h1), (x2, y2, h2) = p1, p2
    return float(ttc_boxes(x1, y1, h1, *CAR, *v1, x2, y2, h2, *CAR, *v2, horizon=horizon))


def test_ttc_hand_cases():
    # head-on: gap 30 - 4.5 = 25.5 m closing at 20 m/s
    assert car_ttc((0, 0, 0), (10, 0), (30, 0, math.pi), (-10, 0)) == pytest.approx(1.275)
    # rear-end on a stopped car: gap 15.5 m at 10 m/s
    assert car_ttc((0, 0, 0), (10, 0), (20, 0, 0), (0, 0)) == pytest.approx(1.55)
    # crossing: ego north from (0,-25), other west from (30,0), both 10 m/s; the x overlap starts
    # at (30 - 2.25 - 0.9) / 10 = 2.685 s, the y overlap already at 2.185 s and lasts to 2.815 s
    assert car_ttc((0, -25, math.pi / 2), (0, 10), (30, 0, math.pi), (-10, 0)) == pytest.approx(2.685)
    # the same crossing with the other car 7 m further: the ego has left before it arrives
    assert car_ttc((0, -25, math.pi / 2), (0, 10), (37, 0, math.pi), (-10, 0)) == math.inf
    # parallel lanes 3.5 m apart, one overtaking: never touch
    assert car_ttc((0, 0, 0), (15, 0), (10, 3.5, 0), (10, 0)) == math.inf
    # overlapping now: 0; diverging: inf
    assert car_ttc((0, 0, 0), (0, 0), (3, 0.5, 0.2), (5, 5)) == 0.0
    assert car_ttc((0, 0, 0), (-10, 0), (20, 0, 0), (10, 0)) == math.inf
    # beyond the horizon: inf
    assert car_ttc((0, 0, 0), (10, 0), (20, 0, 0), (0, 0), horizon=1.0) == math.inf


def test_ttc_is_first_contact_by_time_stepping():
    rng = np.random.default_rng(4)
    n = 300
    a, b = random_boxes(rng, n, 15.0), random_boxes(rng, n, 15.0)
    va, vb = rng.normal(0, 5, (2, n)), rng.normal(0, 5, (2, n))
    t = ttc_boxes(*a, *va, *b, *vb)
    assert np.isfinite(t).sum() > 30 and np.isinf(t).sum() > 30

    def dist_at(k, time):
        box_a = (a[0][k] + va[0][k] * time, a[1][k] + va[1][k] * time, a[2][k], a[3][k], a[4][k])
        box_b = (b[0][k] + vb[0][k] * time, b[1][k] + vb[1][k] * time, b[2][k], b[3][k], b[4][k])
        return box_box_distance(*box_a, *box_b)

    for k in range(n):
        times = np.linspace(0.0, min(t[k], 20.0), 200)
        gaps = dist_at(k, times)
        if np.isfinite(t[k]):
            assert gaps[-1] <= 1e-9
            if t[k] > 0:
                assert (gaps[:-1] > 0).all()
        else:
            assert (gaps > 0).all()


def test_ttc_invariance_and_symmetry():
    rng = np.random.default_rng(5)
    n = 200
    a, b = random_boxes(rng, n, 15.0), random_boxes(rng, n, 15.0)
    va, vb = rng.normal(0, 5, (2, n)), rng.normal(0, 5, (2, n))
    t = ttc_boxes(*a, *va, *b, *vb)
    np.testing.assert_allclose(ttc_boxes(*b, *vb, *a, *va), t, rtol=1e-9)
    theta, tx, ty = -2.1, 500.0, 80.0
    c, s = math.cos(theta), math.sin(theta)

    def move(box, v):
        x, y, psi, length, width = box
        return (c * x - s * y + tx, s * x + c * y + ty, psi + theta, length, width,
                c * v[0] - s * v[1], s * v[0] + c * v[1])

    moved = ttc_boxes(*move(a, va), *move(b, vb))
    assert (np.isinf(moved) == np.isinf(t)).all()
    np.testing.assert_allclose(moved[np.isfinite(t)], t[np.isfinite(t)], rtol=1e-7, atol=1e-9)


def test_same_group_pairs_lists_every_pair_once():
    group = np.array([3, 1, 3, 3, 2, 1, 7])
    i, j = same_group_pairs(group)
    got = {tuple(sorted(p)) for p in zip(i.tolist(), j.tolist(), strict=True)}
    want = {(a, b) for a in range(7) for b in range(a + 1, 7) if group[a] == group[b]}
    assert got == want and len(i) == len(want)
    assert same_group_pairs(np.array([5]))[0].size == 0


def test_axis_intervals_fast_path_without_resting_axes_equals_the_general_path():
    """No axis at rest takes the branch without np.where: the same times as with one at rest added."""
    from risk_labels.geometry import _intersect_axis_intervals

    rng = np.random.default_rng(4)
    n = 2000
    axes = [(rng.normal(0, 5, n), rng.normal(0, 3, n), -rng.uniform(0.5, 3, n), rng.uniform(0.5, 3, n))
            for _ in range(4)]
    padded = [(np.r_[p, 0.3], np.r_[s, 0.0], np.r_[lo, -1.0], np.r_[hi, 1.0]) for p, s, lo, hi in axes]
    fast = _intersect_axis_intervals(axes)
    general = _intersect_axis_intervals(padded)  # one resting axis entry: the np.where path for all
    assert np.array_equal(fast[0], general[0][:n]) and np.array_equal(fast[1], general[1][:n])
    assert general[0][n] == -np.inf and general[1][n] == np.inf  # at rest inside: always in contact
