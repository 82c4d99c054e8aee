"""Integrated risk: fast kernel == reference loop, physical properties, grid convergence."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from risk_labels.config import GridConfig, RiskLabelConfig
from risk_labels.drf import curvature_from_track
from risk_labels.integrated import integrated_risk
from risk_labels.reference import integrated_risk_reference
from risk_labels.types import AgentStates

CFG = RiskLabelConfig()


def scene(rows, curvature=None, group=None):
    """rows: (x, y, psi, speed, length, width, type)."""
    x, y, psi, v, length, width, kind = (np.array(c) for c in zip(*rows, strict=True))
    return AgentStates(
        x=x.astype(float), y=y.astype(float), vx=v * np.cos(psi), vy=v * np.sin(psi), psi=psi.astype(float),
        length=length.astype(float), width=width.astype(float), agent_type=kind,
        curvature=None if curvature is None else np.asarray(curvature, dtype=float),
        group=None if group is None else np.asarray(group),
    )


def random_scene(rng, n, groups=3, extent=40.0):
    return AgentStates(
        x=rng.uniform(-extent, extent, n), y=rng.uniform(-extent, extent, n),
        vx=rng.normal(0, 6, n), vy=rng.normal(0, 6, n), psi=rng.uniform(-np.pi, np.pi, n),
        length=rng.uniform(3.5, 12.0, n), width=rng.uniform(1.6, 2.6, n),
        agent_type=rng.choice(["car", "truck", "bicycle", "pedestrian", "motorcycle"], n),
        curvature=rng.uniform(-0.25, 0.25, n) * (rng.random(n) < 0.7), group=rng.integers(0, groups, n),
    )


def real_states(path, frames):
    from risk_labels.recordings import load_recording

    rec = load_recording(path)
    kappa = curvature_from_track(rec.x, rec.y, rec.psi, rec.valid, CFG.drf)
    a, t = np.nonzero(rec.valid[:, frames])
    f = np.asarray(frames)[t]
    return AgentStates(
        x=rec.x[a, f], y=rec.y[a, f], vx=rec.vx[a, f], vy=rec.vy[a, f], psi=rec.psi[a, f],
        length=rec.length[a], width=rec.width[a], agent_type=rec.agent_type[a], curvature=kappa[a, f],
        group=f.astype(np.int64),
    )


def assert_same(fast, ref):
    np.testing.assert_allclose(fast, ref, rtol=1e-9, atol=1e-12 * max(1.0, float(np.max(np.abs(ref)))))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_fast_equals_reference_on_random_scenes(seed):
    rng = np.random.default_rng(seed)
    states = random_scene(rng, 24)
    ref = integrated_risk_reference(states, CFG)
    assert np.count_nonzero(ref) >= 3  # the scene really interacts
    assert_same(integrated_risk(states, CFG), ref)
    # tiny chunks (one pair at a time) give the same numbers
    tiny = dataclasses.replace(CFG, grid=GridConfig(step=CFG.grid.step, chunk_points=1))
    assert_same(integrated_risk(states, tiny), ref)


def test_fast_equals_reference_on_real_frames(gl_recording_path):
    states = real_states(gl_recording_path, [400, 1200, 2000])
    ref = integrated_risk_reference(states, CFG)
    assert np.count_nonzero(ref) >= 5
    assert_same(integrated_risk(states, CFG), ref)


def test_lone_agent_and_groups():
    lone = scene([(0, 0, 0.3, 10.0, 4.5, 1.8, "car")])
    assert integrated_risk(lone, CFG).tolist() == [0.0]
    assert integrated_risk_reference(lone, CFG).tolist() == [0.0]
    # a leader 8 m ahead, but in another group (another frame): no interaction
    pair = [(0, 0, 0.0, 10.0, 4.5, 1.8, "car"), (8, 0, 0.0, 0.0, 4.5, 1.8, "car")]
    assert integrated_risk(scene(pair, group=[0, 1]), CFG).tolist() == [0.0, 0.0]
    assert integrated_risk(scene(pair, group=[5, 5]), CFG)[0] > 0.0


def test_stationary_obstacle_ahead_gives_base_risk():
    # both stopped: only the base term is left in the cost, and the stopped ego still looks 6 m ahead
    states = scene([(0, 0, 0.0, 0.0, 4.5, 1.8, "car"), (7, 0, 0.0, 0.0, 4.5, 1.8, "car")])
    r = integrated_risk(states, CFG)
    assert r[0] > 0.0
    base_only = dataclasses.replace(CFG, cost=dataclasses.replace(CFG.cost, w_a=0.0, w_r=0.0))
    np.testing.assert_allclose(integrated_risk(states, base_only), r, rtol=1e-12)  # nothing moves


def test_risk_rises_as_a_follower_closes_on_a_stopped_leader():
    gaps = np.arange(30.0, 1.0, -1.0)  # bumper-to-bumper gap, m
    rows, group = [], []
    for k, gap in enumerate(gaps):
        rows += [(0.0, 0.0, 0.0, 10.0, 4.5, 1.8, "car"), (4.5 + gap, 0.0, 0.0, 0.0, 4.5, 1.8, "car")]
        group += [k, k]
    r = integrated_risk(scene(rows, group=group), CFG)[0::2]
    # 0 while the leader is beyond the field's look-ahead, then strictly rising as the gap closes
    reach = np.flatnonzero(r > 0.0)
    assert reach.size > 10 and np.all(r[: reach[0]] == 0.0)
    assert np.all(np.diff(r[reach[0]:]) > 0.0)


def test_obstacles_behind_or_far_aside_add_almost_nothing():
    ego = (0.0, 0.0, 0.0, 10.0, 4.5, 1.8, "car")
    ahead = (15.0, 0.0, 0.0, 5.0, 4.5, 1.8, "car")
    base = integrated_risk(scene([ego, ahead]), CFG)[0]
    for other in ((-12.0, 0.0, 0.0, 12.0, 4.5, 1.8, "car"), (10.0, 15.0, 0.0, 10.0, 4.5, 1.8, "car"),
                  (10.0, -15.0, np.pi, 10.0, 4.5, 1.8, "truck")):
        r = integrated_risk(scene([ego, ahead, other]), CFG)[0]
        assert abs(r - base) <= 1e-3 * base


def test_rotation_and_translation_invariance():
    rng = np.random.default_rng(7)
    states = random_scene(rng, 30, groups=2, extent=25.0)
    r = integrated_risk(states, CFG)
    assert np.count_nonzero(r) >= 5
    rot, dx, dy = 1.234, 5312.7, -871.3
    c, s = np.cos(rot), np.sin(rot)
    moved = dataclasses.replace(
        states, x=c * states.x - s * states.y + dx, y=s * states.x + c * states.y + dy,
        vx=c * states.vx - s * states.vy, vy=s * states.vx + c * states.vy, psi=states.psi + rot,
    )
    np.testing.assert_allclose(integrated_risk(moved, CFG), r, rtol=1e-9, atol=1e-12 * r.max())


def test_straight_paths_when_curvature_is_missing():
    states = scene([(0, 0, 0.0, 8.0, 4.5, 1.8, "car"), (12, 1.0, 0.0, 3.0, 4.5, 1.8, "car")])
    zero = dataclasses.replace(states, curvature=np.zeros(2))
    np.testing.assert_array_equal(integrated_risk(states, CFG), integrated_risk(zero, CFG))


def _changes_when_halving(states, step):
    coarse = integrated_risk(states, dataclasses.replace(CFG, grid=GridConfig(step=step)))
    fine = integrated_risk(states, dataclasses.replace(CFG, grid=GridConfig(step=step / 2)))
    return coarse, fine


def test_halving_the_grid_step_changes_risk_little_on_constructed_scenes():
    # car following, side by side, queue with a small gap, crossing at an angle, curved approach
    rows = [(0, 0, 0.0, 9.0, 4.6, 1.9, "car"), (14, 0.3, 0.05, 6.0, 4.4, 1.8, "car"),
            (1.0, 3.4, 0.0, 8.0, 4.8, 2.0, "car"), (20.0, 6.0, -1.2, 5.0, 4.5, 1.8, "car"),
            (30, -8, 2.0, 3.0, 11.0, 2.5, "truck")]
    states = scene(rows, curvature=[0.01, -0.03, 0.0, 0.05, 0.0])
    coarse, fine = _changes_when_halving(states, CFG.grid.step)
    big = fine > 0.05 * fine.max()
    assert big.sum() >= 3
    assert np.all(np.abs(coarse - fine)[big] <= 0.02 * fine[big])


def test_halving_the_grid_step_changes_risk_little_on_real_frames(gl_recording_path):
    states = real_states(gl_recording_path, list(range(100, 3000, 300)))
    coarse, fine = _changes_when_halving(states, CFG.grid.step)
    assert np.count_nonzero(fine) >= 20
    # total over all agent-frames, and each agent but those with a negligible risk (< 1 % of the median)
    assert abs(coarse.sum() - fine.sum()) <= 0.02 * fine.sum()
    big = fine >= 0.01 * np.median(fine[fine > 0])
    assert big.sum() >= 20
    assert np.all(np.abs(coarse - fine)[big] <= 0.02 * fine[big])


def test_matches_a_brute_force_world_grid_integral():
    # independent of the lattices and of culling: DRF x CostMap on a fine world grid
    from risk_labels.cost import cost_map, masses_of
    from risk_labels.drf import drf_value, path_coordinates

    rows = [(0.0, 0.0, 0.3, 9.0, 4.6, 1.9, "car"), (13.0, 5.5, 0.4, 4.0, 4.4, 1.8, "car"),
            (2.0, 3.6, 0.25, 7.0, 4.8, 2.0, "car"), (8.0, -6.0, 1.6, 3.0, 10.0, 2.5, "truck")]
    states = scene(rows, curvature=[0.04, 0.0, -0.02, 0.0])
    fast = integrated_risk(states, CFG)[0]
    step = 0.05
    gx, gy = np.meshgrid(np.arange(-12.0, 40.0, step) + step / 2, np.arange(-20.0, 30.0, step) + step / 2)
    s, t = path_coordinates(gx, gy, 0.0, 0.0, 0.3, 4.6, 0.04)
    field = drf_value(s, t, 9.0, 0.04, CFG.drf)
    mass = masses_of(states.agent_type, CFG.cost)
    obstacles = [(states.x[j], states.y[j], states.psi[j], states.length[j], states.width[j],
                  states.vx[j], states.vy[j], mass[j]) for j in (1, 2, 3)]
    brute = np.sum(field * cost_map(gx, gy, states.vx[0], states.vy[0], obstacles, CFG.cost)) * step * step
    assert brute > 0.0
    assert fast == pytest.approx(brute, rel=1e-3)  # measured 5e-5


def test_pair_blocks_and_one_big_group_give_the_same_numbers(monkeypatch):
    import risk_labels.integrated as integrated

    rng = np.random.default_rng(11)
    states = random_scene(rng, 40, groups=1, extent=30.0)
    whole = integrated_risk(states, CFG)
    monkeypatch.setattr(integrated, "PAIR_BLOCK", 7)  # many ego slices, splitting the single group
    np.testing.assert_allclose(integrated_risk(states, CFG), whole, rtol=1e-12, atol=0.0)


def test_bad_input_is_named():
    states = scene([(0, 0, 0.0, 8.0, 4.5, 1.8, "car"), (10, 0, 0.0, 3.0, 4.5, 1.8, "car")])
    broken = dataclasses.replace(states, y=np.array([0.0, np.nan]))
    with pytest.raises(ValueError, match=r"AgentStates.y\[1\] = nan"):
        integrated_risk(broken, CFG)
    with pytest.raises(ValueError, match=r"AgentStates.width\[0\]"):
        integrated_risk(dataclasses.replace(states, width=np.array([0.0, 1.8])), CFG)
    with pytest.raises(ValueError, match="unknown agent type"):
        integrated_risk(dataclasses.replace(states, agent_type=np.array(["car", "tram"])), CFG)
    empty = states.take(np.array([], dtype=np.int64))
    assert integrated_risk(empty, CFG).shape == (0,)
