"""Windows (frames, agents, masks, targets) on a synthetic recording with known frames; cache round trip."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from model.features import FeatureConfig, build_features, build_targets
from risk_labels.config import RiskLabelConfig
from risk_labels.types import Recording
from training.cache import (
    arrays_to_windows,
    build_cache,
    iter_windows,
    load_shard,
    read_shard_meta,
    split_by_recording,
    windows_to_arrays,
    write_shard,
)
from training.windows import select_agents, window_starts, windows_from_recording

CFG = FeatureConfig()
T = 65
PRESENT = {  # agent -> frame indices present
    0: range(0, 65),
    1: range(5, 65),  # partial history in window 0
    2: range(0, 9),  # gone before window 0's last history frame (index 9)
    3: range(0, 31),  # leaves during window 1's future
    4: range(0, 65),  # far away
}


def make_recording(name="Toy_Scenario/vehicle_tracks_000") -> Recording:
    a = len(PRESENT)
    valid = np.zeros((a, T), bool)
    for i, fr in PRESENT.items():
        valid[i, list(fr)] = True
    t = np.arange(T) * 0.1
    x0 = np.array([0.0, -10.0, 5.0, 3.0, 200.0])
    y0 = np.array([0.0, 3.5, -3.5, 7.0, 0.0])
    speed = np.array([5.0, 8.0, 2.0, 4.0, 1.0])
    x = np.where(valid, x0[:, None] + speed[:, None] * t, 0.0)
    y = np.where(valid, np.repeat(y0[:, None], T, 1), 0.0)
    vx = np.where(valid, np.repeat(speed[:, None], T, 1), 0.0)
    return Recording(
        name=name,
        scenario=name.split("/")[0],
        track_ids=np.arange(1, a + 1, dtype=np.int64),
        frame_ids=np.arange(101, 101 + T, dtype=np.int64),
        agent_type=np.array(["car", "car", "truck", "bicycle", "car"]),
        length=np.array([4.5, 4.0, 9.0, 1.8, 4.6]),
        width=np.array([1.8, 1.7, 2.5, 0.6, 1.9]),
        x=x,
        y=y,
        vx=vx,
        vy=np.zeros((a, T)),
        psi=np.zeros((a, T)),
        valid=valid,
    )


def make_labels(rec: Recording) -> dict[str, np.ndarray]:
    code = np.arange(rec.num_agents)[:, None] * 1000.0 + np.arange(rec.num_frames)[None, :]
    return {
        "risk": np.where(rec.valid, code, np.nan),
        "ttc": np.where(rec.valid, code + 0.5, np.nan),
    }


def test_window_starts():
    assert window_starts(65, CFG).tolist() == [0, 10, 20]
    assert window_starts(40, CFG).tolist() == [0] and window_starts(39, CFG).size == 0


def test_windows_frames_agents_and_masks():
    rec = make_recording()
    ws = windows_from_recording(rec, make_labels(rec), CFG)
    assert [w.start_frame for w in ws] == [101, 111, 121]
    assert [w.track_ids.tolist() for w in ws] == [[1, 2, 4, 5], [1, 2, 4, 5], [1, 2, 4, 5]]
    w0, w1 = ws[0], ws[1]
    assert w0.segment.id == "Toy_Scenario/vehicle_tracks_000@101" and w0.segment.valid.shape == (4, 10)
    # agent 1 (track 2) appears at index 5: history frames 0..4 masked and zeroed
    assert w0.segment.valid[1].tolist() == [False] * 5 + [True] * 5 and (w0.segment.x[1, :5] == 0).all()
    assert np.allclose(w0.segment.x[0], 5.0 * np.arange(10) * 0.1)
    # futures: frames 10..39 for window 0; agent 3 (track 4) leaves after index 30
    assert np.allclose(w0.future_xy[0, :, 0], 5.0 * np.arange(10, 40) * 0.1)
    assert w1.future_valid[2].tolist() == [True] * 11 + [False] * 19
    assert np.isnan(w1.future_risk[2, 11:]).all() and (w1.future_xy[2, 11:] == 0).all()
    # labels aligned: risk code = agent * 1000 + frame index
    assert np.array_equal(w1.future_risk[0], np.arange(20, 50) + 0.0)
    assert np.array_equal(w1.future_risk[3, :3], 4000.0 + np.arange(20, 23))
    assert sorted(w1.hist_labels) == ["risk", "ttc"]
    assert np.array_equal(w1.hist_labels["risk"], np.array([0, 1000, 3000, 4000]) + 19.0)
    assert w0.segment.agent_types == ["car", "car", "bicycle", "car"] and w0.segment.polylines == []


def test_max_agents_keeps_the_nearest_to_the_centre():
    rec = make_recording()
    cfg = FeatureConfig(max_agents=3)
    ws = windows_from_recording(rec, make_labels(rec), cfg)
    assert all(w.track_ids.tolist() == [1, 2, 4] for w in ws)  # the far agent (track 5) is dropped
    x, y = rec.x[:, 9], rec.y[:, 9]
    present = rec.valid[:, 9]
    idx = np.flatnonzero(present)
    d = np.hypot(x[idx] - x[idx].mean(), y[idx] - y[idx].mean())
    brute = sorted(idx[np.argsort(d)[:3]].tolist())
    assert select_agents(x, y, present, 3).tolist() == brute == [0, 1, 3]


def test_one_agent_window_and_features_and_targets():
    rec = make_recording()
    keep = np.array([0])
    one = dataclasses.replace(
        rec,
        track_ids=rec.track_ids[keep],
        agent_type=rec.agent_type[keep],
        length=rec.length[keep],
        width=rec.width[keep],
        **{k: getattr(rec, k)[keep] for k in ("x", "y", "vx", "vy", "psi", "valid")},
    )
    labels = {k: v[keep] for k, v in make_labels(rec).items()}
    ws = windows_from_recording(one, labels, CFG)
    assert len(ws) == 3 and all(w.num_agents == 1 for w in ws)
    fb, frames = build_features([w.segment for w in ws], CFG)
    assert fb["agent_mask"].all() and not fb["map_mask"].any()
    tg = build_targets(ws, frames, CFG)
    # agent 0 drives along +x with heading 0: its future is (5 m/s * k * 0.1 s, 0) in its own frame
    assert np.allclose(tg["target_traj"][0, 0, :, 0], 0.5 * np.arange(1, 31), atol=1e-4)
    assert tg["target_valid"].all() and np.allclose(
        tg["target_risk"][0, 0], np.log1p(np.arange(10, 40)), atol=1e-5
    )


def test_bad_labels_are_rejected():
    rec = make_recording()
    with pytest.raises(ValueError, match="risk"):
        windows_from_recording(rec, {"ttc": make_labels(rec)["ttc"]}, CFG)
    with pytest.raises(ValueError, match="shape"):
        windows_from_recording(rec, {"risk": np.zeros((2, 2))}, CFG)


def assert_windows_equal(a, b):
    assert len(a) == len(b)
    for x, y in zip(a, b, strict=True):
        assert (x.recording, x.scenario, x.start_frame) == (y.recording, y.scenario, y.start_frame)
        for f in (
            "track_ids",
            "future_xy",
            "future_valid",
            "future_risk",
            "future_psi",
            "future_vx",
            "future_vy",
            "length",
            "width",
        ):
            assert np.array_equal(getattr(x, f), getattr(y, f), equal_nan=True), f
        assert x.hist_labels.keys() == y.hist_labels.keys()
        assert all(np.array_equal(x.hist_labels[k], y.hist_labels[k], equal_nan=True) for k in x.hist_labels)
        sa, sb = x.segment, y.segment
        assert (sa.id, sa.dt, sa.agent_ids, sa.agent_types) == (sb.id, sb.dt, sb.agent_ids, sb.agent_types)
        for f in ("length", "width", "x", "y", "vx", "vy", "heading", "valid"):
            assert np.array_equal(getattr(sa, f), getattr(sb, f)), f
        assert [p.type for p in sa.polylines] == [p.type for p in sb.polylines]
        assert all(
            np.array_equal(p.points, q.points) for p, q in zip(sa.polylines, sb.polylines, strict=True)
        )


def test_shard_round_trip_with_polylines(tmp_path):
    from model.features import Polyline
    from model.maps import MapData

    rec = make_recording()
    lane = MapData(
        "Toy",
        (
            Polyline("centerline", np.array([[-50.0, 0.0], [300.0, 0.0]])),
            Polyline("stop_line", np.array([[10.0, -2.0], [10.0, 2.0]])),
        ),
        1,
    )
    ws = windows_from_recording(rec, make_labels(rec), CFG, lane)
    assert all(len(w.segment.polylines) >= 2 for w in ws)
    assert_windows_equal(arrays_to_windows(windows_to_arrays(ws, CFG)), ws)
    path = write_shard(tmp_path / "toy.npz", ws, {"hello": 1}, CFG)
    assert_windows_equal(load_shard(path), ws)
    assert read_shard_meta(path) == {"hello": 1}
    with np.load(path, allow_pickle=False) as z:  # plain arrays only
        assert z["future_risk"].shape == (3, 4, CFG.future) and z["track_ids"].dtype == np.int64


def write_csv(path, rec: Recording):
    rows = ["track_id,frame_id,timestamp_ms,agent_type,x,y,vx,vy,psi_rad,length,width"]
    for i in range(rec.num_agents):
        for t in np.flatnonzero(rec.valid[i]):
            f = int(rec.frame_ids[t])
            rows.append(
                f"{rec.track_ids[i]},{f},{f * 100},{rec.agent_type[i]},{rec.x[i, t]:.3f},{rec.y[i, t]:.3f},"
                f"{rec.vx[i, t]:.3f},{rec.vy[i, t]:.3f},{rec.psi[i, t]:.3f},{rec.length[i]},{rec.width[i]}"
            )
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(rows) + "\n")


def write_labels(path, recs):
    import pandas as pd

    frames = []
    for rec in recs:
        lab = make_labels(rec)
        a, t = np.nonzero(rec.valid)
        frames.append(
            pd.DataFrame(
                {
                    "recording": rec.name,
                    "track_id": rec.track_ids[a],
                    "frame_id": rec.frame_ids[t],
                    "risk": lab["risk"][a, t],
                    "ttc": lab["ttc"][a, t],
                }
            )
        )
    pd.concat(frames).to_parquet(path)


def test_build_cache_end_to_end(tmp_path):
    pytest.importorskip("risk_labels.recordings")
    root = tmp_path / "recorded_trackfiles" / "Toy_Scenario"
    recs = [make_recording(f"Toy_Scenario/vehicle_tracks_00{i}") for i in range(2)]
    for rec in recs:
        write_csv(root / f"{rec.name.split('/')[1]}.csv", rec)
    labels = tmp_path / "labels.parquet"
    write_labels(labels, recs)
    cache = tmp_path / "cache"
    res = build_cache([root], cache, RiskLabelConfig(), CFG, workers=2, labels_parquet=labels, progress=False)
    assert [r.windows for r in res] == [3, 3] and all(r.rebuilt for r in res)
    from risk_labels.recordings import load_recording

    rec0 = load_recording(root / "vehicle_tracks_000.csv")  # the csv rounds to mm: compare with what was read
    direct = windows_from_recording(rec0, make_labels(rec0), CFG)
    loaded = load_shard(cache / "Toy_Scenario__vehicle_tracks_000.npz")
    assert_windows_equal(loaded, direct)
    # up to date -> kept; another feature config -> rebuilt
    again = build_cache([root], cache, RiskLabelConfig(), CFG, labels_parquet=labels, progress=False)
    assert not any(r.rebuilt for r in again)
    other = build_cache(
        [root], cache, RiskLabelConfig(), FeatureConfig(max_agents=3), labels_parquet=labels, progress=False
    )
    assert all(r.rebuilt for r in other)
    assert all(w.num_agents == 3 for w in iter_windows(cache))
    only = list(iter_windows(cache, recordings=["Toy_Scenario/vehicle_tracks_001"]))
    assert len(only) == 3 and {w.recording for w in only} == {"Toy_Scenario/vehicle_tracks_001"}


def test_split_by_recording_is_deterministic_and_by_file():
    names = [f"S{s}/vehicle_tracks_{i:03d}" for s in range(3) for i in range(10)]
    names += [f"S0/cases/case_{k}" for k in range(5)]  # cases of one file stay together
    train, val = split_by_recording(names, 0.2, seed=7)
    assert split_by_recording(list(reversed(names)), 0.2, seed=7) == (train, val)
    assert set(train).isdisjoint(val) and sorted(train + val) == sorted(names)
    val_files = {"/".join(n.split("/")[:2]) for n in val}
    assert all(sum(f.startswith(f"S{s}/") for f in val_files) == 2 for s in range(3))
    cases_in_val = [n for n in val if "case_" in n]
    assert len(cases_in_val) in (0, 5)
    assert split_by_recording(names, 0.2, seed=8) != (train, val)
    with pytest.raises(ValueError):
        split_by_recording(names, 1.0)


def test_real_recording_windows_with_map(gl_recording_path, data_root):
    from model.maps import find_map, load_map
    from risk_labels.recordings import load_recording

    rec = load_recording(gl_recording_path)
    short = dataclasses.replace(
        rec,
        frame_ids=rec.frame_ids[:200],
        **{k: getattr(rec, k)[:, :200] for k in ("x", "y", "vx", "vy", "psi", "valid")},
    )
    labels = {"risk": np.where(short.valid, 1.0, np.nan)}
    ws = windows_from_recording(short, labels, CFG, load_map(find_map(rec.scenario, gl_recording_path)))
    assert len(ws) == len(window_starts(200, CFG))
    for w in ws:
        present = short.valid[:, w.start_frame - short.frame_ids[0] + CFG.history - 1]
        assert w.num_agents == min(present.sum(), CFG.max_agents) and w.segment.valid[:, -1].all()
        assert 0 < len(w.segment.polylines) <= CFG.max_polylines
    fb, frames = build_features([w.segment for w in ws], CFG)
    assert all(np.isfinite(v).all() for v in fb.values() if v.dtype != bool)
    assert fb["map_mask"].any(axis=1).all()
    tg = build_targets(ws, frames, CFG)
    assert tg["target_valid"].any() and np.isfinite(tg["target_traj"]).all()


def test_labels_from_table_scatters_rows():
    from training.cache import labels_from_table

    rec = make_recording()
    table = {
        "recording": np.array([rec.name, rec.name, rec.name, "other/rec"]),
        "track_id": np.array([3, 1, 99, 1]),
        "frame_id": np.array([105, 101, 101, 101]),
        "risk": np.array([7.0, 2.0, 5.0, 9.0]),
    }
    out = labels_from_table(rec, table, ["risk", "podar"])
    assert list(out) == ["risk"] and out["risk"].shape == rec.x.shape
    assert (
        out["risk"][2, 4] == 7.0
        and out["risk"][0, 0] == 2.0
        and np.isnan(out["risk"]).sum() == out["risk"].size - 2
    )
    with pytest.raises(ValueError, match="no rows"):
        labels_from_table(dataclasses.replace(rec, name="missing/x"), table, ["risk"])


SHARD_CLASHES = [  # two files whose shards would share a name
    (("r1/DR_X/vehicle_tracks_000.csv", "r2/DR_X/vehicle_tracks_000.csv"), "DR_X__vehicle_tracks_000.npz"),
    (("r/DR_X/vehicle_tracks_000.csv", "r/DR_X/vehicle_tracks_000.csv.gz"), "DR_X__vehicle_tracks_000.npz"),
    (("r/a__b/c.csv", "r/a/b__c.csv"), "a__b__c.npz"),  # "/" becomes "__" in shard names
]


@pytest.mark.parametrize("rels, shard", SHARD_CLASHES)
def test_colliding_shard_names_are_refused_before_anything_is_built(tmp_path, rels, shard):
    from training.screen import window_shards

    files = []
    for rel in rels:
        f = tmp_path / rel
        f.parent.mkdir(parents=True, exist_ok=True)
        f.write_bytes(b"")  # never read: the names clash first
        files.append(f)
    roots = sorted({tmp_path / rel.split("/")[0] for rel in rels})
    cache = tmp_path / "cache"
    match = rf"{files[0].name}.* and .*{files[1].name} would both be cached as {shard}|" \
            rf"{files[1].name}.* and .*{files[0].name} would both be cached as {shard}"
    with pytest.raises(ValueError, match=match):
        build_cache(roots, cache, progress=False)
    with pytest.raises(ValueError, match=match):
        window_shards(roots, cache, CFG, progress=False)
    assert not cache.exists()
