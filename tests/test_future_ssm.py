"""Predicted-future SSMs (model.future_ssm) against a plain-loop oracle built on the label's own
reference implementation (training.conflicts.label_window_reference), mode by mode."""

from __future__ import annotations

import math

import numpy as np
import pytest

from model.features import Segment
from model.future_ssm import MIN_HEADING_SPEED, MIN_TTC_S, future_ssm
from risk_labels.conflict_rule import ConflictConfig, WindowTracks
from training.conflicts import _ttc_reference, label_window_reference

DT = 0.1
H, F = 10, 30


def _segment(x, y, vx, vy, psi, types, valid=None) -> Segment:
    n = len(types)
    return Segment(id="s", dt=DT, agent_ids=[f"a{i}" for i in range(n)], agent_types=list(types),
                   length=np.full(n, 4.5), width=np.full(n, 1.8), x=np.asarray(x, float),
                   y=np.asarray(y, float), vx=np.asarray(vx, float), vy=np.asarray(vy, float),
                   heading=np.asarray(psi, float),
                   valid=np.ones((n, H), bool) if valid is None else np.asarray(valid, bool), polylines=[])


def _straight(start, velocity, steps, dt=DT):
    t = np.arange(steps) * dt
    return start[0] + velocity[0] * t, start[1] + velocity[1] * t


def _loop_states(xy_mode, last_xy, last_psi):
    """Velocities by finite differences and headings carried while slow, one step at a time."""
    n, f = xy_mode.shape[:2]
    vx, vy, psi = np.zeros((n, f)), np.zeros((n, f)), np.zeros((n, f))
    for a in range(n):
        prev, heading = last_xy[a], last_psi[a]
        for s in range(f):
            v = (xy_mode[a, s] - prev) / DT
            if math.hypot(v[0], v[1]) >= MIN_HEADING_SPEED:
                heading = math.atan2(v[1], v[0])
            vx[a, s], vy[a, s], psi[a, s] = v[0], v[1], heading
            prev = xy_mode[a, s]
    return vx, vy, psi


def _mode_tracks(seg, future, k, agents):
    last = H - 1
    xy = future[agents, k]
    vx, vy, psi = _loop_states(xy, np.stack([seg.x[agents, last], seg.y[agents, last]], -1),
                               seg.heading[agents, last])
    return WindowTracks(
        agent_ids=[seg.agent_ids[a] for a in agents], agent_types=[seg.agent_types[a] for a in agents],
        length=seg.length[agents], width=seg.width[agents],
        x=np.concatenate([seg.x[agents], xy[..., 0]], 1), y=np.concatenate([seg.y[agents], xy[..., 1]], 1),
        vx=np.concatenate([seg.vx[agents], vx], 1), vy=np.concatenate([seg.vy[agents], vy], 1),
        psi=np.concatenate([seg.heading[agents], psi], 1),
        valid=np.concatenate([seg.valid[agents], np.ones((len(agents), F), bool)], 1), n_history=H, dt=DT)


def _loop_pair_inv_ttc(tracks, cfg):
    """{(a, b): min over future frames of TTC} with the reference's vertex-edge TTC and sideswipe rule."""
    out = {}
    veh = [i for i, t in enumerate(tracks.agent_types) if t in cfg.vehicle_types]
    for p in range(len(veh)):
        for q in range(p + 1, len(veh)):
            a, b = veh[p], veh[q]
            best = math.inf
            for f in range(H, H + F):
                dpsi = abs((tracks.psi[a, f] - tracks.psi[b, f] + math.pi) % (2 * math.pi) - math.pi)
                mean = math.atan2(math.sin(tracks.psi[a, f]) + math.sin(tracks.psi[b, f]),
                                  math.cos(tracks.psi[a, f]) + math.cos(tracks.psi[b, f]))
                lat = abs(-(tracks.x[b, f] - tracks.x[a, f]) * math.sin(mean)
                          + (tracks.y[b, f] - tracks.y[a, f]) * math.cos(mean))
                if dpsi <= math.radians(cfg.parallel_heading_deg) + 1e-12 and lat >= 1.8:
                    continue
                def state(k, f=f):
                    return (tracks.x[k, f], tracks.y[k, f], tracks.psi[k, f], tracks.vx[k, f],
                            tracks.vy[k, f], 4.5, 1.8)

                t = _ttc_reference(state(a), state(b))
                best = min(best, t)
            out[(a, b)] = best if best <= cfg.ttc_horizon_s else math.inf
    return out


def _random_scene(rng, n, k_modes, crossing=True):
    """n cars: a crossing pair aimed at the same point plus wanderers; K noisy futures each."""
    x, y, vx, vy, psi = (np.zeros((n, H)) for _ in range(5))
    future = np.zeros((n, k_modes, F, 2))
    for a in range(n):
        if crossing and a < 2:
            heading = 0.0 if a == 0 else math.pi / 2
            speed = 8.0
            start = np.array([-speed * 2.0, 0.0]) if a == 0 else np.array([0.0, -speed * 2.0])
        else:
            heading = rng.uniform(-math.pi, math.pi)
            speed = rng.uniform(0.0, 12.0)
            start = rng.uniform(-30, 30, 2)
        v = speed * np.array([math.cos(heading), math.sin(heading)])
        hx, hy = _straight(start - v * H * DT, v, H)
        x[a], y[a], vx[a], vy[a], psi[a] = hx, hy, v[0], v[1], heading
        for k in range(k_modes):
            turn = rng.normal(0, 0.15)
            direction = np.array([math.cos(heading + turn), math.sin(heading + turn)])
            vk = speed * rng.uniform(0.6, 1.2) * direction
            fx, fy = _straight(np.array([hx[-1], hy[-1]]) + vk * DT, vk, F)
            future[a, k] = np.stack([fx, fy], -1) + rng.normal(0, 0.05, (F, 2))
    types = ["car"] * n
    if n > 3:
        types[3] = "pedestrian"  # never part of a vehicle conflict
    return _segment(x, y, vx, vy, psi, types), future


@pytest.mark.parametrize("seed", [0, 1, 2, 3, 4])
def test_future_ssm_matches_the_label_reference_mode_by_mode(seed):
    rng = np.random.default_rng(seed)
    n, k_modes = 6, 4
    seg, future = _random_scene(rng, n, k_modes)
    probs = rng.dirichlet(np.ones(k_modes))
    real = np.ones(n, bool)
    real[5] = False  # not present at the last frame: neither predicted nor paired
    cfg = ConflictConfig()
    got = future_ssm(seg, future, probs, real, DT, cfg)
    agents = np.flatnonzero(real)
    want_prob, want_agent, want_inv = 0.0, np.zeros(n), 0.0
    pair_inv = {}
    for k in range(k_modes):
        tracks = _mode_tracks(seg, future, k, agents)
        res = label_window_reference(tracks, cfg)
        if res.label:
            want_prob += probs[k]
            want_agent[agents[list(res.agents)]] += probs[k]
        ttcs = _loop_pair_inv_ttc(tracks, cfg)
        inv = {pair: (1 / max(t, MIN_TTC_S) if math.isfinite(t) else 0.0) for pair, t in ttcs.items()}
        want_inv += probs[k] * max(inv.values(), default=0.0)
        for (a, b), v in inv.items():
            pair_inv[(agents[a], agents[b])] = pair_inv.get((agents[a], agents[b]), 0.0) + probs[k] * v
    assert got.conflict_probability == pytest.approx(want_prob, abs=1e-12)
    np.testing.assert_allclose(got.agent_conflict, want_agent, atol=1e-12)
    assert got.inv_ttc == pytest.approx(want_inv, rel=1e-6, abs=1e-9)
    for a, b, v in zip(got.pair_a, got.pair_b, got.pair_inv_ttc, strict=True):
        assert v == pytest.approx(pair_inv[(a, b)], rel=1e-6, abs=1e-9)
    assert 3 not in got.pair_a and 3 not in got.pair_b  # the pedestrian
    assert got.agent_conflict[5] == 0


def test_a_crossing_pair_conflicts_and_names_its_peak():
    rng = np.random.default_rng(7)
    seg, future = _random_scene(rng, 2, 1)
    # exact straight futures at constant speed: both reach the origin at 2 s
    for a in range(2):
        v = np.array([seg.vx[a, -1], seg.vy[a, -1]])
        fx, fy = _straight(np.array([seg.x[a, -1], seg.y[a, -1]]) + v * DT, v, F)
        future[a, 0] = np.stack([fx, fy], -1)
    got = future_ssm(seg, future, np.ones(1), np.ones(2, bool), DT)
    assert got.conflict_probability == 1.0
    assert got.best_pair() == 0
    assert 0.0 < got.pair_peak_t_s[0] <= 2.0


def test_parallel_platoon_and_stopped_queue_do_not_conflict():
    n = 4
    x, y = np.zeros((n, H)), np.zeros((n, H))
    vx, vy, psi = np.zeros((n, H)), np.zeros((n, H)), np.zeros((n, H))
    future = np.zeros((n, 1, F, 2))
    for a in range(n):  # a platoon at 10 m/s, 25 m apart, one lane
        hx, hy = _straight(np.array([-25.0 * a - 10 * H * DT, 0.0]), np.array([10.0, 0.0]), H)
        x[a], y[a], vx[a] = hx, hy, 10.0
        fx, fy = _straight(np.array([hx[-1] + 1.0, 0.0]), np.array([10.0, 0.0]), F)
        future[a, 0] = np.stack([fx, fy], -1)
    platoon = future_ssm(_segment(x, y, vx, vy, psi, ["car"] * n), future, np.ones(1), np.ones(n, bool), DT)
    assert platoon.conflict_probability == 0.0
    queue_x = np.repeat((-7.0 * np.arange(n))[:, None], H, 1)
    still = np.repeat(queue_x[:, -1:, None], F, 1)[:, None]
    still = np.concatenate([still, np.zeros_like(still)], -1)
    zeros = np.zeros((n, H))
    queue = future_ssm(_segment(queue_x, zeros, zeros, zeros, psi, ["car"] * n), still, np.ones(1),
                       np.ones(n, bool), DT)
    assert queue.conflict_probability == 0.0 and queue.inv_ttc == 0.0
    assert queue.best_pair() is None


# --- the batch-wide fast path == the per-segment implementation it replaced (bit for bit) ---


def _assert_same_ssm(got, want):
    for name in ("conflict_probability", "inv_ttc", "agent_conflict", "pair_a", "pair_b", "pair_conflict",
                 "pair_inv_ttc", "pair_peak_t_s"):
        g, w = np.asarray(getattr(got, name)), np.asarray(getattr(want, name))
        assert g.dtype == w.dtype and g.shape == w.shape, name
        assert np.array_equal(g, w, equal_nan=g.dtype.kind == "f"), name


def _random_items(rng, count, k_modes):
    items = []
    for _ in range(count):
        n = int(rng.integers(0, 9))
        seg, future = _random_scene(rng, max(n, 1), k_modes, crossing=bool(rng.random() < 0.7))
        seg.agent_types = list(rng.choice(["car", "truck", "pedestrian", "bicycle"], len(seg.agent_types),
                                          p=[0.6, 0.2, 0.1, 0.1]))
        real = rng.random(len(seg.agent_types)) < 0.85
        items.append((seg, future, rng.dirichlet(np.ones(k_modes)), real))
    return items


@pytest.mark.parametrize("seed", range(6))
def test_future_ssm_batch_equals_the_per_segment_reference_on_random_batches(seed):
    from fast_path_reference import future_ssm_batch_reference

    from model.future_ssm import future_ssm_batch

    rng = np.random.default_rng(1000 + seed)
    items = _random_items(rng, 12, k_modes=int(rng.integers(1, 7)))
    got, want = future_ssm_batch(items, DT), future_ssm_batch_reference(items, DT)
    for g, w in zip(got, want, strict=True):
        _assert_same_ssm(g, w)
    assert any(w.conflict_probability > 0 for w in want)  # conflicts were compared, not only zeros


def test_future_ssm_batch_with_different_mode_counts_in_one_batch():
    from fast_path_reference import future_ssm_batch_reference

    from model.future_ssm import future_ssm_batch

    rng = np.random.default_rng(7)
    items = _random_items(rng, 4, 3) + _random_items(rng, 3, 5) + _random_items(rng, 2, 3)
    order = rng.permutation(len(items))
    items = [items[i] for i in order]
    for g, w in zip(future_ssm_batch(items, DT), future_ssm_batch_reference(items, DT), strict=True):
        _assert_same_ssm(g, w)


def test_future_ssm_batch_equals_the_reference_on_real_windows(data_root):
    """Real segments with six futures each: the true one and five perturbed (turned, sped up, noisy)."""
    from fast_path_reference import future_ssm_batch_reference, recording_windows

    from model.future_ssm import future_ssm_batch

    path = data_root / "recorded_trackfiles" / "DR_USA_Roundabout_EP" / "vehicle_tracks_000.csv.gz"
    windows = recording_windows(str(path))[:96]
    rng = np.random.default_rng(3)
    items = []
    for w in windows:
        seg, true = w.segment, np.asarray(w.future_xy, np.float64)
        last = np.stack([seg.x[:, -1], seg.y[:, -1]], -1)[:, None, :]
        modes = [true]
        for _ in range(5):
            scale, turn = rng.uniform(0.6, 1.4), rng.normal(0, 0.1)
            c, s = math.cos(turn), math.sin(turn)
            rel = (true - last) * scale
            rel = np.stack([c * rel[..., 0] - s * rel[..., 1], s * rel[..., 0] + c * rel[..., 1]], -1)
            modes.append(last + rel + rng.normal(0, 0.1, true.shape))
        future = np.where(np.isfinite(np.stack(modes, 1)), np.stack(modes, 1), 0.0)
        items.append((seg, future, rng.dirichlet(np.ones(6)), np.asarray(seg.valid[:, -1], bool)))
    want = []
    for lo in range(0, len(items), 32):
        batch = items[lo:lo + 32]
        got = future_ssm_batch(batch, DT)
        ref = future_ssm_batch_reference(batch, DT)
        for g, w in zip(got, ref, strict=True):
            _assert_same_ssm(g, w)
        want += ref
    assert sum(w.conflict_probability > 0 for w in want) >= 3


def _numpy_expanded(hist, hvalid, xy, dt):
    """`predicted_states` + the history repeated per mode, agent-major rows: the numpy form that
    `model.future_kernels.expand_tracks` replaced in `_batch_tracks`."""
    from fast_path_reference import predicted_states

    from model.future_ssm import MIN_HEADING_SPEED

    assert MIN_HEADING_SPEED == 0.5
    g, k, f = xy.shape[:3]
    h = hvalid.shape[1]
    last_xy = np.stack([hist["x"][:, -1], hist["y"][:, -1]], -1)
    vx, vy, psi = predicted_states(xy, last_xy, hist["heading"][:, -1], dt)

    def stack(hist_part, fut):
        out = np.empty((g, k, h + f), dtype=fut.dtype)
        out[:, :, :h] = hist_part[:, None, :]
        out[:, :, h:] = fut
        return out.reshape(g * k, h + f)

    return {"x": stack(hist["x"], xy[..., 0]), "y": stack(hist["y"], xy[..., 1]), "vx": stack(hist["vx"], vx),
            "vy": stack(hist["vy"], vy), "psi": stack(hist["heading"], psi),
            "valid": stack(hvalid, np.ones((g, k, f), bool))}


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_compiled_future_tracks_equal_the_numpy_form(seed):
    """Bit for bit, with agents that stop (speeds around the heading threshold), jump, or carry
    NaN predictions, and headings from numpy's arctangent (not the C library's)."""
    from model.future_kernels import expand_tracks

    rng = np.random.default_rng(seed)
    g, k, f, h = int(rng.integers(1, 12)), int(rng.integers(1, 7)), 30, int(rng.integers(1, 11))
    dt = 0.1
    steps = rng.normal(0, 1, (g, k, f, 2)) * rng.choice([0.01, 0.05, 0.5, 3.0], (g, k, f, 1))
    xy = rng.normal(0, 20, (g, 1, 1, 2)) + np.cumsum(steps, axis=2)
    xy[rng.random((g, k, f)) < 0.03] = np.nan
    hist = {n: rng.normal(0, 5, (g, h)) for n in ("x", "y", "vx", "vy", "heading")}
    hvalid = rng.random((g, h)) < 0.8
    got, want = expand_tracks(hist, hvalid, xy, dt, 0.5), _numpy_expanded(hist, hvalid, xy, dt)
    for name in want:
        assert got[name].dtype == want[name].dtype, name
        assert np.array_equal(got[name], want[name], equal_nan=True), name
    moving = np.hypot(got["vx"][:, h:], got["vy"][:, h:]) >= 0.5
    assert moving.any() and (~moving).any()  # both heading branches were taken


def test_compiled_future_tracks_refuse_shapes_they_would_read_past():
    from model.future_kernels import expand_tracks

    hist = {n: np.zeros((2, 3)) for n in ("x", "y", "vx", "vy", "heading")}
    with pytest.raises(ValueError, match="history states"):
        expand_tracks(hist, np.ones((2, 3), bool), np.zeros((3, 1, 4, 2)), 0.1, 0.5)
    with pytest.raises(ValueError, match=r"\(G, K, F, 2\)"):
        expand_tracks(hist, np.ones((2, 3), bool), np.zeros((2, 4, 2)), 0.1, 0.5)
    with pytest.raises(ValueError, match="history states"):
        expand_tracks({**hist, "vy": np.zeros((2, 2))}, np.ones((2, 3), bool), np.zeros((2, 1, 4, 2)), 0.1,
                      0.5)


def test_pairwise_sum_adds_as_numpy_sums():
    """numpy adds float arrays pairwise (8 partial sums per block of 128): the compiled sum that the
    measures use must round as np.sum does, at every length around the block edges."""
    from model.future_kernels import pairwise_sum

    rng = np.random.default_rng(3)
    for n in list(range(0, 40)) + [127, 128, 129, 255, 256, 257, 1000, 4099]:
        a = rng.normal(0, 1, n + 3) * 10.0 ** rng.integers(-8, 8, n + 3)  # magnitudes that round
        assert pairwise_sum(a, 3, n) == np.sum(a[3:]), n


@pytest.mark.parametrize("k_modes", [1, 6, 12, 20])
def test_compiled_segment_measures_equal_the_numpy_form(k_modes):
    """The per-segment measures from random pair-mode TTC grids (closing and not, TTC ties, NaN
    frames, conflicts in some modes, equally likely modes) == their numpy form, bit for bit, also
    past 8 modes, where a whole-array sum is pairwise and a sum over modes is not."""
    from fast_path_reference import segment_measures_reference

    from model.future_ssm import _segment_measures

    rng = np.random.default_rng(k_modes)
    for trial in range(60):
        n_agents = int(rng.integers(2, 9))
        agents = np.sort(rng.choice(n_agents + 3, n_agents, replace=False))
        a, b = np.triu_indices(n_agents, k=1)
        rows = k_modes * len(a)
        ttc = np.round(rng.uniform(0.0, 6.0, (rows, 30)), 1)  # rounded: equal minima at several frames
        ttc[rng.random((rows, 30)) < 0.5] = np.inf
        if trial % 5 == 0:
            ttc[rng.random((rows, 30)) < 0.02] = np.nan
        min_ttc = ttc.min(axis=1)
        conflict = (min_ttc <= 2.0) & (rng.random(rows) < 0.5)
        probs = rng.dirichlet(np.ones(k_modes)) if trial % 4 else np.full(k_modes, 1.0 / k_modes)  # ties
        if trial % 9 == 4 and k_modes > 1:
            probs[1:] = np.nan  # argmax takes the first NaN
        got = _segment_measures(n_agents + 3, agents, probs, a, b, ttc, min_ttc, conflict, DT)
        want = segment_measures_reference(n_agents + 3, agents, probs, a, b, ttc, min_ttc, conflict, DT)
        _assert_same_ssm(got, want)
        assert type(got.conflict_probability) is float and type(got.inv_ttc) is float


def test_compiled_segment_measures_refuse_indices_they_would_read_past():
    from model.future_kernels import segment_measures

    ok = dict(n_seg=3, agents=np.array([0, 2]), probs=np.ones(1), a=np.array([0]), b=np.array([1]),
              ttc=np.ones((1, 4)), min_ttc=np.ones(1), conflict=np.ones(1, bool), dt=0.1, min_ttc_s=0.1)
    assert segment_measures(**ok)[3].tolist() == [0]
    with pytest.raises(IndexError, match="outside the segment"):
        segment_measures(**{**ok, "agents": np.array([0, 3])})
    with pytest.raises(IndexError, match="outside `agents`"):
        segment_measures(**{**ok, "b": np.array([2])})
    with pytest.raises(ValueError, match="modes"):
        segment_measures(**{**ok, "ttc": np.ones((2, 4))})
    with pytest.raises(ValueError, match="0 modes"):
        segment_measures(**{**ok, "probs": np.ones(0), "ttc": np.ones((0, 4)), "min_ttc": np.ones(0),
                            "conflict": np.ones(0, bool)})
