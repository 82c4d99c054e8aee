"""Driver Risk Field, path curvature and the dynamic cost: formulas and physical properties."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from risk_labels.config import ConfigError, CostConfig, DRFConfig, RiskLabelConfig, load_config
from risk_labels.cost import diffusion_weight, masses_of, obstacle_cost, point_box_distance
from risk_labels.drf import (
    arc_coordinates,
    curvature_from_track,
    drf_value,
    lookahead,
    path_coordinates,
    softplus_speed,
)

PAPER = load_config(RiskLabelConfig, Path(__file__).resolve().parents[1] / "configs" / "risk_paper.toml")
CFG = PAPER.drf  # the golden values below are derived by hand from the paper's constants
PAPER_COST = PAPER.cost


def test_calibrated_defaults_differ_from_the_paper_only_in_the_searched_constants():
    """configs/risk_paper.toml keeps the paper-literal constants; the code's defaults are the
    calibrated ones (bench/calibrate_risk.py): only the searched constants move."""
    searched = {"s_min", "d_s", "gamma_s", "v0", "k", "beta_w", "w0", "k_in", "k_out"}
    default = DRFConfig()
    moved = {f for f in searched | {"H0", "wheelbase", "kappa_max", "width_sigmas"}
             if getattr(default, f) != getattr(CFG, f)}
    assert moved == searched
    calibrated = CostConfig()
    paper = (PAPER_COST.w_b, PAPER_COST.w_a, PAPER_COST.w_r)
    assert (calibrated.w_b, calibrated.w_a, calibrated.w_r) != paper


def test_golden_values_of_the_formulas():
    # v = 10 m/s: v_tilde = 2 + ln(1 + e^16) / 2, s_max = 3 v_tilde
    v_tilde = 2.0 + np.log1p(np.exp(16.0)) / 2.0
    assert softplus_speed(10.0, CFG) == pytest.approx(v_tilde, rel=1e-12)
    s_max = 3.0 * v_tilde
    assert lookahead(10.0, CFG) == pytest.approx(s_max, rel=1e-12)
    # straight path, s = 5 m, t = 1 m: a = (s_max - 5)^2 / (s_max - 1)^2, sigma = 0.05 * 5 + 1
    # (the lateral Gaussian is lowered by its value exp(-n^2 / 2) at the n-sigma cut, n = 4)
    n = CFG.width_sigmas
    floor = np.exp(-0.5 * n**2)
    expected = ((s_max - 5.0) / (s_max - 1.0)) ** 2 * (np.exp(-1.0 / (2 * 1.25**2)) - floor)
    assert drf_value(5.0, 1.0, 10.0, 0.0, CFG) == pytest.approx(expected, rel=1e-12)
    # within s_min the height is H0; the field ends continuously at n sigma
    assert drf_value(0.5, 0.0, 10.0, 0.0, CFG) == pytest.approx(CFG.H0 * (1 - floor))
    sigma = 0.05 * 5.0 + 1.0
    assert drf_value(5.0, np.array([n - 1e-3, n, n + 0.5]) * sigma, 10.0, 0.0, CFG)[1:].tolist() == [0.0, 0.0]
    assert 0.0 < drf_value(5.0, (n - 1e-3) * sigma, 10.0, 0.0, CFG) < 1e-5


def test_zero_behind_the_bumper_and_beyond_lookahead():
    s_max = float(lookahead(8.0, CFG))
    assert drf_value(np.array([-3.0, -1e-9, 0.0]), 0.0, 8.0, 0.0, CFG).tolist() == [0.0, 0.0, 0.0]
    assert drf_value(s_max, 0.0, 8.0, 0.0, CFG) == 0.0
    assert drf_value(s_max + 5.0, 0.0, 8.0, 0.05, CFG) == 0.0
    assert drf_value(s_max - 0.5, 0.0, 8.0, 0.0, CFG) > 0.0


def test_lateral_symmetry_when_straight_and_wider_outside_a_turn():
    s = np.linspace(0.5, 20.0, 40)
    left = drf_value(s, 1.5, 8.0, 0.0, CFG)
    right = drf_value(s, -1.5, 8.0, 0.0, CFG)
    np.testing.assert_array_equal(left, right)
    # left turn: inside is t > 0, outside t < 0; the field spreads further outside
    kappa = 0.05
    inside = drf_value(s, 2.5, 8.0, kappa, CFG)
    outside = drf_value(s, -2.5, 8.0, kappa, CFG)
    assert np.all(outside[s > CFG.s_min] > inside[s > CFG.s_min])
    # mirror: a right turn of the same size is the mirror image
    np.testing.assert_allclose(drf_value(s, 2.5, 8.0, -kappa, CFG), outside, rtol=1e-15)


def test_lookahead_grows_with_speed_and_has_a_floor():
    v = np.array([0.0, 1.0, 2.0, 5.0, 10.0, 20.0])
    s_max = lookahead(v, CFG)
    assert np.all(np.diff(s_max) > 0)
    assert s_max[0] >= CFG.d_s * CFG.v0
    # the field reaches further for a faster car
    assert drf_value(25.0, 0.0, 15.0, 0.0, CFG) > 0.0 == drf_value(25.0, 0.0, 5.0, 0.0, CFG)


def test_arc_coordinates_on_a_circle():
    kappa = 0.1  # 10 m radius, left turn: centre at (0, 10)
    phi = np.linspace(0.0, 3.0, 7)
    for offset in (0.0, 2.0, -3.0):  # t > 0 = inside (towards the centre)
        radius = 10.0 - offset
        xe, ye = radius * np.sin(phi), 10.0 - radius * np.cos(phi)
        s, t = arc_coordinates(xe, ye, kappa)
        np.testing.assert_allclose(s, 10.0 * phi, atol=1e-12)
        np.testing.assert_allclose(t, offset, atol=1e-12)
    # straight limit
    s, t = arc_coordinates(np.array([3.0, -2.0]), np.array([1.0, 0.5]), 0.0)
    np.testing.assert_allclose(s, [3.0, -2.0], rtol=1e-15)
    np.testing.assert_allclose(t, [1.0, 0.5], rtol=1e-15)


def test_path_coordinates_start_at_the_front_bumper():
    s, t = path_coordinates(12.0, 5.0, 0.0, 5.0, 0.0, 4.0, 0.0)  # bumper at x = 2
    assert (float(s), float(t)) == pytest.approx((10.0, 0.0))
    s, t = path_coordinates(0.0, 10.0, 0.0, 0.0, np.pi / 2, 4.0, 0.0)  # heading north, bumper y = 2
    assert (float(s), float(t)) == pytest.approx((8.0, 0.0), abs=1e-12)


def _circle_track(radius, speed, frames, direction=1.0, noise=0.0, seed=0):
    rng = np.random.default_rng(seed)
    ang = direction * speed / radius * 0.1 * np.arange(frames)
    x = radius * np.sin(np.abs(ang)) * 1.0
    y = direction * radius * (1.0 - np.cos(ang))
    psi = ang + noise * rng.standard_normal(frames)
    return x[None], y[None], psi[None]


def test_curvature_recovers_a_circle_and_a_straight_line():
    valid = np.ones((1, 60), dtype=bool)
    for radius, direction in ((20.0, 1.0), (12.0, -1.0)):
        x, y, psi = _circle_track(radius, 8.0, 60, direction)
        kappa = curvature_from_track(x, y, psi, valid, CFG)
        settled = kappa[0, CFG.curvature_min_frames :]
        # heading change over chord length: 1/R up to the chord/arc ratio (< 0.1 % here)
        np.testing.assert_allclose(settled, direction / radius, rtol=2e-3)
        assert np.all(kappa[0, : CFG.curvature_min_frames] == 0.0)  # not enough history
    t = np.arange(60) * 0.1
    x, y = 3.0 + 7.0 * t * np.cos(0.4), -2.0 + 7.0 * t * np.sin(0.4)
    kappa = curvature_from_track(x[None], y[None], np.full((1, 60), 0.4), valid, CFG)
    assert np.all(kappa == 0.0)


def test_curvature_is_causal_clipped_and_zero_when_stopped_or_invalid():
    x, y, psi = _circle_track(15.0, 6.0, 50)
    valid = np.ones((1, 50), dtype=bool)
    full = curvature_from_track(x, y, psi, valid, CFG)
    part = curvature_from_track(x[:, :30], y[:, :30], psi[:, :30], valid[:, :30], CFG)
    np.testing.assert_array_equal(full[:, :30], part)  # uses the past only
    # a 10-frame history gives the recording's value at its last frame (the window fits in it)
    hist = curvature_from_track(x[:, 30:40], y[:, 30:40], psi[:, 30:40], valid[:, 30:40], CFG)
    assert hist[0, -1] == pytest.approx(full[0, 39], rel=1e-12)  # (cumulative sums round differently)
    tight = curvature_from_track(*_circle_track(2.0, 3.0, 50), valid, CFG)
    assert np.all(np.abs(tight) <= CFG.kappa_max + 1e-15) and tight.max() == CFG.kappa_max
    # a stopped car with a noisy heading gets 0
    rng = np.random.default_rng(1)
    still = curvature_from_track(
        np.full((1, 50), 4.0) + 0.01 * rng.standard_normal((1, 50)), np.zeros((1, 50)),
        0.2 * rng.standard_normal((1, 50)), valid, CFG,
    )
    assert np.all(still == 0.0)
    gap = valid.copy()
    gap[0, 20] = False
    kappa = curvature_from_track(x, y, psi, gap, CFG)
    assert kappa[0, 20] == 0.0 and np.all(kappa[0, 21 : 21 + CFG.curvature_min_frames] == 0.0)
    with pytest.raises(ValueError, match="same shape|one shape"):
        curvature_from_track(x, y, psi[:, :10], valid, CFG)


def test_config_validation_names_the_key():
    with pytest.raises(ConfigError, match="drf.w0"):
        load_config(DRFConfig, None, {"w0": -1.0})
    with pytest.raises(ConfigError, match="sigma_c"):
        CostConfig(sigma_c=0.0)


def test_cost_is_monotone_in_speeds_and_mass():
    cfg = PAPER_COST
    base = cfg.w_b * cfg.C_base
    assert obstacle_cost(0.0, 0.0, 0.0, 0.0, 1500.0, cfg) == pytest.approx(base)
    speeds = np.linspace(0.0, 20.0, 21)
    assert np.all(np.diff(obstacle_cost(0.0, 0.0, speeds, 0.0, 1500.0, cfg)) > 0)  # obstacle speed
    assert np.all(np.diff(obstacle_cost(speeds, 0.0, 0.0, 0.0, 1500.0, cfg)) > 0)  # closing speed
    masses = np.array([70.0, 250.0, 1500.0, 10000.0])
    assert np.all(np.diff(obstacle_cost(10.0, 0.0, 3.0, 1.0, masses, cfg)) > 0)
    # golden value
    expected = 1.0 + 0.1 * np.log1p(0.5 * 1500 * 25.0) + 0.5 * np.log1p(0.25 * 1500 * 50.0)
    assert obstacle_cost(0.0, 5.0, 5.0, 0.0, 1500.0, cfg) == pytest.approx(expected, rel=1e-12)
    kinds = np.array(["car", "truck", "pedestrian/bicycle"])
    np.testing.assert_array_equal(masses_of(kinds, cfg), [1500, 1e4, 90])
    with pytest.raises(ValueError, match="unknown agent type"):
        masses_of(np.array(["tram"]), cfg)


def test_diffusion_weight_is_one_on_the_box_and_ends_continuously():
    cfg = PAPER_COST
    floor = np.exp(-0.5 * cfg.support_sigmas**2)
    w = diffusion_weight(np.array([0.0, 1.0, 3.999, 4.0, 6.0]), cfg)
    np.testing.assert_allclose(w[:2], [1.0 - floor, np.exp(-0.5) - floor], rtol=1e-14)
    assert 0.0 < w[2] < 1e-5 and w[3] == 0.0 and w[4] == 0.0


def test_point_box_distance_zero_inside_and_exact_outside():
    # box 4 x 2 centred at (10, 5) heading 30 degrees
    psi = np.radians(30.0)
    c, s = np.cos(psi), np.sin(psi)

    def world(u, v):
        return 10.0 + c * u - s * v, 5.0 + s * u + c * v

    inside = [world(u, v) for u, v in ((0, 0), (1.9, 0.9), (-1.999, -0.999), (0.5, -0.3))]
    for px, py in inside:
        assert point_box_distance(px, py, 10.0, 5.0, psi, 4.0, 2.0) == 0.0
    cases = {(5.0, 0.0): 3.0, (0.0, -4.0): 3.0, (5.0, 5.0): np.hypot(3.0, 4.0),
             (-2.5, 1.5): np.hypot(0.5, 0.5)}
    for (u, v), d in cases.items():
        assert point_box_distance(*world(u, v), 10.0, 5.0, psi, 4.0, 2.0) == pytest.approx(d, rel=1e-12)
