"""Feature builder: coordinate conventions, padding/permutation, validation, polyline geometry oracles."""

from __future__ import annotations

import dataclasses
import re

import numpy as np
import pytest

from model import polylines as P
from model.features import (
    AGENT_ATTR_DIM,
    AGENT_HIST_CHANNELS,
    FEATURE_NAMES,
    MAP_ATTR_DIM,
    POLYLINE_TYPES,
    FeatureConfig,
    Polyline,
    PolylineSet,
    Segment,
    SegmentError,
    build_features,
    build_targets,
    decode_outputs,
    prepare_polylines,
    risk_to_target,
    target_to_risk,
    to_global,
    to_local,
    validate_segment,
)
from model.fusion import UNFITTED
from risk_labels.config import load_config
from risk_labels.types import AGENT_TYPES

CFG = FeatureConfig()


def make_segment(
    rng: np.random.Generator, n: int = 4, n_poly: int = 5, sid: str = "s", offset=(1000.0, 980.0)
):
    h = CFG.history
    heading0 = rng.uniform(-np.pi, np.pi, n)
    speed = rng.uniform(0.0, 12.0, n)
    t = np.arange(h) * CFG.dt
    start = np.asarray(offset) + rng.uniform(-20, 20, (n, 2))
    x = start[:, :1] + speed[:, None] * np.cos(heading0)[:, None] * t
    y = start[:, 1:] + speed[:, None] * np.sin(heading0)[:, None] * t
    valid = np.ones((n, h), dtype=bool)
    if n > 1:
        valid[1, :4] = False  # partial history
    polys = []
    for j in range(n_poly):
        p0 = np.asarray(offset) + rng.uniform(-30, 30, 2)
        pts = p0 + np.cumsum(rng.normal(0.0, 3.0, (rng.integers(2, 9), 2)), axis=0)
        polys.append(Polyline(POLYLINE_TYPES[j % len(POLYLINE_TYPES)], pts))
    return Segment(
        id=sid,
        dt=0.1,
        agent_ids=[f"a{i}" for i in range(n)],
        agent_types=[AGENT_TYPES[i % len(AGENT_TYPES)] for i in range(n)],
        length=rng.uniform(3.5, 5.0, n),
        width=rng.uniform(1.6, 2.0, n),
        x=x,
        y=y,
        vx=np.repeat((speed * np.cos(heading0))[:, None], h, 1),
        vy=np.repeat((speed * np.sin(heading0))[:, None], h, 1),
        heading=np.repeat(heading0[:, None], h, 1) + rng.normal(0, 0.05, (n, h)),
        valid=valid,
        polylines=polys,
    )


def test_local_global_round_trip_float64():
    rng = np.random.default_rng(0)
    pose = np.c_[rng.uniform(-1e4, 1e4, (50, 2)), rng.uniform(-10, 10, 50)]
    pts = rng.uniform(-1e4, 1e4, (50, 7, 2))
    back = to_global(to_local(pts, pose), pose)
    assert np.abs(back - pts).max() < 1e-9
    one = rng.uniform(-100, 100, (50, 2))
    assert np.abs(to_local(to_global(one, pose), pose) - one).max() < 1e-9
    # a pose at the point itself maps it to the origin; the heading direction maps to +x
    assert np.allclose(to_local(pose[:, None, :2], pose), 0.0, atol=1e-9)
    ahead = pose[:, :2] + np.c_[np.cos(pose[:, 2]), np.sin(pose[:, 2])]
    assert np.allclose(to_local(ahead, pose), [[1.0, 0.0]], atol=1e-9)


def test_feature_positions_round_trip_float32():
    rng = np.random.default_rng(1)
    seg = make_segment(rng, n=5)
    fb, (frame,) = build_features([seg], CFG)
    hist = fb["agent_hist"][0].astype(np.float64)
    xy = to_global(hist[..., :2], frame.agent_pose)
    v = seg.valid
    assert np.abs(xy[v] - np.stack([seg.x, seg.y], -1)[v]).max() < 1e-4
    vel = P_rotate(hist[..., 2:4], frame.agent_pose[:, 2:3])
    assert np.abs(vel[v] - np.stack([seg.vx, seg.vy], -1)[v]).max() < 1e-4
    # scene pose = agent pose minus the origin, the origin = centroid of agents valid at the last frame
    assert np.allclose(frame.origin, [seg.x[:, -1].mean(), seg.y[:, -1].mean()])
    assert np.allclose(fb["agent_pose"][0, :, :2], frame.agent_pose[:, :2] - frame.origin, atol=1e-4)
    # last valid step is the origin of the agent frame with dh = 0
    assert np.allclose(hist[:, -1, :2], 0.0, atol=1e-5) and np.allclose(
        hist[:, -1, 4:], [1.0, 0.0], atol=1e-6
    )
    assert fb["agent_hist"].shape[-1] == AGENT_HIST_CHANNELS
    assert not fb["agent_hist_mask"][0, 1, :4].any() and (fb["agent_hist"][0, 1, :4] == 0).all()


def P_rotate(v, angle):
    c, s = np.cos(angle), np.sin(angle)
    return np.stack([c * v[..., 0] - s * v[..., 1], s * v[..., 0] + c * v[..., 1]], -1)


def test_shapes_dtypes_and_names():
    rng = np.random.default_rng(2)
    segs = [make_segment(rng, n=3, n_poly=2, sid="a"), make_segment(rng, n=6, n_poly=7, sid="b")]
    fb, frames = build_features(segs, CFG)
    assert list(fb) == list(FEATURE_NAMES)
    b, n, m = 2, 6, max(f.num_polylines for f in frames)
    expect = {
        "agent_hist": ((b, n, CFG.history, 6), np.float32),
        "agent_hist_mask": ((b, n, CFG.history), np.bool_),
        "agent_pose": ((b, n, 3), np.float32),
        "agent_attr": ((b, n, AGENT_ATTR_DIM), np.float32),
        "agent_mask": ((b, n), np.bool_),
        "map_points": ((b, m, CFG.polyline_points, 2), np.float32),
        "map_pose": ((b, m, 3), np.float32),
        "map_attr": ((b, m, MAP_ATTR_DIM), np.float32),
        "map_mask": ((b, m), np.bool_),
    }
    for name, (shape, dtype) in expect.items():
        assert fb[name].shape == shape and fb[name].dtype == dtype, name
    assert fb["agent_mask"][0].tolist() == [True] * 3 + [False] * 3
    assert frames[0].padded_agents == 6 and frames[1].padded_polylines == m


def test_padding_does_not_change_valid_rows():
    rng = np.random.default_rng(3)
    segs = [make_segment(rng, n=4, sid="a"), make_segment(rng, n=2, n_poly=3, sid="b")]
    fb, frames = build_features(segs, CFG)
    fp, _ = build_features(
        segs, CFG, n_agents=fb["agent_mask"].shape[1] + 5, n_polylines=fb["map_mask"].shape[1] + 7
    )
    n, m = fb["agent_mask"].shape[1], fb["map_mask"].shape[1]
    for name in FEATURE_NAMES:
        cut = fp[name][:, :n] if name.startswith("agent") else fp[name][:, :m]
        assert np.array_equal(cut, fb[name]), name
        rest = fp[name][:, n:] if name.startswith("agent") else fp[name][:, m:]
        assert not rest.any(), name
    with pytest.raises(ValueError, match="n_agents"):
        build_features(segs, CFG, n_agents=1)


def test_permuting_agents_permutes_rows():
    rng = np.random.default_rng(4)
    seg = make_segment(rng, n=6)
    perm = rng.permutation(6)
    fields = {k: getattr(seg, k)[perm] for k in ("length", "width", "x", "y", "vx", "vy", "heading", "valid")}
    shuffled = dataclasses.replace(
        seg,
        agent_ids=[seg.agent_ids[i] for i in perm],
        agent_types=[seg.agent_types[i] for i in perm],
        **fields,
    )
    a, fa = build_features([seg], CFG)
    b, fb_ = build_features([shuffled], CFG)
    for name in ("agent_hist", "agent_hist_mask", "agent_pose", "agent_attr", "agent_mask"):
        assert np.allclose(b[name][0], a[name][0][perm], atol=1e-5), name
    for name in ("map_points", "map_pose", "map_attr", "map_mask"):
        assert np.allclose(b[name], a[name], atol=1e-5), name
    assert fb_[0].agent_ids == [fa[0].agent_ids[i] for i in perm]


def test_segment_without_map_and_with_one_agent():
    rng = np.random.default_rng(5)
    seg = make_segment(rng, n=1, n_poly=0)
    fb, (frame,) = build_features([seg], CFG)
    assert fb["map_mask"].shape == (1, 1) and not fb["map_mask"].any() and not fb["map_points"].any()
    assert fb["agent_mask"].tolist() == [[True]]
    empty = dataclasses.replace(
        seg,
        agent_ids=[],
        agent_types=[],
        length=np.zeros(0),
        width=np.zeros(0),
        **{k: np.zeros((0, CFG.history)) for k in ("x", "y", "vx", "vy", "heading")},
        valid=np.zeros((0, CFG.history), bool),
    )
    fe, (fr,) = build_features([empty], CFG)
    assert fe["agent_mask"].shape == (1, 1) and not fe["agent_mask"].any() and fr.num_agents == 0
    out = decode_outputs(
        [fr], np.zeros((1, 1, 6, CFG.future, 2)), np.zeros((1, 1, 6, CFG.future)), np.zeros((1, 6))
    )
    assert out[0]["agents"] == [] and out[0]["score"] == 0.0 and out[0]["conflict_probability"] == 0.0
    assert out[0]["driver"] == "" and out[0]["counterpart"] == ""


def test_shorter_history_is_left_padded():
    rng = np.random.default_rng(6)
    seg = make_segment(rng, n=2, n_poly=0)
    short = dataclasses.replace(
        seg, **{k: getattr(seg, k)[:, 4:] for k in ("x", "y", "vx", "vy", "heading", "valid")}
    )
    fs, _ = build_features([short], CFG)
    assert not fs["agent_hist_mask"][0, :, :4].any()
    full, _ = build_features([seg], CFG)
    assert np.allclose(fs["agent_hist"][0, 0, 4:], full["agent_hist"][0, 0, 4:])


@pytest.mark.parametrize(
    ("change", "field"),
    [
        (lambda s: setattr(s, "vx", s.vx[:, :-1]), "vx"),
        (lambda s: s.x.__setitem__((0, 3), np.nan), r"agents\[0\]\.x\[3\]"),
        (lambda s: s.agent_types.__setitem__(1, "spaceship"), r"agents\[1\]\.type"),
        (lambda s: setattr(s, "dt", 0.2), "dt"),
        (lambda s: s.length.__setitem__(2, -1.0), r"agents\[2\]\.length"),
        (lambda s: s.agent_ids.__setitem__(1, "a0"), "agent_ids"),
        (lambda s: s.valid.__setitem__(0, False), r"agents\[0\]\.valid"),
        (lambda s: s.polylines.append(Polyline("river", np.zeros((3, 2)))), r"polylines\[5\]\.type"),
        (lambda s: s.polylines.append(Polyline("other", np.zeros((1, 2)))), r"polylines\[5\]\.points"),
    ],
)
def test_bad_segment_names_the_field(change, field):
    seg = make_segment(np.random.default_rng(7))
    change(seg)
    with pytest.raises(SegmentError, match=field) as info:
        build_features([seg], CFG)
    assert re.fullmatch(field + r".*", info.value.field)  # the field itself, apart from the reason
    err = info.value
    assert err.reason and str(err) == f"segment {seg.id!r}: {err.field}: {err.reason}"


def test_too_many_agents_is_rejected():
    cfg = FeatureConfig(max_agents=3)
    with pytest.raises(ValueError, match="max_agents"):
        validate_segment(make_segment(np.random.default_rng(8), n=4), cfg)


def test_risk_target_transform():
    cfg = FeatureConfig(risk_scale=2.5)
    r = np.array([0.0, 0.1, 1.0, 10.0, 1e4])
    t = risk_to_target(r, cfg)
    assert np.allclose(target_to_risk(t, cfg), r, rtol=1e-12)
    assert np.all(np.diff(t) > 0) and t[0] == 0.0
    assert target_to_risk(np.array([-3.0]), cfg)[0] == 0.0 and risk_to_target(np.array([-1.0]), cfg)[0] == 0.0


def test_targets_and_decode_round_trip():
    rng = np.random.default_rng(9)
    segs = [make_segment(rng, n=3, sid="a"), make_segment(rng, n=5, sid="b")]
    fb, frames = build_features(segs, CFG)
    futures = []
    for s in segs:
        n = s.num_agents
        fv = np.ones((n, CFG.future), bool)
        fv[0, 20:] = False
        futures.append(
            {
                "future_xy": np.stack(
                    [s.x[:, -1:] + np.arange(1, 31) * 0.5, s.y[:, -1:] + 0.0 * np.arange(30)], -1
                ),
                "future_valid": fv,
                "future_risk": rng.uniform(0, 5, (n, CFG.future)),
            }
        )
    tg = build_targets(futures, frames, CFG)
    assert tg["target_traj"].shape == (2, 5, CFG.future, 2) and not tg["target_valid"][0, 3:].any()
    assert not tg["target_valid"][0, 0, 20:].any()
    k = 4
    traj = np.repeat(tg["target_traj"][:, :, None], k, 2).astype(np.float32)
    risk = np.repeat(tg["target_risk"][:, :, None], k, 2)
    logits = np.array([[0.0, 2.0, 1.0, -1.0], [3.0, 0.0, 0.0, 0.0]])
    out = decode_outputs(frames, {"traj": traj, "risk": risk, "mode_logits": logits}, top_k=2)
    for res, fut, fr in zip(out, futures, frames, strict=True):
        assert [a["id"] for a in res["agents"]] == fr.agent_ids
        for i, a in enumerate(res["agents"]):
            v = fut["future_valid"][i]
            assert a["trajectories"].shape == (2, CFG.future, 2)
            assert np.abs(a["trajectories"][0][v] - fut["future_xy"][i][v]).max() < 1e-3
            assert np.allclose(a["risk"][v], fut["future_risk"][i][v], rtol=1e-5)  # same risk in every mode
        best = max(float(a["risk"].max()) for a in res["agents"])
        assert res["risk_peak"] == pytest.approx(best)
        # no fitted combiner: the score is the unfitted (monotone in the risk peak) probability
        assert not res["calibrated"] and res["score"] == res["conflict_probability"]
        assert res["score"] == pytest.approx(UNFITTED.probability(res["features"]))
    assert out[0]["modes"].tolist() == [1, 2] and np.all(np.diff(out[0]["agents"][0]["probabilities"]) <= 0)


def test_decode_weights_risk_by_mode_probability():
    seg = make_segment(np.random.default_rng(10), n=1, n_poly=0)
    _, frames = build_features([seg], CFG)
    risk_units = np.zeros((1, 1, 2, CFG.future))
    risk_units[0, 0, 0], risk_units[0, 0, 1] = 1.0, 3.0
    logits = np.log(np.array([[0.25, 0.75]]))
    out = decode_outputs(frames, np.zeros((1, 1, 2, CFG.future, 2)), risk_to_target(risk_units, CFG), logits)
    assert np.allclose(out[0]["agents"][0]["risk"], 0.25 * 1 + 0.75 * 3)
    assert out[0]["risk_peak"] == pytest.approx(2.5)
    assert out[0]["features"]["risk_peak"] == pytest.approx(np.log1p(2.5))


def test_config_loads_via_load_config(tmp_path):
    f = tmp_path / "f.toml"
    f.write_text("max_agents = 8\nmap_radius_m = 30.0\n")
    cfg = load_config(FeatureConfig, f, {"polyline_points": 12})
    assert (cfg.max_agents, cfg.map_radius_m, cfg.polyline_points) == (8, 30.0, 12)


# ------------------------------------------------------------------ polyline geometry oracles


def random_polylines(rng, q=40):
    out = []
    for _ in range(q):
        k = int(rng.integers(2, 12))
        pts = rng.uniform(-60, 60, 2) + np.cumsum(rng.normal(0, 8, (k, 2)), axis=0)
        if rng.random() < 0.2:
            pts[1] = pts[0]  # a repeated point
        out.append(pts)
    return out


def flat(polys):
    off = np.concatenate([[0], np.cumsum([len(p) for p in polys])])
    return P.drop_repeated_points(np.concatenate(polys), off)


def test_flat_clip_matches_reference_loop():
    rng = np.random.default_rng(11)
    polys = random_polylines(rng)
    pts, off = flat(polys)
    ref_polys = [pts[off[i] : off[i + 1]] for i in range(len(off) - 1)]
    for center, radius in [((0.0, 0.0), 30.0), ((10.0, -5.0), 12.0), ((500.0, 0.0), 5.0)]:
        c = np.array(center)
        cp, co, parent = P.clip_to_disk(pts, off, c, radius)
        ref = [(i, piece) for i, p in enumerate(ref_polys) for piece in P.clip_polyline_to_disk(p, c, radius)]
        assert len(ref) == len(parent)
        for q, (i, piece) in enumerate(ref):
            assert parent[q] == i
            assert np.allclose(cp[co[q] : co[q + 1]], piece, atol=1e-9)
            assert np.all(np.hypot(*(piece - c).T) <= radius + 1e-9)


def _assert_flat_clip_matches_loop(polys, center, radius):
    pts, off = flat(polys)
    cp, co, parent = P.clip_to_disk(pts, off, center, radius)
    ref = [
        (i, piece)
        for i in range(len(off) - 1)
        for piece in P.clip_polyline_to_disk(pts[off[i] : off[i + 1]], center, radius)
    ]
    assert [i for i, _ in ref] == parent.tolist()
    for q, (_, piece) in enumerate(ref):
        assert np.allclose(cp[co[q] : co[q + 1]], piece, atol=1e-9, rtol=0)


def test_flat_clip_matches_reference_loop_on_real_map(data_root):
    from model.maps import load_map

    gl = load_map(data_root / "maps" / "DR_USA_Intersection_GL.osm")
    polys = [pl.points for pl in gl.polylines]
    rng = np.random.default_rng(24)
    middle = np.mean(np.concatenate(polys), axis=0)
    for center in rng.normal(middle, 80.0, (6, 2)):
        for radius in (10.0, CFG.map_radius_m, 100.0):
            _assert_flat_clip_matches_loop(polys, center, radius)


def test_flat_clip_skips_far_segments_but_keeps_crossing_and_grazing_ones():
    rng = np.random.default_rng(25)
    polys = [np.array([[-1e5, 3.0], [1e5, 3.0]]), np.array([[-9.0, 5.0], [9.0, 5.0]])]  # crossing, tangent
    polys += [np.array([[x, 5.0 + 1e-7], [x + 1.0, 5.0 + 1e-7]]) for x in (-0.5, 40.0)]  # just outside
    polys += [rng.uniform(-1e3, 1e3, 2) + np.cumsum(rng.normal(0, 20, (30, 2)), axis=0) for _ in range(30)]
    for radius in (5.0, 50.0, 400.0):
        _assert_flat_clip_matches_loop(polys, np.zeros(2), radius)


def test_clip_keeps_long_segment_crossing_the_disk():
    pieces = P.clip_polyline_to_disk(np.array([[-100.0, 1.0], [100.0, 1.0]]), np.zeros(2), 10.0)
    assert len(pieces) == 1 and np.allclose(pieces[0], [[-np.sqrt(99), 1.0], [np.sqrt(99), 1.0]])


def test_flat_resample_split_pose_match_reference():
    rng = np.random.default_rng(12)
    pts, off = flat(random_polylines(rng, 25))
    lengths = P.polyline_lengths(pts, off)
    piece, lo, hi = P.split_intervals(lengths, 20.0)
    res = P.resample_intervals(pts, off, piece, lo, hi, 9)
    pose = P.pose_at_middle(pts, off, piece, lo, hi)
    q = 0
    for i in range(len(off) - 1):
        poly = pts[off[i] : off[i + 1]]
        parts = P.split_polyline(poly, 20.0)
        for part in parts:
            assert piece[q] == i
            assert np.allclose(P.interval_points(poly, lo[q], hi[q]), part, atol=1e-9)
            assert np.allclose(res[q], P.resample_polyline(part, 9), atol=1e-9)
            ref_pose = P.polyline_pose(part)
            assert np.allclose(pose[q, :2], ref_pose[:2], atol=1e-9)
            assert np.isclose(np.cos(pose[q, 2] - ref_pose[2]), 1.0, atol=1e-9)
            assert P.polyline_lengths(*flat([part]))[0] <= 20.0 + 1e-9
            q += 1
    assert q == len(piece)


def _interval_cases(rng, polys, k=60):
    """Random (polyline, lo, hi) intervals incl. whole polylines, exact vertex arc lengths, ends
    past the polyline and empty intervals: the cases where `interval_points` branches."""
    piece = rng.integers(0, len(polys), k)
    lengths = np.array([P._arc_length(polys[i])[-1] for i in piece])
    lo = rng.uniform(-0.1, 0.7, k) * lengths
    hi = lo + rng.uniform(0.0, 0.8, k) * lengths
    u = rng.random(k)
    lo = np.where(u < 0.25, 0.0, lo)
    hi = np.where(u < 0.35, lengths, np.where(u > 0.9, lengths * (1 + 1e-7), hi))
    for i in rng.integers(0, k, k // 3):
        s = P._arc_length(polys[piece[i]])
        near = 1e-9 * max(1.0, s[-1]) * rng.choice([0.0, -0.5, 0.5])  # on a vertex or within eps of it
        if rng.random() < 0.5:
            lo[i] = s[rng.integers(len(s))] + near
        else:
            hi[i] = s[rng.integers(len(s))] + near
    return piece, lo, hi


def _assert_flat_intervals_match_loop(polys, piece, lo, hi):
    off = np.concatenate([[0], np.cumsum([len(p) for p in polys])]).astype(np.int64)
    pts = np.concatenate(polys)
    s = P.exact_local_arc_length(pts, off)
    assert all(np.array_equal(s[off[i] : off[i + 1]], P._arc_length(p)) for i, p in enumerate(polys))
    out, out_off = P.interval_points_flat(pts, off, piece, lo, hi)
    assert len(out_off) == len(piece) + 1
    for k, (q, a, b) in enumerate(zip(piece, lo, hi, strict=True)):
        assert np.array_equal(out[out_off[k] : out_off[k + 1]], P.interval_points(polys[q], a, b))


def test_flat_interval_points_equal_reference_loop_on_random_polylines():
    rng = np.random.default_rng(21)
    for _ in range(20):
        polys = random_polylines(rng, int(rng.integers(1, 15)))
        polys = [np.repeat(p, rng.integers(1, 3, len(p)), axis=0) for p in polys]  # repeated points too
        _assert_flat_intervals_match_loop(polys, *_interval_cases(rng, polys))
    # very uneven lengths take the non-padded arc-length path
    one_long = [np.cumsum(rng.normal(0, 1, (3000, 2)), axis=0)] + random_polylines(rng, 30)
    _assert_flat_intervals_match_loop(one_long, *_interval_cases(rng, one_long))


def test_flat_interval_points_equal_reference_loop_on_real_map(data_root):
    from model.maps import crop_polylines, load_map

    gl = load_map(data_root / "maps" / "DR_USA_Intersection_GL.osm")
    center = np.mean(np.concatenate([p.points for p in gl.polylines]), axis=0)
    cropped = [pl.points for pl in crop_polylines(gl, center, 100.0)]
    pts, off = flat(cropped)
    clipped, c_off, _ = P.clip_to_disk(pts, off, center, CFG.map_radius_m)
    piece, lo, hi = P.split_intervals(P.polyline_lengths(clipped, c_off), CFG.polyline_max_length_m)
    polys = [clipped[c_off[i] : c_off[i + 1]] for i in range(len(c_off) - 1)]
    _assert_flat_intervals_match_loop(polys, piece, lo, hi)
    _assert_flat_intervals_match_loop(polys, *_interval_cases(np.random.default_rng(22), polys))


def test_polyline_errors_name_the_first_bad_polyline():
    seg = make_segment(np.random.default_rng(23), n_poly=4)
    bad_points = seg.polylines[1].points.copy()
    bad_points[0, 0] = np.nan
    seg.polylines[1] = Polyline("centerline", bad_points)
    seg.polylines[3] = Polyline("no_such_type", seg.polylines[3].points)
    with pytest.raises(ValueError, match=r"polylines\[1\]\.points.*non-finite"):
        validate_segment(seg, CFG)
    seg.polylines[1] = Polyline("centerline", np.full((2, 2), 1e9))
    with pytest.raises(ValueError, match=r"polylines\[1\]\.points.*out-of-range"):
        validate_segment(seg, CFG)
    seg.polylines[1] = Polyline("centerline", bad_points[:, :1])
    with pytest.raises(ValueError, match=r"polylines\[1\]\.points.*shape"):
        validate_segment(seg, CFG)
    seg.polylines[1] = Polyline("centerline", np.zeros((2, 2)))
    with pytest.raises(ValueError, match=r"polylines\[3\]\.type"):
        validate_segment(seg, CFG)


def test_resample_is_equally_spaced():
    pts = np.array([[0.0, 0.0], [3.0, 0.0], [3.0, 4.0]])
    r = P.resample_polyline(pts, 8)
    assert np.allclose(np.hypot(*np.diff(r, axis=0).T), 1.0)


def test_prepare_polylines_crops_selects_and_is_idempotent():
    rng = np.random.default_rng(13)
    cfg = FeatureConfig(max_polylines=10, map_radius_m=40.0, polyline_max_length_m=15.0)
    polys = [Polyline("centerline", p) for p in random_polylines(rng, 60)]
    agents = np.array([[5.0, 5.0], [-10.0, 0.0]])
    kept = prepare_polylines(polys, np.zeros(2), agents, cfg)
    assert len(kept) == 10
    for pl in kept:
        assert np.all(np.hypot(*pl.points.T) <= 40.0 + 1e-9)
        assert P.polyline_lengths(*flat([pl.points]))[0] <= 15.0 + 1e-9
    again = prepare_polylines(kept, np.zeros(2), agents, cfg)
    assert len(again) == len(kept)
    assert all(np.allclose(a.points, b.points, atol=1e-9) for a, b in zip(again, kept, strict=True))
    # the kept ones are the nearest: every dropped piece is at least as far as the farthest kept one
    everything = prepare_polylines(polys, np.zeros(2), agents, dataclasses.replace(cfg, max_polylines=10_000))

    def dist(pl):
        r = P.resample_polyline(pl.points, cfg.polyline_points)
        return np.hypot(r[:, None, 0] - agents[:, 0], r[:, None, 1] - agents[:, 1]).min()

    kept_d = max(dist(p) for p in kept)
    assert sum(dist(p) < kept_d - 1e-9 for p in everything) <= len(kept)


def test_map_features_in_polyline_frame():
    seg = make_segment(np.random.default_rng(14), n=1, n_poly=0, offset=(0.0, 0.0))
    seg.polylines = [Polyline("stop_line", np.array([[0.0, 5.0], [0.0, 15.0]]))]
    fb, (frame,) = build_features([seg], CFG)
    pose = fb["map_pose"][0, 0].astype(np.float64)
    assert np.allclose(pose[:2] + frame.origin, [0.0, 10.0], atol=1e-4)
    assert np.isclose(pose[2], np.pi / 2, atol=1e-6)
    assert np.allclose(fb["map_points"][0, 0, :, 1], 0.0, atol=1e-5)
    assert np.allclose(fb["map_points"][0, 0, [0, -1], 0], [-5.0, 5.0], atol=1e-5)
    assert fb["map_attr"][0, 0, POLYLINE_TYPES.index("stop_line")] == 1.0


def test_feature_and_map_modules_never_import_torch():
    import subprocess
    import sys

    code = (
        "import sys, model.features, model.maps, model.polylines; "
        "bad = [m for m in sys.modules if m.split('.')[0] in ('torch', 'training', 'service')]; "
        "assert not bad, bad"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


# --- the batch-wide map features == the per-segment implementation they replaced (bit for bit) ---


def _assert_same_segment_arrays(segs, cfg=CFG):
    from fast_path_reference import segment_arrays_reference

    from model.features import _segments_arrays

    checked = [validate_segment(s, cfg) for s in segs]
    got = _segments_arrays(checked, cfg)
    for seg, (arrays, frame) in zip(checked, got, strict=True):
        ref_arrays, ref_frame = segment_arrays_reference(seg, cfg)
        assert arrays.keys() == ref_arrays.keys()
        for name, want in ref_arrays.items():
            assert arrays[name].dtype == want.dtype and arrays[name].shape == want.shape, name
            assert np.array_equal(arrays[name], want), name
        for field in ("segment_id", "agent_ids", "num_agents", "num_polylines"):
            assert getattr(frame, field) == getattr(ref_frame, field), field
        assert np.array_equal(frame.origin, ref_frame.origin)
        assert np.array_equal(frame.agent_pose, ref_frame.agent_pose)
        assert np.array_equal(frame.agent_valid, ref_frame.agent_valid)
    fast, _ = build_features(checked, cfg)
    want = build_features(checked[:1], cfg, n_agents=fast["agent_mask"].shape[1],
                          n_polylines=fast["map_mask"].shape[1])[0]
    for name in FEATURE_NAMES:  # row 0 of the batch is the segment built alone
        assert np.array_equal(fast[name][:1], want[name]), name


def _mixed_segments(rng, count):
    segs = []
    for k in range(count):
        offset = tuple(rng.uniform(-5e4, 5e4, 2))
        seg = make_segment(rng, n=int(rng.integers(1, 9)), n_poly=int(rng.integers(0, 90)), sid=f"s{k}",
                           offset=offset)
        for pl in seg.polylines:  # long polylines (split), far ones (dropped), repeated points
            if rng.random() < 0.2:
                pl.points = pl.points[0] + np.cumsum(rng.normal(0, 25, (int(rng.integers(2, 15)), 2)), axis=0)
            if rng.random() < 0.1:
                pl.points = pl.points + rng.normal(0, 200, 2)
            if rng.random() < 0.1 and len(pl.points) > 2:
                pl.points[2] = pl.points[1]
        segs.append(seg)
    return segs


@pytest.mark.parametrize("seed", range(6))
def test_batched_map_features_equal_the_per_segment_reference_on_random_segments(seed):
    rng = np.random.default_rng(500 + seed)
    segs = _mixed_segments(rng, 10)
    _assert_same_segment_arrays(segs)
    # a tight budget forces the selection of the nearest pieces
    _assert_same_segment_arrays(segs, dataclasses.replace(CFG, max_polylines=7, polyline_max_length_m=8.0))


def test_batched_map_features_with_empty_maps_and_no_agents():
    rng = np.random.default_rng(9)
    segs = _mixed_segments(rng, 3)
    segs[1].polylines = []
    empty = make_segment(rng, n=1, n_poly=0, sid="empty")
    far = make_segment(rng, n=2, n_poly=4, sid="far")
    for pl in far.polylines:
        pl.points = pl.points + 1e3  # nothing within the disk
    h = CFG.history
    nobody = Segment(id="nobody", dt=0.1, agent_ids=[], agent_types=[], length=np.zeros(0), width=np.zeros(0),
                     x=np.zeros((0, h)), y=np.zeros((0, h)), vx=np.zeros((0, h)), vy=np.zeros((0, h)),
                     heading=np.zeros((0, h)), valid=np.zeros((0, h), bool), polylines=segs[0].polylines)
    _assert_same_segment_arrays([empty] + segs + [far, nobody])
    _assert_same_segment_arrays([empty])
    _assert_same_segment_arrays([nobody])


def _as_list(seg):
    """The segment's polylines as Polyline objects, as a plain Segment carries them."""
    return [Polyline(pl.type, pl.points.copy()) for pl in seg.polylines]


def test_a_polyline_set_is_the_sequence_of_its_polylines():
    import pickle

    rng = np.random.default_rng(4)
    raw = make_segment(rng, n=3, n_poly=5, sid="p")
    packed = validate_segment(raw, CFG).polylines
    lines = [Polyline(pl.type, np.asarray(pl.points, dtype=np.float64)) for pl in raw.polylines]
    assert type(packed) is PolylineSet
    assert len(packed) == 5 and [pl.type for pl in packed] == [pl.type for pl in lines]
    for got, want in zip(packed, lines, strict=True):
        assert np.array_equal(got.points, want.points)
    assert np.array_equal(packed[-1].points, lines[-1].points) and packed[-1].type == lines[-1].type
    assert [pl.type for pl in packed[1:4]] == [pl.type for pl in lines[1:4]]
    with pytest.raises(IndexError):
        packed[5]
    again = pickle.loads(pickle.dumps(packed))
    assert again.types == packed.types and np.array_equal(again.points, packed.points)
    assert PolylineSet.of(packed) is packed
    with pytest.raises(ValueError, match="do not agree"):
        PolylineSet(["other"], np.zeros((3, 2)), [2])


def test_a_validated_segment_always_carries_one_polyline_set():
    """Whoever makes a ValidatedSegment (validate_segment, the service's validator, the shard
    reader) hands build_features one PolylineSet; a list given is packed, equal point for point."""
    rng = np.random.default_rng(5)
    seg = validate_segment(make_segment(rng, n=2, n_poly=6, sid="v"), CFG)
    lines = _as_list(seg)
    rebuilt = dataclasses.replace(seg, polylines=lines)
    assert type(rebuilt.polylines) is PolylineSet
    assert [pl.type for pl in rebuilt.polylines] == [pl.type for pl in lines]
    assert all(np.array_equal(a.points, b.points) for a, b in zip(rebuilt.polylines, lines, strict=True))
    assert type(dataclasses.replace(seg, polylines=[]).polylines) is PolylineSet
    plain = Segment(**{**{f.name: getattr(seg, f.name) for f in dataclasses.fields(seg)}, "polylines": lines})
    assert plain.polylines is lines  # a plain Segment keeps what it is given, for validation to name
    # validate_segment of a segment carrying a set (a map's crop) checks its coordinates too
    points = np.array([[0.0, 0.0], [1.0, 1.0], [2.0, np.nan], [3.0, 3.0]])
    bad = PolylineSet(["centerline"] * 2, points, [2, 2])
    with pytest.raises(SegmentError, match=r"polylines\[1\]\.points"):
        validate_segment(dataclasses.replace(make_segment(rng, n=2, n_poly=0, sid="w"), polylines=bad), CFG)


@pytest.mark.parametrize("seed", range(3))
def test_taking_polylines_from_a_set_equals_indexing_the_list(seed):
    rng = np.random.default_rng(40 + seed)
    seg = validate_segment(make_segment(rng, n=2, n_poly=int(rng.integers(1, 30)), sid="t"), CFG)
    packed, lines = seg.polylines, _as_list(seg)
    for idx in (np.arange(len(lines)), rng.permutation(len(lines))[: len(lines) // 2],
                np.array([len(lines) - 1, 0, len(lines) - 1]), np.zeros(0, dtype=np.int64)):
        got = packed.take(idx)
        want = [lines[i] for i in idx.tolist()]
        assert [pl.type for pl in got] == [pl.type for pl in want]
        assert len(got.points) == sum(len(pl.points) for pl in want)
        assert all(np.array_equal(a.points, b.points) for a, b in zip(got, want, strict=True))


def test_batched_map_features_equal_the_reference_on_real_windows(data_root):
    from fast_path_reference import recording_windows

    path = data_root / "recorded_trackfiles" / "DR_USA_Roundabout_EP" / "vehicle_tracks_000.csv.gz"
    windows = recording_windows(str(path))
    segs = [w.segment for w in windows[:64]]
    assert sum(len(s.polylines) for s in segs) > 1000
    for lo in range(0, len(segs), 32):
        _assert_same_segment_arrays(segs[lo:lo + 32])
    for seg in segs[::16]:  # batches of one (the service) take the single-segment shortcuts
        _assert_same_segment_arrays([seg])


def test_batched_map_features_equal_the_reference_with_a_whole_real_map(data_root):
    """Service-style segments carrying the scenario's whole map: clipping and selection matter."""
    from fast_path_reference import recording_windows

    from model.maps import load_map

    path = data_root / "recorded_trackfiles" / "DR_USA_Roundabout_EP" / "vehicle_tracks_000.csv.gz"
    whole = load_map(data_root / "maps" / "DR_USA_Roundabout_EP.osm")
    polys = [Polyline(pl.type, pl.points) for pl in whole.polylines]
    segs = [dataclasses.replace(w.segment, polylines=polys) for w in recording_windows(str(path))[:40:4]]
    assert len(polys) > CFG.max_polylines
    _assert_same_segment_arrays(segs)


# --- validate_segment's one-pass history checks and polyline fast path == the reference ---


def _validated_equal(got, want):
    assert type(got) is type(want)
    for field in dataclasses.fields(want):
        g, w = getattr(got, field.name), getattr(want, field.name)
        if field.name == "polylines":
            assert len(g) == len(w)
            for pg, pw in zip(g, w, strict=True):
                assert pg.type == pw.type and pg.points.dtype == pw.points.dtype
                assert np.array_equal(pg.points, pw.points)
        elif isinstance(w, np.ndarray):
            assert g.dtype == w.dtype and g.shape == w.shape and np.array_equal(g, w), field.name
        else:
            assert g == w, field.name


def _same_validation(seg, cfg=CFG):
    from fast_path_reference import validate_segment_reference

    try:
        want = validate_segment_reference(seg, cfg)
    except SegmentError as exc:
        with pytest.raises(SegmentError) as got:
            validate_segment(seg, cfg)
        assert str(got.value) == str(exc) and (got.value.field, got.value.reason) == (exc.field, exc.reason)
        return str(exc)
    _validated_equal(validate_segment(seg, cfg), want)
    return None


def _broken(rng, how):
    seg = make_segment(rng, n=5, n_poly=6)
    if how == "nan_x":
        seg.x[2, 5] = np.nan
    elif how == "nan_x_and_inf_vy":  # the first array's error wins
        seg.x[3, 7], seg.vy[0, 1] = np.nan, np.inf
    elif how == "nan_in_unobserved_frame":  # ignored: frame 0 of agent 1 is not valid
        seg.heading[1, 0] = np.nan
    elif how == "huge_y":
        seg.y[4, 9] = 2e6
    elif how == "huge_vx":  # only x, y have a range
        seg.vx[4, 9] = 2e6
    elif how == "nan_x_then_bad_vy_shape":  # an earlier array's bad value comes before a later shape error
        seg.x[0, 9], seg.vy = np.nan, seg.vy[:, :3]
    elif how == "bad_vy_shape":
        seg.vy = seg.vy[:, :3]
    elif how == "nan_y_then_text_heading":
        seg.y[1, 9], seg.heading = np.nan, [["a"] * 10] * 5
    elif how == "text_heading":
        seg.heading = [["a"] * 10] * 5
    elif how == "short_history":
        for name in ("x", "y", "vx", "vy", "heading", "valid"):
            setattr(seg, name, getattr(seg, name)[:, 4:])
    elif how == "polyline_lists":
        seg.polylines[1].points = seg.polylines[1].points.tolist()
    elif how == "polyline_float32":
        seg.polylines[2].points = seg.polylines[2].points.astype(np.float32)
    elif how == "polyline_big_endian":
        seg.polylines[2].points = seg.polylines[2].points.astype(">f8")
    elif how == "polyline_unknown_type":
        seg.polylines[3].type = "river"
    elif how == "polyline_unhashable_type":
        seg.polylines[3].type = ["lane_solid"]
    elif how == "polyline_nan_then_bad_type":  # the coordinates of earlier polylines are checked first
        seg.polylines[1].points[0, 0] = np.nan
        seg.polylines[4].type = "river"
    elif how == "polyline_one_point":
        seg.polylines[0].points = seg.polylines[0].points[:1]
    elif how == "polyline_3d":
        seg.polylines[5].points = np.ones((4, 3))
    elif how == "polyline_huge":
        seg.polylines[5].points[1, 1] = 5e6
    return seg


@pytest.mark.parametrize("how", [
    "nan_x", "nan_x_and_inf_vy", "nan_in_unobserved_frame", "huge_y", "huge_vx", "nan_x_then_bad_vy_shape",
    "bad_vy_shape", "nan_y_then_text_heading", "text_heading", "short_history", "polyline_lists",
    "polyline_float32", "polyline_big_endian", "polyline_unknown_type", "polyline_unhashable_type",
    "polyline_nan_then_bad_type", "polyline_one_point", "polyline_3d", "polyline_huge",
])
def test_validate_segment_equals_the_reference_on_broken_segments(how):
    message = _same_validation(_broken(np.random.default_rng(31), how))
    accepted = {"nan_in_unobserved_frame", "huge_vx", "short_history", "polyline_lists", "polyline_float32",
                "polyline_big_endian"}
    assert (message is None) == (how in accepted), message


def test_validate_segment_equals_the_reference_on_valid_and_real_segments(data_root):
    from fast_path_reference import recording_windows

    rng = np.random.default_rng(32)
    for _ in range(20):
        seg = make_segment(rng, n=int(rng.integers(1, 12)), n_poly=int(rng.integers(0, 70)))
        assert _same_validation(seg) is None
    path = data_root / "recorded_trackfiles" / "DR_USA_Roundabout_EP" / "vehicle_tracks_000.csv.gz"
    for w in recording_windows(str(path))[:40]:
        assert _same_validation(w.segment) is None


def test_batch_wide_decode_transforms_equal_the_per_segment_ones(data_root):
    """Trajectories, risks and mode order that decode_outputs now computes for the whole batch at
    once equal the per-segment expressions it used before, bit for bit."""
    from fast_path_reference import recording_windows

    from model.features import softmax

    path = data_root / "recorded_trackfiles" / "DR_USA_Roundabout_EP" / "vehicle_tracks_000.csv.gz"
    segs = [w.segment for w in recording_windows(str(path))[:24]]
    feats, frames = build_features(segs, CFG)
    rng = np.random.default_rng(5)
    b, n_pad = feats["agent_mask"].shape
    k_modes = 6
    traj = rng.normal(0, 10, (b, n_pad, k_modes, CFG.future, 2)).astype(np.float32)
    risk = rng.normal(0, 1, (b, n_pad, k_modes, CFG.future)).astype(np.float32)
    logits = rng.normal(0, 2, (b, k_modes)).astype(np.float32)
    logits[3] = logits[3, 0]  # ties: the stable order
    results = decode_outputs(frames, traj, risk, logits, top_k=3, cfg=CFG)
    probs = softmax(logits, axis=-1)
    for i, (fr, res) in enumerate(zip(frames, results, strict=True)):
        order = np.argsort(-probs[i], kind="stable")[:3]
        assert np.array_equal(res["modes"], order)
        n = fr.num_agents
        glob = to_global(np.asarray(traj[i, :n], np.float64), fr.agent_pose[:, None, :])[:, order]
        weighted = np.einsum("k,nkf->nf", probs[i], target_to_risk(np.asarray(risk[i, :n], np.float64), CFG))
        for a, agent in enumerate(res["agents"]):
            assert np.array_equal(agent["trajectories"], glob[a])
            assert np.array_equal(agent["risk"], weighted[a])


def test_flat_clip_with_one_centre_per_polyline_equals_clipping_each_alone():
    rng = np.random.default_rng(12)
    polys = random_polylines(rng, q=60)
    pts, off = flat(polys)
    centres = np.array([p[0] for p in polys]) + rng.normal(0, 20, (len(polys), 2))  # in, out, crossing
    got_pts, got_off, got_parent = P.clip_to_disk(pts, off, centres, 30.0)
    pieces, parents = [], []
    for q in range(len(polys)):
        p, o, par = P.clip_to_disk(pts[off[q]:off[q + 1]], off[q:q + 2] - off[q], centres[q], 30.0)
        pieces += [p[o[k]:o[k + 1]] for k in range(len(par))]
        parents += [q] * len(par)
    assert got_parent.tolist() == parents and len(set(parents)) >= 20
    for k, piece in enumerate(pieces):
        assert np.array_equal(got_pts[got_off[k]:got_off[k + 1]], piece)


# --- the compiled map loops (model.polyline_kernels) equal the numpy forms they replaced ---


def _kernel_cases(seed: int, trials: int = 120):
    """Random flat polyline sets: repeated points (runs of them), one centre per polyline or one
    for all, radii from a few metres to past the whole map, empty polylines in between."""
    rng = np.random.default_rng(seed)
    for trial in range(trials):
        polys = random_polylines(rng, int(rng.integers(1, 14)))
        if trial % 3 == 0:
            polys = [np.repeat(p, rng.integers(1, 4, len(p)), axis=0) for p in polys]
        if trial % 7 == 0 and len(polys) > 2:
            polys[1] = polys[1][:0]  # an empty polyline inside the flat arrays
        off = np.concatenate([[0], np.cumsum([len(p) for p in polys])]).astype(np.int64)
        centres = rng.uniform(-60, 60, (len(polys), 2))
        if trial % 2:
            centres[:] = centres[0]
        yield np.concatenate(polys), off, centres, float(rng.choice([3.0, 20.0, 45.0, 500.0]))


def _assert_kernels_equal_numpy(pts, off, centres, radius, seg_of=None):
    from fast_path_reference import segment_arc_reference

    from model import polyline_kernels as K

    got = K.clip_to_disks(pts, off, centres, radius)
    ref = P.clip_to_disk(*P.drop_repeated_points(pts, off), centres, radius)
    for g, r in zip(got, ref, strict=True):
        assert g.dtype == r.dtype and np.array_equal(g, r)
    cp, co, parent = ref
    if seg_of is None:
        seg_of = np.sort(np.random.default_rng(len(cp)).integers(0, 3, len(parent)))
    assert np.array_equal(K.segment_arc(cp, co, seg_of), segment_arc_reference(cp, co, seg_of, 3))
    if len(parent):
        piece, lo, hi = P.split_intervals(P.polyline_lengths(cp, co), 7.0)
        got = K.interval_points(cp, co, piece, lo, hi)
        for g, r in zip(got, P.interval_points_flat(cp, co, piece, lo, hi), strict=True):
            assert np.array_equal(g, r)
    _assert_piece_loops_equal_numpy(cp, co, seg_of, 3)
    return len(parent)


def _segment_polylines(points, offsets, seg_of, g):
    """Segment g's own polylines out of a flat set of many segments': (points, offsets, first index)."""
    q0, q1 = np.searchsorted(seg_of, [g, g + 1])
    return points[offsets[q0]:offsets[q1]], offsets[q0:q1 + 1] - offsets[q0], q0


def _assert_piece_loops_equal_numpy(cp, co, seg_of, n_seg, max_length=7.0, n_points=CFG.polyline_points):
    """resample_pieces and piece_middles over many segments at once == the numpy forms on each
    segment's own polylines (split_intervals, resample_intervals, interval_points_flat,
    drop_repeated_points, pose_at_middle), bit for bit."""
    from model import polyline_kernels as K

    arc = K.segment_arc(cp, co, seg_of)
    piece, lo, hi, res, k_bounds = K.resample_pieces(cp, co, seg_of, arc, n_seg, max_length,
                                                     np.linspace(0.0, 1.0, n_points))
    keep = np.random.default_rng(len(piece)).random(len(piece)) < 0.7  # any subset may be kept
    kept_seg = seg_of[piece[keep]]
    pts2, off2, x_mid, y_mid, i_mid, j_mid, m_bounds = K.piece_middles(
        cp, co, piece[keep], lo[keep], hi[keep], kept_seg, n_seg)
    direction = np.where(j_mid > i_mid, np.arctan2(pts2[j_mid, 1] - pts2[i_mid, 1],
                                                   pts2[j_mid, 0] - pts2[i_mid, 0]), 0.0)
    for g in range(n_seg):
        pts, off, q0 = _segment_polylines(cp, co, seg_of, g)
        p_g, lo_g, hi_g = P.split_intervals(P.polyline_lengths(pts, off), max_length)
        k0, k1 = k_bounds[g], k_bounds[g + 1]
        assert np.array_equal(piece[k0:k1], p_g + q0) and np.array_equal(lo[k0:k1], lo_g)
        assert np.array_equal(hi[k0:k1], hi_g)
        assert np.array_equal(res[k0:k1], P.resample_intervals(pts, off, p_g, lo_g, hi_g, n_points))
        sel = keep[k0:k1]
        kept_pts, kept_off = P.drop_repeated_points(*P.interval_points_flat(pts, off, p_g[sel], lo_g[sel],
                                                                             hi_g[sel]))
        m0, m1 = m_bounds[g], m_bounds[g + 1]
        assert np.array_equal(pts2[off2[m0]:off2[m1]], kept_pts)
        assert np.array_equal(off2[m0:m1 + 1] - off2[m0], kept_off)
        m = len(kept_off) - 1
        want = P.pose_at_middle(kept_pts, kept_off, np.arange(m), np.zeros(m),
                                P.polyline_lengths(kept_pts, kept_off))
        assert np.array_equal(np.stack([x_mid[m0:m1], y_mid[m0:m1], direction[m0:m1]], axis=-1), want)


def test_compiled_interp_and_search_equal_numpy_with_ties_and_out_of_range_points():
    """The sorted-key interpolation and search inside the piece loops == np.interp and
    np.searchsorted(side="right"), keys with runs of equal values, queries on, between and
    outside the keys, and NaN."""
    from model import polyline_kernels as K

    rng = np.random.default_rng(41)
    for trial in range(400):
        n = int(rng.integers(1, 30))
        keys = np.sort(np.round(rng.uniform(-5, 5, n), int(rng.integers(0, 3))))  # rounding makes ties
        values = rng.normal(0, 10, (n, 2))
        if trial % 4 == 0:
            values[rng.integers(0, n, n // 2), 1] = values[0, 1]  # equal neighbours (flat steps)
        queries = np.concatenate([keys, rng.uniform(-6, 6, 20), [np.nan, -np.inf, np.inf]])
        lead = int(rng.integers(0, 3))  # the keys sit inside a longer array, from `lead`
        s = np.concatenate([np.full(lead, -1e9), keys, np.full(2, 1e9)])
        v = np.concatenate([np.zeros((lead, 2)), values, np.zeros((2, 2))])
        for x in queries:
            for col in (0, 1):
                j = K._after_last_at_most(s, lead, n, x) - 1
                got, want = K._interp_from(s, v, col, lead, n, x, j), np.interp(x, keys, values[:, col])
                assert got == want or (np.isnan(got) and np.isnan(want)), (trial, x, col)
            if not np.isnan(x):
                assert K._after_last_at_most(s, lead, n, x) == lead + np.searchsorted(keys, x, side="right")


@pytest.mark.parametrize("seed", [0, 1])
def test_compiled_map_loops_equal_the_numpy_forms_on_random_polylines(seed):
    pieces = [_assert_kernels_equal_numpy(*case) for case in _kernel_cases(seed)]
    assert sum(p > 0 for p in pieces) > 60 and sum(p == 0 for p in pieces) > 3  # both outcomes met


def test_compiled_interval_loop_equals_the_numpy_form_at_its_branches():
    from model import polyline_kernels as K

    rng = np.random.default_rng(31)
    for _ in range(20):
        polys = random_polylines(rng, int(rng.integers(1, 15)))
        pts, off = flat(polys)
        kept = [pts[off[i]:off[i + 1]] for i in range(len(off) - 1)]
        piece, lo, hi = _interval_cases(rng, kept)
        got = K.interval_points(pts, off, piece, lo, hi)
        for g, r in zip(got, P.interval_points_flat(pts, off, piece, lo, hi), strict=True):
            assert np.array_equal(g, r)


def test_compiled_map_loops_equal_the_numpy_forms_on_a_real_map(data_root):
    from model.maps import load_map

    gl = load_map(data_root / "maps" / "DR_USA_Intersection_GL.osm")
    polys = [np.asarray(p.points, dtype=np.float64) for p in gl.polylines]
    pts = np.concatenate(polys)
    off = np.concatenate([[0], np.cumsum([len(p) for p in polys])]).astype(np.int64)
    rng = np.random.default_rng(5)
    for centre in pts[rng.integers(0, len(pts), 6)]:  # disks around points of the map
        for radius in (CFG.map_radius_m, 15.0):
            n = _assert_kernels_equal_numpy(pts, off, np.broadcast_to(centre, (len(polys), 2)), radius,
                                            seg_of=None)
            assert n > 0


def test_compiled_map_loops_refuse_arrays_they_would_read_past():
    from model import polyline_kernels as K

    pts = np.zeros((4, 2))
    with pytest.raises(ValueError, match="offsets"):
        K.clip_to_disks(pts, np.array([0, 5]), np.zeros((1, 2)), 10.0)
    with pytest.raises(ValueError, match="offsets"):
        K.segment_arc(pts, np.array([0, 3, 2, 4]), np.zeros(3, dtype=np.int64))
    with pytest.raises(ValueError, match="segment indices"):
        K.segment_arc(pts, np.array([0, 4]), np.zeros(2, dtype=np.int64))
    with pytest.raises(ValueError, match=r"\(Z, 2\)"):
        K.clip_to_disks(np.zeros((4, 3)), np.array([0, 4]), np.zeros((1, 2)), 10.0)
    with pytest.raises(IndexError):
        K.interval_points(pts, np.array([0, 4]), np.array([1]), np.array([0.0]), np.array([1.0]))
    with pytest.raises(IndexError):
        K.interval_points(pts, np.array([0, 0, 4]), np.array([0]), np.array([0.0]), np.array([1.0]))
    with pytest.raises(ValueError, match="empty polyline"):
        K.resample_pieces(pts, np.array([0, 4, 4]), np.zeros(2, dtype=np.int64), np.zeros(4), 1, 8.0,
                          np.linspace(0.0, 1.0, 3))
    with pytest.raises(IndexError):
        K.piece_middles(pts, np.array([0, 0, 4]), np.array([0]), np.array([0.0]), np.array([1.0]),
                        np.zeros(1, dtype=np.int64), 1)


def test_compiled_nearest_gaps_equal_the_numpy_grid():
    """The distance that picks which polylines a segment keeps: the compiled loop (squared
    distances first, the exact hypot only near the least) against the (M, P, agents) grid of hypot
    it replaced, bit for bit, NaN propagating as numpy's min does."""
    from model import polyline_kernels as K

    rng = np.random.default_rng(8)
    for trial in range(300):  # scales from mm to 10 km, rounded points (exact ties), zero distances
        scale = 10 ** rng.uniform(-3, 4)
        res = rng.normal(0, 40, (int(rng.integers(1, 90)), CFG.polyline_points, 2)) * scale
        agents = rng.normal(0, 30, (int(rng.integers(1, 12)), 2)) * scale
        if trial % 5 == 0:
            res, agents = np.round(res), np.round(agents)
        if trial % 7 == 0:
            agents[0] = res[0, 0]
        grid = np.hypot(res[:, :, None, 0] - agents[:, 0], res[:, :, None, 1] - agents[:, 1]).min(axis=(1, 2))
        assert np.array_equal(K.nearest_gaps(res, agents), grid)
    res[0, 3, 1] = np.nan
    got = K.nearest_gaps(res, agents)
    assert np.isnan(got[0]) and np.isfinite(got[1:]).all()
    with pytest.raises(ValueError, match="agents"):
        K.nearest_gaps(res, np.zeros((0, 2)))
