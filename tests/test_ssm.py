"""Surrogate safety measures: loop oracles, hand-computed cases, symmetry and invariance."""

from __future__ import annotations

import math

import numpy as np
import pytest

from risk_labels import reference, ssm
from risk_labels.config import SSMConfig
from risk_labels.types import AgentStates

CFG = SSMConfig()
FAST_AND_REFERENCE = [
    (ssm.ttc, reference.ttc_reference),
    (ssm.thw, reference.thw_reference),
    (ssm.drac, reference.drac_reference),
    (ssm.pet_predicted, reference.pet_reference),
]


def cars(*agents, group=None):
    """AgentStates of 4.5 x 1.8 m cars from (x, y, heading, speed along the heading)."""
    a = np.array(agents, dtype=np.float64)
    n = len(agents)
    return AgentStates(x=a[:, 0], y=a[:, 1], vx=a[:, 3] * np.cos(a[:, 2]), vy=a[:, 3] * np.sin(a[:, 2]),
                       psi=a[:, 2], length=np.full(n, 4.5), width=np.full(n, 1.8),
                       agent_type=np.array(["car"] * n), group=None if group is None else np.asarray(group))


def random_scene(rng, n=24, groups=3, spread=30.0):
    return AgentStates(
        x=rng.uniform(-spread, spread, n), y=rng.uniform(-spread, spread, n),
        vx=rng.normal(0, 6, n), vy=rng.normal(0, 6, n), psi=rng.uniform(-np.pi, np.pi, n),
        length=rng.uniform(3, 6, n), width=rng.uniform(1.5, 2.5, n), agent_type=np.array(["car"] * n),
        group=rng.integers(0, groups, n),
    )


def assert_same(a, b, rtol=1e-9):
    a, b = np.asarray(a), np.asarray(b)
    assert a.shape == b.shape
    assert (np.isinf(a) == np.isinf(b)).all()
    fin = np.isfinite(a)
    np.testing.assert_allclose(a[fin], b[fin], rtol=rtol, atol=1e-12)


@pytest.mark.parametrize(("fast", "reference"), FAST_AND_REFERENCE)
def test_fast_equals_reference_on_random_scenes(fast, reference):
    rng = np.random.default_rng(10)
    values = []
    for _ in range(8):
        s = random_scene(rng)
        got = fast(s, CFG)
        assert_same(got, reference(s, CFG))
        values.append(got)
    values = np.concatenate(values)
    # the scenes exercise both the "some interaction" and the "none" cases
    none = np.isinf(values) | (values == 0)
    assert none.any() and (~none).any()


@pytest.fixture(scope="module")
def real_frames(gl_recording_path):
    from risk_labels.recordings import load_recording, states_at_frames

    rec = load_recording(gl_recording_path)
    busy = np.sort(np.argsort(-rec.valid.sum(axis=0), kind="stable")[:12])
    spread = np.arange(0, rec.num_frames, max(rec.num_frames // 12, 1))[:12]
    return states_at_frames(rec, np.unique(np.r_[busy, spread]))[0]


@pytest.mark.parametrize(("fast", "reference"), FAST_AND_REFERENCE)
def test_fast_equals_reference_on_real_frames(real_frames, fast, reference):
    assert_same(fast(real_frames, CFG), reference(real_frames, CFG))


def test_ttc_hand_cases():
    # rear-end on a stopped car 20 m ahead: gap 15.5 m at 10 m/s
    assert ssm.ttc(cars((0, 0, 0, 10), (20, 0, 0, 0)), CFG) == pytest.approx([1.55, 1.55])
    # head-on at 10 m/s each, 30 m apart: 25.5 m at 20 m/s
    assert ssm.ttc(cars((0, 0, 0, 10), (30, 0, math.pi, 10)), CFG) == pytest.approx([1.275, 1.275])
    # crossing (see test_geometry): first contact at 2.685 s
    assert ssm.ttc(cars((0, -25, math.pi / 2, 10), (30, 0, math.pi, 10)), CFG) == pytest.approx([2.685] * 2)
    # parallel lanes, same speed; overlapping now; diverging
    assert ssm.ttc(cars((0, 0, 0, 10), (0, 3.5, 0, 10)), CFG).tolist() == [math.inf] * 2
    assert ssm.ttc(cars((0, 0, 0, 10), (2, 1, 0.3, 0)), CFG).tolist() == [0.0, 0.0]
    assert ssm.ttc(cars((0, 0, math.pi, 10), (20, 0, 0, 10)), CFG).tolist() == [math.inf] * 2
    # beyond the horizon: 155 m at 10 m/s takes 15.5 s > 10 s
    assert ssm.ttc(cars((0, 0, 0, 10), (160, 0, 0, 0)), CFG).tolist() == [math.inf] * 2


def test_thw_hand_cases():
    # follower at 10 m/s, leader 20 m ahead: 15.5 m bumper to bumper
    assert ssm.thw(cars((0, 0, 0, 10), (20, 0, 0, 8)), CFG) == pytest.approx([1.55, math.inf])
    # leader offset 2 m: its near side is 1.1 m off the axis, inside 0.9 + 0.5 -> still a leader
    assert ssm.thw(cars((0, 0, 0, 10), (20, 2.0, 0, 8)), CFG)[0] == pytest.approx(1.55)
    # car in the adjacent lane (3.5 m): not a leader
    assert ssm.thw(cars((0, 0, 0, 10), (20, 3.5, 0, 8)), CFG)[0] == math.inf
    # the nearest of two leaders counts; a stopped ego has no headway
    assert ssm.thw(cars((0, 0, 0, 10), (40, 0, 0, 8), (14.5, 0.3, 0, 8)), CFG)[0] == pytest.approx(1.0)
    assert ssm.thw(cars((0, 0, 0, 0.0), (20, 0, 0, 8)), CFG)[0] == math.inf
    # a leader crossing the corridor sideways: its near side (width 1.8) is at 20 - 0.9
    assert ssm.thw(cars((0, 0, 0, 5), (20, 0, math.pi / 2, 8)), CFG)[0] == pytest.approx((19.1 - 2.25) / 5)
    # corridor is along the ego's heading, whatever the direction of travel of the scene
    assert ssm.thw(cars((0, 0, math.pi / 2, 10), (0, 20, math.pi / 2, 8)), CFG)[0] == pytest.approx(1.55)


def moving(*agents, group=None):
    """4.5 x 1.8 m cars from (x, y, heading, vx, vy): velocity need not follow the heading."""
    a = np.array(agents, dtype=np.float64)
    n = len(agents)
    return AgentStates(x=a[:, 0], y=a[:, 1], vx=a[:, 3], vy=a[:, 4], psi=a[:, 2], length=np.full(n, 4.5),
                       width=np.full(n, 1.8), agent_type=np.array(["car"] * n),
                       group=None if group is None else np.asarray(group))


def test_drac_golden_values_from_the_definition():
    """|dv|^2 / (2 DTC), DTC measured by hand along the relative velocity (4.5 x 1.8 m cars)."""
    # rear-end: follower 10 m/s, leader 5 m/s, bumper gap 20 - 4.5 = 15.5 m: 5^2 / (2 * 15.5)
    assert ssm.drac(cars((0, 0, 0, 10), (20, 0, 0, 5)), CFG) == pytest.approx([25 / 31, 25 / 31])
    # head-on at 10 m/s each, gap 25.5 m: 20^2 / (2 * 25.5)
    assert ssm.drac(cars((0, 0, 0, 10), (30, 0, math.pi, 10)), CFG)[0] == pytest.approx(400 / 51)
    # oblique: ego at rest, other (heading 0) at (10, 6) sliding at (-4, -3) m/s, |dv| = 5.
    # Its rear-left corner (7.75, 5.1) meets the ego's top edge y = 0.9 after s = (5.1 - 0.9) / 3
    # = 1.4 s, at x = 7.75 - 4 * 1.4 = 2.15 <= 2.25 (on the edge): DTC = 5 * 1.4 = 7 m.
    assert ssm.drac(moving((0, 0, 0, 0, 0), (10, 6, 0, -4, -3)), CFG) == pytest.approx([25 / 14] * 2)
    # 0.5 m higher: the corner (7.75, 5.6) meets y = 0.9 at s = 4.7 / 3 s, x = 1.483 (on the
    # edge; the x = 2.25 side is passed earlier but above the ego): DTC = 5 * 4.7 / 3 m
    higher = moving((0, 0, 0, 0, 0), (10, 6.5, 0, -4, -3))
    assert ssm.drac(higher, CFG)[0] == pytest.approx(25 / (2 * 5 * 4.7 / 3))
    # a stopped car beside a crossing ego's path: closing along the shortest segment, but the
    # ego's strip x in [-0.9, 0.9] never reaches x = 17.75, so no collision course: 0
    assert ssm.drac(cars((0, -20, math.pi / 2, 10), (20, 0, math.pi, 0)), CFG).tolist() == [0.0, 0.0]
    # opening gap and parallel lanes at one speed: 0; overlapping with closing centres: inf
    assert ssm.drac(cars((0, 0, 0, 5), (20, 0, 0, 10)), CFG).tolist() == [0.0, 0.0]
    assert ssm.drac(cars((0, 0, 0, 10), (0, 3.5, 0, 10)), CFG).tolist() == [0.0, 0.0]
    assert ssm.drac(cars((0, 0, 0, 5), (3, 0, 0, 0)), CFG).tolist() == [math.inf] * 2
    # no horizon: a far collision course still counts (155.5 m gap at 10 m/s)
    assert ssm.drac(cars((0, 0, 0, 10), (160, 0, 0, 0)), CFG)[0] == pytest.approx(100 / 311)


def test_drac_is_relative_speed_over_twice_the_contact_time():
    """On a collision course DTC = |dv| * TTC, so DRAC = |dv| / (2 TTC) (TTC from ssm.ttc)."""
    rng = np.random.default_rng(14)
    cfg = SSMConfig(ttc_horizon_s=1e9)
    hits = 0
    for _ in range(6):
        s = random_scene(rng, n=20, groups=2)
        ttc, drac = ssm.ttc_pairwise(s, cfg), ssm.drac_pairwise(s, cfg)
        dv = np.hypot(s.vx[:, None] - s.vx[None, :], s.vy[:, None] - s.vy[None, :])
        ahead = np.isfinite(ttc) & (ttc > 0)
        with np.errstate(divide="ignore", invalid="ignore"):
            np.testing.assert_allclose(drac[ahead], dv[ahead] / (2 * ttc[ahead]), rtol=1e-9)
        assert (drac[np.isinf(ttc)] == 0).all()
        hits += int(ahead.sum())
    assert hits > 20


def test_pet_hand_cases():
    # crossing, 10 m/s each: the ego occupies the 1.8 x 1.8 m conflict square during
    # [2.185, 2.815] s, the other car (from x = 50) during [4.685, 5.315] s
    got = ssm.pet_predicted(cars((0, -25, math.pi / 2, 10), (50, 0, math.pi, 10)), CFG)
    assert got == pytest.approx([1.87, 1.87])
    # both in the conflict area together: collision course
    assert ssm.pet_predicted(cars((0, -25, math.pi / 2, 10), (25, 0, math.pi, 10)), CFG).tolist() == [0.0] * 2
    # parallel lanes, diverging, and paths that meet only beyond the horizon
    assert ssm.pet_predicted(cars((0, 0, 0, 10), (0, 3.5, 0, 10)), CFG).tolist() == [math.inf] * 2
    assert ssm.pet_predicted(cars((0, 0, math.pi, 10), (20, 0, 0, 10)), CFG).tolist() == [math.inf] * 2
    slow = cars((0, -25, math.pi / 2, 1), (150, 0, math.pi, 1))
    assert ssm.pet_predicted(slow, CFG).tolist() == [math.inf] * 2


def test_pairwise_forms_are_consistent():
    rng = np.random.default_rng(11)
    s = random_scene(rng, n=18, groups=2)
    same = s.group[:, None] == s.group[None, :]
    np.fill_diagonal(same, False)
    for pairwise, agg, fill, reduce in (
        (ssm.ttc_pairwise, ssm.ttc, np.inf, np.min),
        (ssm.thw_pairwise, ssm.thw, np.inf, np.min),
        (ssm.drac_pairwise, ssm.drac, 0.0, np.max),
        (ssm.pet_predicted_pairwise, ssm.pet_predicted, np.inf, np.min),
    ):
        m = pairwise(s, CFG)
        assert m.shape == (s.n, s.n)
        assert (m[~same] == fill).all()
        rows = reduce(np.where(same, m, fill), axis=1)
        assert_same(rows, agg(s, CFG), rtol=0)
        if pairwise is not ssm.thw_pairwise:
            assert_same(m, m.T, rtol=0)


def test_alone_and_empty():
    one = cars((0, 0, 0, 10))
    assert ssm.ttc(one, CFG).tolist() == [math.inf]
    assert ssm.thw(one, CFG).tolist() == [math.inf]
    assert ssm.drac(one, CFG).tolist() == [0.0]
    assert ssm.pet_predicted(one, CFG).tolist() == [math.inf]
    # different groups never interact
    apart = cars((0, 0, 0, 10), (20, 0, 0, 0), group=[0, 1])
    assert ssm.ttc(apart, CFG).tolist() == [math.inf] * 2
    empty = random_scene(np.random.default_rng(0), n=0)
    assert ssm.ttc(empty, CFG).shape == (0,)


def test_translation_and_rotation_invariance():
    rng = np.random.default_rng(12)
    s = random_scene(rng, n=30, groups=2)
    theta, tx, ty = 2.3, -700.0, 1500.0
    c, si = math.cos(theta), math.sin(theta)
    moved = AgentStates(
        x=c * s.x - si * s.y + tx, y=si * s.x + c * s.y + ty,
        vx=c * s.vx - si * s.vy, vy=si * s.vx + c * s.vy, psi=s.psi + theta,
        length=s.length, width=s.width, agent_type=s.agent_type, group=s.group,
    )
    for fn in (ssm.ttc, ssm.thw, ssm.drac, ssm.pet_predicted):
        assert_same(fn(moved, CFG), fn(s, CFG), rtol=1e-6)


def test_chunking_does_not_change_results():
    rng = np.random.default_rng(13)
    s = random_scene(rng, n=40, groups=3)
    tiny = SSMConfig(chunk_pairs=7)
    for fn in (ssm.ttc, ssm.thw, ssm.drac, ssm.pet_predicted):
        assert_same(fn(s, tiny), fn(s, CFG), rtol=0)


def _ttc_by_ray_casting(states: AgentStates, horizon: float) -> np.ndarray:
    """(N, N) TTC from an independent construction: DTC by corner rays (reference.dtc_loop) / |dv|."""
    out = np.full((states.n, states.n), np.inf)
    for i in range(states.n):
        for j in reference.others_in_group(states, i):
            a, b = reference.corners_of(states, i), reference.corners_of(states, j)
            if reference.convex_polygons_overlap_loop(a, b):
                out[i, j] = 0.0
                continue
            r = (float(states.vx[i] - states.vx[j]), float(states.vy[i] - states.vy[j]))
            speed = math.hypot(*r)
            t = reference.dtc_loop(a, b, r) / speed if speed > 0 else math.inf
            out[i, j] = t if t <= horizon else math.inf
    return out


def test_ttc_agrees_with_ray_casting_up_to_5_s(real_frames):
    """Box TTC (separating-axis contact intervals) equals DTC / |dv| from corner ray casting,
    pair by pair, on random scenes and real frames, with a 5 s horizon."""
    cfg = SSMConfig(ttc_horizon_s=5.0)
    rng = np.random.default_rng(15)
    finite = 0
    for s in [random_scene(rng, n=20, groups=2) for _ in range(4)] + [real_frames]:
        fast = ssm.ttc_pairwise(s, cfg)
        oracle = _ttc_by_ray_casting(s, 5.0)
        assert_same(fast, oracle, rtol=1e-9)
        finite += int(np.isfinite(fast).sum())
    assert finite > 20


def test_compiled_ttc_equals_the_vectorised_kernel_bit_for_bit():
    """ssm.ttc runs its pairs in a compiled loop; the numpy pair kernel it replaced
    (`_aggregate` over `_ttc_kernel`, chunked) must give the same bits, on random scenes
    (overlapping, closing, parallel, standing, NaN states) and across chunk sizes."""
    from risk_labels.ssm import _aggregate, _ttc_kernel

    rng = np.random.default_rng(41)
    finite = 0
    for trial in range(12):
        s = random_scene(rng, n=int(rng.integers(2, 40)), groups=int(rng.integers(1, 4)), spread=25.0)
        if trial % 3 == 0:
            s.vx[: len(s.vx) // 3] = 0.0  # standing agents: zero relative speed on some axes
            s.vy[: len(s.vy) // 3] = 0.0
        if trial % 4 == 1:
            s.x[0] = np.nan
        cfg = SSMConfig(chunk_pairs=int(rng.integers(1, 50)))
        got = ssm.ttc(s, cfg)
        want = _aggregate(s, cfg, _ttc_kernel, np.inf, np.minimum, symmetric=True)
        assert got.dtype == want.dtype and np.array_equal(got, want)
        finite += int(np.isfinite(got).sum())
    assert finite > 20  # closing pairs were met, not only infinities
