"""Conflict labels (FLUID rule) on constructed cases with known answers, and fast == reference."""

from __future__ import annotations

import math

import numpy as np
import pytest
from fast_path_reference import pair_frame_ttc_reference, pair_pet_reference

from risk_labels.conflict_rule import pair_frame_ttc
from training.conflicts import (
    ConflictConfig,
    WindowTracks,
    label_window,
    label_window_reference,
    pair_pet,
    parallel_sideswipe,
)

H, F, DT = 10, 30, 0.1
T_REL = (np.arange(H + F) - (H - 1)) * DT  # 0 at the last history frame


def _tracks(motions, types=None, length=4.5, width=1.8) -> WindowTracks:
    """motions: list of functions t -> (x, y, vx, vy, psi) on the time array T_REL."""
    cols = [np.stack([np.broadcast_to(np.asarray(v, float), T_REL.shape) for v in m(T_REL)]) for m in motions]
    a = np.stack(cols)  # (N, 5, T)
    n = len(motions)
    return WindowTracks(
        agent_ids=[f"a{k}" for k in range(n)],
        agent_types=types or ["car"] * n,
        length=np.full(n, length), width=np.full(n, width),
        x=a[:, 0], y=a[:, 1], vx=a[:, 2], vy=a[:, 3], psi=a[:, 4],
        valid=np.ones((n, H + F), bool), n_history=H, dt=DT,
    )


def _both(tracks, cfg=None):
    fast, ref = label_window(tracks, cfg), label_window_reference(tracks, cfg)
    assert fast.label == ref.label and fast.pair == ref.pair
    assert fast.pet == pytest.approx(ref.pet, abs=1e-12)
    assert fast.min_ttc == pytest.approx(ref.min_ttc, abs=1e-9) or fast.min_ttc == ref.min_ttc
    return fast


# A eastbound braking (5 m/s^2 from 10 m/s at t=0, stops at the crossing point), B northbound at
# 10 m/s clearing the crossing just before A arrives: a near miss.
def _crossing_brake(t):
    v = np.clip(10 - 5 * t, 0, None)
    tt = np.minimum(t, 2.0)
    return -10 + 10 * tt - 2.5 * tt**2, 0 * t, v, 0 * t, 0 * t


def _crossing_b(t):
    return 0 * t, -5 + 10 * t, 0 * t, 10 + 0 * t, math.pi / 2 + 0 * t


def test_crossing_near_miss_is_positive_with_known_pet():
    res = _both(_tracks([_crossing_brake, _crossing_b]))
    assert res.label and res.pair == ("a0", "a1")
    # At t=0 the constant-velocity prediction of A (x = -10 + 10 t) meets B's box at t = 0.685 s.
    # Boxes overlap on the frames with |x_A| <= 3.15 (A from t = 0.9 s) and |y_B| <= 3.15
    # (B until t = 0.8 s): PET = 0.1 s at frame resolution.
    assert res.pet == pytest.approx(0.1)
    assert 0 < res.min_ttc < 0.69


def test_crossing_far_apart_in_time_is_negative():
    # B crosses 3 s before A could: no collision course (TTC inf) -> negative even though paths cross
    def b_early(t):
        return 0 * t, 8 + 10 * t, 0 * t, 10 + 0 * t, math.pi / 2 + 0 * t

    res = _both(_tracks([_crossing_brake, b_early]))
    assert not res.label


# Rear-end: leader at 5 m/s, follower from 12 m/s braking at 4 m/s^2 to 5 m/s (t = 1.75 s);
# centres 12 m apart at t = 0, closest 5.875 m (bumper gap 1.375 m): never touching.
def _leader(t):
    return 12 + 5 * t, 0 * t, 5 + 0 * t, 0 * t, 0 * t


def _follower(t):
    tt = np.minimum(t, 1.75)
    x = 12 * tt - 2 * tt**2 + 5 * (t - tt)
    return x, 0 * t, np.where(t < 1.75, 12 - 4 * t, 5.0), 0 * t, 0 * t


def test_rear_end_closing_is_positive_with_known_ttc_and_pet():
    res = _both(_tracks([_leader, _follower]))
    assert res.label and set(res.pair) == {"a0", "a1"}
    # TTC at future frame t: bumper gap / closing speed, smallest at the last frame before the
    # speeds match; check against the closed form at every future frame
    t = T_REL[H:]
    tt = np.minimum(t, 1.75)
    gap = (12 + 5 * t) - (12 * tt - 2 * tt**2 + 5 * (t - tt))
    closing = np.where(t < 1.75, 12 - 4 * t, 5.0) - 5
    with np.errstate(divide="ignore"):
        ttc = np.where(closing > 0, (gap - 4.5) / closing, np.inf)
    assert res.min_ttc == pytest.approx(ttc.min(), rel=1e-9)
    # follower's front reaches the leader's former rear 0.275 s after it left (continuous);
    # frame resolution: 0.3 s
    assert res.pet == pytest.approx(0.3)


def _sideswipe_tracks(dpsi_deg: float) -> WindowTracks:
    """A at 12 m/s passes B (5 m/s), both headings aligned within dpsi_deg. B left A's lane just
    before (so A drives over B's recent footprint: PET 0.1 s) and in the future is abreast, 0.3 m
    beside A, drifting toward it at 0.3 m/s for 0.5 s: constant-velocity TTC about 0.8 s."""
    def a(t):
        return 12 * t, 0 * t, 12 + 0 * t, 0 * t, 0 * t

    def b(t):
        y = np.where(t <= 0, 2.1 + 2.1 / 0.9 * t, np.where(t <= 0.5, 2.1 - 0.3 * t, 1.95))
        vy = np.where(t <= 0, 2.1 / 0.9, np.where(t < 0.5, -0.3, 0.0))
        return 3.5 + 5 * t, np.maximum(y, 0.0), 5 + 0 * t, vy, math.radians(dpsi_deg) + 0 * t

    return _tracks([a, b])


def test_parallel_sideswipe_is_excluded():
    tracks = _sideswipe_tracks(0.5)
    res = _both(tracks)
    assert not res.label
    # the same window without the exclusion is a conflict: the exclusion is what decides it
    off = ConflictConfig(parallel_heading_deg=-1.0)
    res_off = _both(tracks, off)
    assert res_off.label and 0.5 < res_off.min_ttc < 1.0 and res_off.pet == pytest.approx(0.1)


def test_sideswipe_threshold_is_one_degree():
    # B's nose turned toward A by 1.0 degree: still a parallel sideswipe; by 1.5 degrees: counted
    assert not _both(_sideswipe_tracks(-1.0)).label
    res = _both(_sideswipe_tracks(-1.5))
    assert res.label and res.min_ttc == pytest.approx(0.4047, abs=1e-3)


def test_diverging_is_negative():
    def a(t):
        return 10 * t, 0 * t, 10 + 0 * t, 0 * t, 0 * t

    def b(t):  # ahead and faster, same lane: A drives over B's footprint (small PET) but never closes
        return 10 + 15 * t, 0 * t, 15 + 0 * t, 0 * t, 0 * t

    def c(t):  # opposite direction on a parallel road, moving away
        return -5 - 10 * t, 20 + 0 * t, -10 + 0 * t, 0 * t, math.pi + 0 * t

    res = _both(_tracks([a, b, c]))
    assert not res.label
    assert res.min_ttc == math.inf and res.pair is None
    assert pair_pet(_tracks([a, b, c]), np.array([0]), np.array([1]))[0] < 4.0


def test_non_vehicles_are_ignored():
    tracks = _tracks([_leader, _follower], types=["car", "pedestrian"])
    assert not _both(tracks).label


def test_invalid_frames_are_ignored():
    tracks = _tracks([_leader, _follower])
    tracks.valid[1, H:] = False  # follower leaves the scene after the history
    res = _both(tracks)
    assert not res.label and res.min_ttc == math.inf


def test_sideswipe_flag_geometry():
    # aligned and side by side -> sideswipe; aligned and one behind the other -> rear-end (counted)
    assert parallel_sideswipe(0.0, 0.0, 0.0, 1.8, 1.0, 2.0, 0.01, 1.8, 1.0)
    assert not parallel_sideswipe(0.0, 0.0, 0.0, 1.8, 8.0, 0.3, 0.01, 1.8, 1.0)
    assert not parallel_sideswipe(0.0, 0.0, 0.0, 1.8, 1.0, 2.0, math.radians(3), 1.8, 1.0)
    # symmetric and rotation invariant
    rot = 0.7
    c, s = math.cos(rot), math.sin(rot)
    assert parallel_sideswipe(1.0 * c - 2.0 * s, 1.0 * s + 2.0 * c, 0.01 + rot, 1.8, 0.0, 0.0, rot, 1.8, 1.0)


def _random_tracks(seed: int, n: int) -> WindowTracks:
    """Agents on random constant-turn-rate paths through a 30 m square (many close encounters)."""
    rng = np.random.default_rng(seed)
    motions = []
    for _ in range(n):
        x0, y0 = rng.uniform(-15, 15, 2)
        v = rng.uniform(0, 12)
        psi0, w = rng.uniform(-np.pi, np.pi), rng.normal(0, 0.2)

        def m(t, x0=x0, y0=y0, v=v, psi0=psi0, w=w):
            psi = psi0 + w * t
            if abs(w) < 1e-9:
                x, y = x0 + v * np.cos(psi0) * t, y0 + v * np.sin(psi0) * t
            else:
                x = x0 + v / w * (np.sin(psi) - np.sin(psi0))
                y = y0 - v / w * (np.cos(psi) - np.cos(psi0))
            return x, y, v * np.cos(psi), v * np.sin(psi), psi

        motions.append(m)
    tracks = _tracks(motions, types=list(rng.choice(["car", "truck", "bicycle"], n)))
    tracks.valid[:] = rng.random(tracks.valid.shape) > 0.1
    return tracks


@pytest.mark.parametrize("seed", range(12))
def test_fast_equals_reference_on_random_windows(seed):
    _both(_random_tracks(seed, 5))


def test_fast_equals_reference_on_real_windows(gl_recording_path):
    from risk_labels.recordings import load_recording

    rec = load_recording(gl_recording_path)
    checked = 0
    for tracks in _real_windows(rec, max_agents=12):
        _both(tracks)
        checked += len(tracks.agent_ids) >= 2
    assert checked >= 10  # enough multi-agent windows were compared


# --- the compiled pair loops (risk_labels.pair_kernels) equal the numpy kernels they replaced ---


def _real_windows(rec, max_agents: int):
    """WindowTracks of every 40th window start of a recording: the first `max_agents` agents
    present at the window's last history frame."""
    for start in range(0, 1200, 40):
        ag = np.flatnonzero(rec.valid[:, start + H - 1])[:max_agents]
        sl = slice(start, start + H + F)
        yield WindowTracks(
            agent_ids=[str(t) for t in rec.track_ids[ag]], agent_types=list(rec.agent_type[ag]),
            length=rec.length[ag], width=rec.width[ag], x=rec.x[ag, sl], y=rec.y[ag, sl],
            vx=rec.vx[ag, sl], vy=rec.vy[ag, sl], psi=rec.psi[ag, sl], valid=rec.valid[ag, sl],
            n_history=H, dt=rec.dt,
        )


def _all_pairs(n: int) -> tuple[np.ndarray, np.ndarray]:
    i, j = np.triu_indices(n, k=1)
    return i.astype(np.int64), j.astype(np.int64)


@pytest.mark.parametrize("horizon", [10.0, 4.0, 0.5])
@pytest.mark.parametrize("seed", range(8))
def test_pair_frame_ttc_equals_the_numpy_reference_on_random_windows(seed, horizon):

    tracks = _random_tracks(100 + seed, 14)
    cfg = ConflictConfig(ttc_horizon_s=horizon)
    i, j = _all_pairs(14)
    fast, ref = pair_frame_ttc(tracks, i, j, cfg), pair_frame_ttc_reference(tracks, i, j, cfg)
    assert np.array_equal(fast, ref)
    assert np.isfinite(ref).any()  # the comparison saw closing pairs, not only rejected ones


def test_pair_frame_ttc_at_the_edge_of_reach_equals_the_reference():
    """Two agents whose centres pass exactly one reach sum apart (and a hair closer / further):
    the loop's centre test keeps and drops the same entries as the numpy one."""

    reach = math.hypot(4.5, 1.8)  # sum of the two half diagonals
    cfg = ConflictConfig()
    for gap in (reach * (1 - 1e-12), reach, reach * (1 + 1e-10), reach * (1 + 1e-6), reach + 0.01):
        tracks = _tracks([lambda t: (1000.0 + 0 * t, -2000.0 + 0 * t, 0 * t, 0 * t, 0 * t),
                          lambda t, g=gap: (1000.0 + 20 - 5 * t, -2000.0 + g + 0 * t, -5 + 0 * t, 0 * t,
                                            math.pi + 0 * t)])
        i, j = _all_pairs(2)
        assert np.array_equal(pair_frame_ttc(tracks, i, j, cfg), pair_frame_ttc_reference(tracks, i, j, cfg))


def test_pair_frame_ttc_with_unobserved_and_nan_frames():

    tracks = _random_tracks(7, 10)
    tracks.valid[3, H:] = False  # never observed in the future
    tracks.x[4, H + 5] = np.nan  # a NaN where observed: that frame reads inf, as in numpy
    tracks.x[5, H + 2:] = np.nan
    tracks.valid[5, H + 2:] = False  # NaN only where unobserved: ignored like the reference
    i, j = _all_pairs(10)
    cfg = ConflictConfig()
    with np.errstate(invalid="ignore"):
        fast, ref = pair_frame_ttc(tracks, i, j, cfg), pair_frame_ttc_reference(tracks, i, j, cfg)
    assert np.array_equal(fast, ref)


def test_pair_frame_ttc_equals_the_reference_on_real_windows(gl_recording_path):
    from risk_labels.recordings import load_recording

    rec = load_recording(gl_recording_path)
    cfg, closing = ConflictConfig(), 0
    for tracks in _real_windows(rec, max_agents=20):
        i, j = _all_pairs(len(tracks.agent_ids))
        ref = pair_frame_ttc_reference(tracks, i, j, cfg)
        assert np.array_equal(pair_frame_ttc(tracks, i, j, cfg), ref)
        closing += int(np.isfinite(ref).any())
    assert closing >= 5


@pytest.mark.parametrize("seed", range(8))
def test_pair_pet_equals_the_numpy_reference_on_random_windows(seed):
    tracks = _random_tracks(300 + seed, 12)
    tracks.valid[2, ::3] = False  # unobserved frames are skipped alike
    i, j = _all_pairs(12)
    fast, ref = pair_pet(tracks, i, j), pair_pet_reference(tracks, i, j)
    assert np.array_equal(fast, ref)
    assert np.isfinite(ref).any() and not np.isfinite(ref).all()  # overlapping and never-overlapping pairs


def test_pair_pet_equals_the_reference_on_real_windows(gl_recording_path):
    from risk_labels.recordings import load_recording

    rec = load_recording(gl_recording_path)
    overlapping = 0
    for tracks in _real_windows(rec, max_agents=20):
        i, j = _all_pairs(len(tracks.agent_ids))
        ref = pair_pet_reference(tracks, i, j)
        assert np.array_equal(pair_pet(tracks, i, j), ref)
        overlapping += int(np.isfinite(ref).any())
    assert overlapping >= 3


def test_pair_loops_compile_without_a_writable_cache(monkeypatch):
    """Where numba finds no cache folder it can write (a read-only container), the loops are
    compiled per process instead of failing the import, and give the same answers."""
    import importlib

    import numba

    import risk_labels.pair_kernels as kernels

    real_njit = numba.njit

    def njit(*args, cache=False, **kw):
        if cache:
            raise RuntimeError("cannot cache function 'x': no locator available for file 'y'")
        return real_njit(*args, **kw)

    monkeypatch.setattr(numba, "njit", njit)
    uncached = importlib.reload(kernels)
    try:
        from numba.core.caching import NullCache

        assert isinstance(uncached.pair_pet_loop._cache, NullCache)  # compiled, not cached
        tracks = _random_tracks(3, 6)
        i, j = _all_pairs(6)
        assert np.array_equal(pair_frame_ttc(tracks, i, j, ConflictConfig()),
                              pair_frame_ttc_reference(tracks, i, j, ConflictConfig()))
        assert np.array_equal(pair_pet(tracks, i, j), pair_pet_reference(tracks, i, j))
    finally:
        monkeypatch.undo()
        importlib.reload(kernels)


def test_pair_loops_refuse_indices_and_shapes_they_would_read_past():
    """The compiled loops index without bounds checks, so their wrappers check first (numpy
    raised IndexError here; a loop would have read stray memory)."""
    import risk_labels.pair_kernels as kernels

    tracks = _random_tracks(4, 3)
    args = (tracks.x, tracks.y, tracks.vx, tracks.vy, tracks.psi, tracks.valid, tracks.length, tracks.width)
    for i, j in (([0], [3]), ([-1], [1]), ([0, 1], [2])):
        with pytest.raises((IndexError, ValueError)):
            kernels.pair_frame_ttc(*args, np.array(i), np.array(j), H, 4.0, 1.0)
        with pytest.raises((IndexError, ValueError)):
            kernels.pair_pet(tracks.x, tracks.y, tracks.psi, tracks.valid, tracks.length, tracks.width,
                             np.array(i), np.array(j), DT)
    with pytest.raises(ValueError, match="one agent set"):
        kernels.pair_frame_ttc(*args[:6], tracks.length[:2], tracks.width, np.array([0]), np.array([1]), H,
                               4.0, 1.0)
    assert kernels.pair_frame_ttc(*args, np.array([0]), np.array([2]), H, 4.0, 1.0).shape == (1, F)
