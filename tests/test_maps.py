"""Lanelet2 map parsing: projection (tracks fall on lanes), bound alignment, types, lookup, cropping."""

from __future__ import annotations

import numpy as np
import pytest

from model.features import POLYLINE_TYPES
from model.maps import MapParseError, align_bounds, crop_polylines, find_map, load_map, project_latlon


@pytest.fixture(scope="module")
def gl_map(data_root):
    return load_map(data_root / "maps" / "DR_USA_Intersection_GL.osm")


@pytest.fixture(scope="module")
def gl_tracks(gl_recording_path):
    import pandas as pd

    df = pd.read_csv(gl_recording_path)
    return df.sample(1500, random_state=0)


def centerline_segments(m):
    rows = []
    for p in m.polylines:
        if p.type == "centerline":
            d = np.diff(p.points, axis=0)
            rows.append(np.c_[p.points[:-1], p.points[1:], np.arctan2(d[:, 1], d[:, 0])])
    return np.concatenate(rows)


def distance_to_segments(xy, seg):
    a, b = seg[:, 0:2], seg[:, 2:4]
    ab = b - a
    t = np.clip(((xy[:, None] - a) * ab).sum(-1) / np.maximum((ab * ab).sum(-1), 1e-12), 0, 1)
    proj = a + t[..., None] * ab
    return np.hypot(*(xy[:, None] - proj).transpose(2, 0, 1))


def test_gl_map_parses(gl_map):
    assert gl_map.num_lanelets > 50 and len(gl_map.polylines) > gl_map.num_lanelets
    types = set(gl_map.types())
    assert types <= set(POLYLINE_TYPES) and {"centerline", "virtual", "lane_solid", "stop_line"} <= types
    for p in gl_map.polylines:
        assert (
            p.points.dtype == np.float64
            and p.points.ndim == 2
            and p.points.shape[1] == 2
            and len(p.points) >= 2
        )


def test_load_map_is_cached(data_root):
    path = data_root / "maps" / "DR_USA_Roundabout_FT.osm"
    assert load_map(path) is load_map(str(path))


def test_recorded_tracks_lie_on_lane_centerlines(gl_map, gl_tracks):
    """Proves the projection: with any other zone/origin the tracks would be metres to km off."""
    seg = centerline_segments(gl_map)
    d = distance_to_segments(gl_tracks[["x", "y"]].to_numpy(), seg)
    nearest = d.min(axis=1)
    assert np.median(nearest) < 1.0
    assert np.mean(nearest < 3.0) > 0.9
    # centerlines point along the driving direction: moving agents agree with the nearest lane
    moving = np.hypot(gl_tracks.vx, gl_tracks.vy).to_numpy() > 2.0
    dh = gl_tracks.psi_rad.to_numpy() - seg[d.argmin(axis=1), 4]
    agree = np.cos(dh)[moving] > np.cos(0.5)
    assert agree.mean() > 0.8 and np.mean(np.cos(dh)[moving] < -0.5) < 0.02


def test_projection_origin():
    assert np.allclose(project_latlon(np.array([0.0]), np.array([0.0])), 0.0)
    xy = project_latlon(np.array([0.009]), np.array([0.009]))[0]
    assert 990 < xy[0] < 1010 and 990 < xy[1] < 1010  # ~111 m per millidegree near (0, 0)


def test_align_bounds_fixes_inverted_ways():
    left = np.array([[0.0, 2.0], [10.0, 2.0]])
    right = np.array([[10.0, -2.0], [0.0, -2.0]])  # drawn the other way round
    l2, r2 = align_bounds(left, right)
    assert np.allclose(l2, left) and np.allclose(r2, right[::-1])
    # both drawn towards -x, where y=2 would be the RIGHT side: Lanelet2's left bound is on the left of
    # travel, so the lanelet really runs towards +x and both are reversed
    l3, r3 = align_bounds(left[::-1], right)
    assert np.allclose(l3, left) and np.allclose(r3, right[::-1])


def test_synthetic_osm(tmp_path):
    def node(i, lat, lon):
        return f'<node id="{i}" lat="{lat}" lon="{lon}" />'

    d = 1e-5  # ~1.1 m
    nodes = [node(1, 2 * d, 0), node(2, 2 * d, 10 * d), node(3, -2 * d, 10 * d), node(4, -2 * d, 0)]
    text = (
        '<?xml version="1.0"?><osm>'
        + "".join(nodes)
        + '<way id="10"><nd ref="1"/><nd ref="2"/><tag k="type" v="line_thin"/>'
        + '<tag k="subtype" v="dashed"/></way>'
        + '<way id="11"><nd ref="3"/><nd ref="4"/><tag k="type" v="curbstone"/></way>'
        + '<way id="12"><nd ref="1"/><nd ref="4"/><tag k="type" v="traffic_sign"/></way>'
        + '<relation id="20"><member type="way" ref="10" role="left"/>'
        + '<member type="way" ref="11" role="right"/>'
        + '<tag k="type" v="lanelet"/></relation></osm>'
    )
    path = tmp_path / "Toy.osm"
    path.write_text(text)
    m = load_map(path)
    assert m.name == "Toy" and m.num_lanelets == 1
    assert sorted(m.types()) == ["centerline", "lane_dashed", "road_border"]  # traffic sign skipped
    cl = next(p.points for p in m.polylines if p.type == "centerline")
    assert np.allclose(cl[:, 1], 0.0, atol=1e-3) and cl[-1, 0] > cl[0, 0]  # left bound north: travel east
    node = "<node id='1' lat='0' lon='0'/>"
    for k, (body, reason) in enumerate((
        ("<way id='1'><nd ref='99'/></way>", "missing node 99"),
        ("<way id='x'><nd ref='1'/></way>", "way x lacks a valid id"),
        (node + "<way id='2'><nd ref='1'/><tag v='a'/></way>", "way 2"),
        ("<relation id='5'><member type='way' ref='?' role='left'/><tag k='type' v='lanelet'/></relation>",
         "relation 5 lacks a valid"),
    )):
        broken = tmp_path / f"Broken{k}.osm"
        broken.write_text(f"<osm>{body}</osm>")
        with pytest.raises(MapParseError, match=reason):
            load_map(broken)
    bad = tmp_path / "Bad.osm"
    bad.write_text("<osm><way id='1'><nd ref='99'/></way>")
    with pytest.raises(MapParseError, match="Bad.osm"):
        load_map(bad)
    with pytest.raises(MapParseError, match="does not exist"):
        load_map(tmp_path / "missing.osm")


def test_find_map(data_root, gl_recording_path, tmp_path):
    assert (
        find_map("DR_USA_Intersection_GL", recording_path=gl_recording_path)
        == (data_root / "maps" / "DR_USA_Intersection_GL.osm").resolve()
    )
    case_file = data_root / "cases" / "DR_USA_Intersection_GL_train.csv.gz"
    assert find_map("DR_USA_Intersection_GL", recording_path=case_file) is not None
    assert find_map("DR_USA_Intersection_GL", maps_dir=data_root / "maps") is not None
    assert find_map("Nowhere", recording_path=gl_recording_path) is None
    assert find_map("DR_USA_Intersection_GL", recording_path=tmp_path / "x.csv") is None
    assert find_map("DR_USA_Intersection_GL") is None


def test_crop_polylines(gl_map, gl_tracks):
    c = gl_tracks[["x", "y"]].to_numpy()[0]
    out = crop_polylines(gl_map, c, 25.0)
    assert len(out) > 0
    for p in out:
        assert np.all(np.hypot(*(p.points - c).T) <= 25.0 + 1e-6)
    assert crop_polylines(None, c, 25.0) == []
