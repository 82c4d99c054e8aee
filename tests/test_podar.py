"""PODAR: golden values of the official code, loop oracle, exact culling, physical properties."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from risk_labels.config import PodarConfig
from risk_labels.podar import num_steps, podar, podar_pairwise, predict_motion
from risk_labels.reference import podar_reference
from risk_labels.types import AgentStates

CFG = PodarConfig()
KMH30 = 30 / 3.6
TYPES = np.array(["car", "truck", "bus", "motorcycle", "bicycle", "pedestrian"])


def cars(*agents, group=None, types=None):
    """4.5 x 1.8 m agents from (x, y, heading, speed along the heading)."""
    a = np.array(agents, dtype=np.float64)
    n = len(agents)
    return AgentStates(x=a[:, 0], y=a[:, 1], vx=a[:, 3] * np.cos(a[:, 2]), vy=a[:, 3] * np.sin(a[:, 2]),
                       psi=a[:, 2], length=np.full(n, 4.5), width=np.full(n, 1.8),
                       agent_type=np.array(types or ["car"] * n),
                       group=None if group is None else np.asarray(group))


def random_scene(rng, n=16, groups=3, spread=35.0, motion=True):
    return AgentStates(
        x=rng.uniform(-spread, spread, n), y=rng.uniform(-spread, spread, n),
        vx=rng.normal(0, 6, n), vy=rng.normal(0, 6, n), psi=rng.uniform(-np.pi, np.pi, n),
        length=rng.uniform(3, 6, n), width=rng.uniform(1.5, 2.5, n), agent_type=rng.choice(TYPES, n),
        group=rng.integers(0, groups, n),
        accel=rng.normal(0, 2.5, n) if motion else None, yaw_rate=rng.normal(0, 0.3, n) if motion else None,
    )


GOLDEN = [
    # DESIGN.md section 3, from the official code
    (((0, 0, 0, 10), (20, 0, 0, 0)), 3.40883),
    (((0, -25, math.pi / 2, KMH30), (25, 0, math.pi, KMH30)), 1.90624),
    (((0, -25, math.pi / 2, KMH30), (15, 0, math.pi, KMH30)), 0.0065163),
]


@pytest.mark.parametrize(("agents", "expected"), GOLDEN)
def test_golden_values(agents, expected):
    s = cars(*agents)
    assert podar(s, CFG)[0] == pytest.approx(expected, rel=1e-4)
    assert podar_reference(s, CFG)[0] == pytest.approx(expected, rel=1e-4)
    assert podar_pairwise(s, CFG)[0, 1] == pytest.approx(expected, rel=1e-4)


def test_fast_equals_reference_on_random_scenes():
    rng = np.random.default_rng(20)
    values = []
    for k in range(6):
        s = random_scene(rng, motion=k % 2 == 0)
        got = podar(s, CFG)
        np.testing.assert_allclose(got, podar_reference(s, CFG), rtol=1e-9, atol=0)
        values.append(got)
    values = np.concatenate(values)
    assert (values > 1e-3).any() and (values < 0).any()  # both branches occur


def test_fast_equals_reference_on_real_frames(gl_recording_path):
    from risk_labels.recordings import load_recording, states_at_frames

    rec = load_recording(gl_recording_path)
    busy = np.sort(np.argsort(-rec.valid.sum(axis=0), kind="stable")[:4])
    s = states_at_frames(rec, np.unique(np.r_[busy, [100, 1500]]))[0]
    np.testing.assert_allclose(podar(s, CFG), podar_reference(s, CFG), rtol=1e-9, atol=0)


def test_culling_is_exact_on_a_whole_recording_slice(gl_recording_path):
    """The culled per-agent max equals the max over every pair evaluated in full."""
    from risk_labels.recordings import load_recording, states_at_frames

    rec = load_recording(gl_recording_path)
    s = states_at_frames(rec, np.arange(0, rec.num_frames, 10))[0]
    full = podar_pairwise(s, dataclasses.replace(CFG, chunk_pairs=50_000))
    same = s.group[:, None] == s.group[None, :]
    np.fill_diagonal(same, False)
    row_max = np.where(same, full, -np.inf).max(axis=1)
    row_max[~same.any(axis=1)] = 0.0
    np.testing.assert_array_equal(podar(s, CFG), row_max)
    np.testing.assert_array_equal(podar(s, dataclasses.replace(CFG, chunk_pairs=10)), row_max)


def test_culling_is_exact_on_random_dense_scenes():
    rng = np.random.default_rng(21)
    for _ in range(5):
        s = random_scene(rng, n=60, groups=2, spread=25.0)
        full = podar_pairwise(s, CFG)
        same = s.group[:, None] == s.group[None, :]
        np.fill_diagonal(same, False)
        np.testing.assert_array_equal(podar(s, CFG), np.where(same, full, -np.inf).max(axis=1))


def test_alone_empty_and_groups():
    assert podar(cars((0, 0, 0, 10)), CFG).tolist() == [0.0]
    assert podar_reference(cars((0, 0, 0, 10)), CFG).tolist() == [0.0]
    apart = cars((0, 0, 0, 10), (20, 0, 0, 0), group=[0, 1])
    assert podar(apart, CFG).tolist() == [0.0, 0.0]
    assert podar(random_scene(np.random.default_rng(0), n=0), CFG).shape == (0,)


def test_moving_away_branch_golden_value():
    """Two 4.5 x 1.8 m cars back to back, 30 m apart, each leaving at 10 m/s (ego heading pi).

    Derived by hand from the official get_risk_to_obj: v_o - v_e = (20, 0); the ego's rear
    bumper (x = 2.25 - 10 t) is the nearer one to the object's rear bumper (x = 27.75 + 10 t), at
    L = 25.5 + 20 t, so dv = -20 L / (L + 1e-5) and v' = 0.7 dv + 0.3 * 20 < 0 at every step:
    every risk_k < 0, the moving-away branch. damage_k (2 - c_k) 0.1 is largest (least negative)
    at t = 0, where c_0 = exp(-1.94 * 25.5) ~ 3e-22 rounds away against 2:
    0.1 * 2 * 0.05 * (1.8 + 1.8) * -(14 * 25.5 / (25.5 + 1e-5) - 6)^2 = -2.3039968...
    """
    s = cars((0, 0, math.pi, 10), (30, 0, 0, 10))
    expected = 0.1 * 2 * 0.05 * 3.6 * -((14 * 25.5 / (25.5 + 1e-5) - 6) ** 2)
    assert expected == pytest.approx(-2.3039968, abs=1e-7)
    np.testing.assert_allclose(podar(s, CFG), [expected, expected], rtol=1e-12)
    np.testing.assert_allclose(podar_reference(s, CFG), [expected, expected], rtol=1e-12)
    np.testing.assert_allclose(podar_pairwise(s, CFG)[0, 1], expected, rtol=1e-12)


def test_moving_away_from_a_stopped_ego_and_the_max_over_objects():
    """A stopped ego, one car leaving ahead of it along its axis at 8 m/s and one at 12 m/s.

    Object rear bumper at x = g - 2.25 + v t, ego front bumper at 2.25 (the nearer one), so
    dv = -v L / (L + 1e-5) with L = g - 4.5 + v t, v' = 0.3 v - 0.7 v L / (L + 1e-5) < 0 at every
    step; again the t = 0 term is the largest: 0.1 * 2 * 0.18 * -(v' at t = 0)^2 (the
    closeness c_0 = exp(-1.94 (g - 4.5)) is below 1e-7 here and enters as 2 - c_0). The agent's
    PODAR is the max over its objects, i.e. the less negative pair (the slower car). The two
    moving cars see each other with v' = 0.3 * 20 - 0.7 * 4 > 0 (the speed sum outweighs the
    4 m/s opening), so they are not in the moving-away branch.
    """
    s = cars((0, 0, 0, 0), (15, 0, 0, 8), (40, 0, 0, 12))

    def leaving(v, g):
        lead = g - 4.5
        vp = 0.3 * v - 0.7 * v * lead / (lead + 1e-5)
        c0 = math.exp(-1.94 * lead)
        return 0.18 * -(vp ** 2) * (2 - c0) * 0.1

    pair = podar_pairwise(s, CFG)
    np.testing.assert_allclose(pair[0, 1:], [leaving(8, 15), leaving(12, 40)], rtol=1e-12)
    got = podar(s, CFG)
    assert got[0] == pytest.approx(max(leaving(8, 15), leaving(12, 40)), rel=1e-12)
    assert got[0] < 0 and (got[1:] > 0).all()
    np.testing.assert_allclose(podar_reference(s, CFG), got, rtol=1e-12)


def test_far_apart_pair_underflows_to_zero_not_the_negative_branch():
    """Official branch test on the product: 500 m apart and leaving, exp(-1.94 * 495.5)
    underflows to 0, every risk_k = negative damage * 0 = -0.0 passes ">= 0", so the official
    code returns max(risk) = -0.0 (reported as 0.0) instead of 0.1 * 2 * damage ~ -2.3."""
    s = cars((0, 0, math.pi, 10), (500, 0, 0, 10))
    assert podar(s, CFG).tolist() == [0.0, 0.0]
    assert podar_reference(s, CFG).tolist() == [0.0, 0.0]
    assert podar_pairwise(s, CFG)[0, 1] == 0.0
    # 300 m apart nothing underflows: the moving-away branch again
    near = cars((0, 0, math.pi, 10), (300, 0, 0, 10))
    assert (podar(near, CFG) < -2).all()


def test_culling_is_exact_with_far_apart_agents():
    """Spread over 700 m (underflowing pairs next to ordinary ones), the culled max still equals
    the full pairwise max and the loop oracle."""
    rng = np.random.default_rng(23)
    for _ in range(2):
        s = random_scene(rng, n=24, groups=1, spread=350.0)
        s.x[:4] = rng.uniform(-5, 5, 4)  # a small cluster beside the far ones
        s.y[:4] = rng.uniform(-5, 5, 4)
        full = podar_pairwise(s, CFG)
        np.fill_diagonal(full, -np.inf)
        got = podar(s, CFG)
        np.testing.assert_array_equal(got, full.max(axis=1))
        np.testing.assert_allclose(got, podar_reference(s, CFG), rtol=1e-9, atol=0)


def test_closing_on_a_stopped_car_raises_risk_monotonically():
    gaps = [60, 40, 30, 20, 15, 10, 7]
    risks = [podar(cars((0, 0, 0, 10), (g, 0, 0, 0)), CFG)[0] for g in gaps]
    assert all(b > a for a, b in zip(risks, risks[1:], strict=False))
    faster = [podar(cars((0, 0, 0, v), (25, 0, 0, 0)), CFG)[0] for v in (2, 5, 10, 15)]
    assert all(b > a for a, b in zip(faster, faster[1:], strict=False))


def test_vulnerable_road_users_weigh_more():
    car = podar(cars((0, 0, 0, 10), (20, 0, 0, 0)), CFG)[0]
    bike = podar(cars((0, 0, 0, 10), (20, 0, 0, 0), types=["car", "bicycle"]), CFG)[0]
    # m_e s_e + m_o s_o: 1.8 + 1.8 for two cars, 1.8 + 0.09 * 50 with a bicycle (same geometry)
    assert bike / car == pytest.approx((1.8 + 0.09 * 50) / 3.6)


def test_translation_and_rotation_invariance():
    rng = np.random.default_rng(22)
    s = random_scene(rng, n=24, groups=2)
    theta, tx, ty = -1.2, 900.0, -300.0
    c, si = math.cos(theta), math.sin(theta)
    moved = dataclasses.replace(
        s, x=c * s.x - si * s.y + tx, y=si * s.x + c * s.y + ty, vx=c * s.vx - si * s.vy,
        vy=si * s.vx + c * s.vy, psi=s.psi + theta,
    )
    np.testing.assert_allclose(podar(moved, CFG), podar(s, CFG), rtol=1e-6, atol=1e-12)


def test_prediction_follows_the_official_recurrence():
    """Hand-derived states of the official traj_predition (dt = 0.1 s, t_k = k dt)."""
    s = AgentStates(x=np.zeros(4), y=np.zeros(4), vx=np.array([10.0, 10.0, 0.0, 0.0]), vy=np.zeros(4),
                    psi=np.zeros(4), length=np.full(4, 4.5), width=np.full(4, 1.8),
                    agent_type=np.array(["car"] * 4), accel=np.array([0.0, -5.0, 0.0, 2.0]),
                    yaw_rate=np.array([0.0, 0.5, 0.5, 0.5]))
    x, y, v, phi = predict_motion(s, CFG)
    assert x.shape == (4, num_steps(CFG)) == (4, 41)
    np.testing.assert_allclose(x[0], np.arange(41.0), rtol=1e-12)
    # braking at 5 m/s^2 from 10 m/s: v_k = 10 - 0.5 k reaches 0 at k = 20; from then on the
    # heading stays at phi_19 = 0.5 * 1.9, and every step adds 0 * dt - 5 dt^2 / 2 = -0.025 m
    np.testing.assert_allclose(v[1, :20], 10 - 0.5 * np.arange(20), rtol=1e-12)
    assert (v[1, 20:] == 0).all()
    np.testing.assert_allclose(phi[1, :20], 0.05 * np.arange(20), rtol=1e-12)
    assert (phi[1, 20:] == phi[1, 19]).all() and phi[1, 19] == pytest.approx(0.95)
    steps = np.hypot(np.diff(x[1]), np.diff(y[1]))
    np.testing.assert_allclose(steps[:20], 0.1 * (10 - 0.5 * np.arange(20)) - 0.025, rtol=1e-9)
    # the official creep back after the stop: 20 steps of 0.025 m against the frozen heading
    np.testing.assert_allclose([x[1, 40] - x[1, 20], y[1, 40] - y[1, 20]],
                               [-0.5 * math.cos(0.95), -0.5 * math.sin(0.95)], rtol=1e-9)
    # stopped from the start: k0 = 0, so the official index -1 sets every heading to the last
    # step's 0 + 0.5 * 4 = 2 rad; it does not move
    assert (phi[2] == 2.0).all() and (x[2] == 0).all() and (y[2] == 0).all()
    # starting from rest with a > 0: only t = 0 is stopped, it gets phi_40 = 2 rad, and the first
    # step (0 * dt + 2 dt^2 / 2 = 0.01 m) goes that way before the heading follows 0.5 t_k
    assert phi[3, 0] == 2.0 and phi[3, 1:] == pytest.approx(0.05 * np.arange(1, 41))
    assert (x[3, 1], y[3, 1]) == pytest.approx((0.01 * math.cos(2.0), 0.01 * math.sin(2.0)))


def test_unknown_type_is_a_clear_error():
    s = cars((0, 0, 0, 10), (20, 0, 0, 0), types=["car", "tram"])
    with pytest.raises(ValueError, match="tram"):
        podar(s, CFG)
