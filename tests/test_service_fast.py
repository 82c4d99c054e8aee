"""The fast validation path (service/validate.py) gives bit-identical segments and the same errors
as the reference path (pydantic, then validate_segment), for JSON dicts and protobuf messages."""

from __future__ import annotations

import copy
import json
import math
from pathlib import Path

import numpy as np
import pytest
from service_support import build_test_model, make_segment

import model.features as features
from model.features import Polyline, Segment, ValidatedSegment, build_features
from service.client import pb2
from service.config import load_service_config
from service.convert import dict_to_segment, segment_to_dict
from service.core import InputError, MapIndex, ScoringCore
from service.http_app import _load_json
from service.metrics import Metrics
from service.runtime import ModelRuntime

RECORDING = (
    Path(__file__).resolve().parents[2] / "shared" / "data" / "interaction" / "recorded_trackfiles"
    / "DR_USA_Intersection_GL" / "vehicle_tracks_000.csv.gz"
)
MAP = [
    Polyline("centerline", np.array([[960.0, 2000.0], [1040.0, 2000.0]])),
    Polyline("lane_solid", np.array([[1000.0, 1960.0], [1000.0, 2040.0], [1010.0, 2050.0]])),
    Polyline("other", np.array([[5000.0, 5000.0], [5001.0, 5000.0]])),  # far away: cropped out
]


@pytest.fixture(scope="module")
def core(tmp_path_factory):
    return fast_test_core(tmp_path_factory)


def fast_test_core(tmp_path_factory):
    """A ScoringCore over a tiny test model, at most 4 segments per request, one map "town"."""
    path = build_test_model(tmp_path_factory.mktemp("fast") / "m.onnx")
    cfg = load_service_config(overrides={"model": str(path), "max_segments_per_request": 4}, environ={})
    runtime = ModelRuntime(path, providers=("CPUExecutionProvider",))
    return ScoringCore(cfg, runtime, Metrics(), {"town": MapIndex(MAP)})


def _wire(d):
    """As the server receives it: through JSON."""
    return _load_json(json.dumps(d).encode())


def _reference(core, d, prefix=""):
    return core.to_segment(core.parse(d)[0], prefix)[0]


def _assert_identical(a: Segment, b: Segment) -> None:
    assert isinstance(a, ValidatedSegment) and isinstance(b, ValidatedSegment)
    assert (a.id, a.dt, a.agent_ids, a.agent_types) == (b.id, b.dt, b.agent_ids, b.agent_types)
    for name in ("length", "width", "x", "y", "vx", "vy", "heading", "valid"):
        x, y = getattr(a, name), getattr(b, name)
        assert x.dtype == y.dtype and x.shape == y.shape and np.array_equal(x, y), name
    assert [p.type for p in a.polylines] == [p.type for p in b.polylines]
    for p, q in zip(a.polylines, b.polylines, strict=True):
        assert p.points.dtype == q.points.dtype and np.array_equal(p.points, q.points)


def _valid_cases():
    cases = [make_segment(f"v{i}", n_agents=1 + i % 4, t=10 - (i % 4), seed=i, with_map=i % 2 == 0)
             for i in range(8)]
    flagged = make_segment("flags", n_agents=3, seed=9)
    flagged["agents"][0]["valid"] = [False, False] + [True] * 8
    flagged["agents"][1]["valid"] = [True] * 9 + [False]  # not observed at the last frame
    flagged["agents"][1]["x"][9] = 0.0
    cases.append(flagged)
    ints = make_segment("ints", n_agents=2, seed=4)
    ints["agents"][0]["heading"] = [0] * 10
    ints["agents"][1]["length"] = 5
    ints["dt"] = 0.1
    cases.append(ints)
    alias = make_segment("alias", n_agents=2, seed=5)
    alias["agents"][0]["type"] = "pedestrian/bicycle"
    cases.append(alias)
    on_map = make_segment("on-map", n_agents=3, seed=6, with_map=False, map_id="town")
    cases.append(on_map)
    no_dt = make_segment("no-dt", n_agents=2, seed=7)
    del no_dt["dt"]
    cases.append(no_dt)
    if RECORDING.is_file():
        from service_support import real_segments

        cases.extend(real_segments(RECORDING, 6))
    return [_wire(c) for c in cases]


VALID = _valid_cases()


@pytest.mark.parametrize("i", range(len(VALID)))
def test_fast_json_path_equals_reference_bit_for_bit(core, i):
    d = VALID[i]
    fast = core.validator.from_json(d)
    assert fast is not None, "valid input must not need the reference path"
    _assert_identical(fast, _reference(core, d))
    batch_fast, _ = build_features([fast], core.runtime.feature_config)
    batch_ref, _ = build_features([_reference(core, d)], core.runtime.feature_config)
    for name in batch_fast:
        assert np.array_equal(batch_fast[name], batch_ref[name]), name


@pytest.mark.parametrize("i", range(len(VALID)))
def test_fast_proto_path_equals_reference_bit_for_bit(core, i):
    m = dict_to_segment(pb2, VALID[i])
    fast = core.validator.from_proto(m)
    assert fast is not None
    _assert_identical(fast, _reference(core, segment_to_dict(m)))


def test_whole_request_goes_fast_and_scores_like_the_reference(core):
    before = core.validator.deferred
    prepared = core.prepare_request(VALID[:3])
    assert core.validator.deferred == before
    assert [p[1] for p in prepared] == [len(v["agents"]) for v in VALID[:3]]
    ref = [_reference(core, d) for d in VALID[:3]]
    got = core.runtime.score([p[0] for p in prepared], core.top_k)
    want = core.runtime.score(ref, core.top_k)
    for g, w in zip(got, want, strict=True):
        assert g["score"] == w["score"]
        for a, b in zip(g["agents"], w["agents"], strict=True):
            assert np.array_equal(a["risk"], b["risk"])
            assert np.array_equal(a["trajectories"], b["trajectories"])


def _bad(fn):
    seg = copy.deepcopy(make_segment("bad", n_agents=3, seed=3))
    fn(seg)
    return seg


BAD = {
    "nan": (lambda s: s["agents"][1]["x"].__setitem__(4, float("nan")), "agents[1].x[4]"),
    "inf_vx": (lambda s: s["agents"][0]["vx"].__setitem__(7, float("inf")), "agents[0].vx[7]"),
    "fast_vy": (lambda s: s["agents"][2]["vy"].__setitem__(3, 500.0), "agents[2].vy[3]"),
    "far_x": (lambda s: s["agents"][2]["x"].__setitem__(0, 2e6), "agents[2].x[0]"),
    "heading": (lambda s: s["agents"][1]["heading"].__setitem__(9, -2e3), "agents[1].heading[9]"),
    "bool_in_x": (lambda s: s["agents"][0]["x"].__setitem__(1, True), "agents[0].x[1]"),
    "string_in_y": (lambda s: s["agents"][0]["y"].__setitem__(1, "1.5"), "agents[0].y[1]"),
    "short_y": (lambda s: s["agents"][2]["y"].pop(), "agents[2].y"),
    "frames_differ": (lambda s: [s["agents"][1][k].pop() for k in ("x", "y", "vx", "vy", "heading")],
                      "agents"),
    "too_long": (
        lambda s: [a[k].extend([0.0]) for a in s["agents"] for k in ("x", "y", "vx", "vy", "heading")],
        "agents[0].x",
    ),
    "no_agents": (lambda s: s["agents"].clear(), "agents"),
    "type": (lambda s: s["agents"][0].__setitem__("type", "hovercraft"), "agents[0].type"),
    "length_str": (lambda s: s["agents"][0].__setitem__("length", "long"), "agents[0].length"),
    "width_neg": (lambda s: s["agents"][1].__setitem__("width", -1.0), "agents[1].width"),
    "x_str": (lambda s: s["agents"][0].__setitem__("x", "abc"), "agents[0].x"),
    "missing_vx": (lambda s: s["agents"][1].pop("vx"), "agents[1].vx"),
    "extra_agent_key": (lambda s: s["agents"][1].__setitem__("colour", "red"), "agents[1].colour"),
    "extra_key": (lambda s: s.__setitem__("colour", "red"), "colour"),
    "dt_zero": (lambda s: s.__setitem__("dt", 0.0), "dt"),
    "dt_wrong": (lambda s: s.__setitem__("dt", 0.2), "dt"),
    "dt_none": (lambda s: s.__setitem__("dt", None), "dt"),
    "dup_id": (lambda s: s["agents"][1].__setitem__("id", "agent-0"), "agents"),
    "empty_id": (lambda s: s.__setitem__("id", ""), "id"),
    "no_observed": (lambda s: s["agents"][2].__setitem__("valid", [False] * 10), "agents[2]"),
    "valid_int": (lambda s: s["agents"][2].__setitem__("valid", [1] * 10), "agents[2].valid[0]"),
    "poly_type": (lambda s: s["map"]["polylines"][1].__setitem__("type", "river"), "map.polylines[1].type"),
    "poly_nan": (lambda s: s["map"]["polylines"][0]["points"][1].__setitem__(0, float("nan")),
                 "map.polylines[0].points[1][0]"),
    "poly_short": (lambda s: s["map"]["polylines"][0]["points"].pop(), "map.polylines[0].points"),
    "poly_3d": (lambda s: s["map"]["polylines"][0]["points"][0].append(1.0), "map.polylines[0].points[0]"),
    "both_maps": (lambda s: s.__setitem__("map_id", "town"), "body"),
    "unknown_map": (lambda s: (s.pop("map"), s.__setitem__("map_id", "atlantis")), "map_id"),
}


def _errors(fn):
    with pytest.raises(InputError) as info:
        fn()
    return info.value.errors


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_json_gets_the_reference_error_naming_field_and_index(core, case):
    mutate, field = BAD[case]
    d = _wire(_bad(mutate))
    assert core.validator.from_json(d) is None
    got = _errors(lambda: core.prepare(d))
    want = _errors(lambda: _reference(core, d))
    assert got == want
    assert got[0]["field"] == field or (field == "body" and "map_id" in got[0]["msg"])


@pytest.mark.parametrize("case", sorted(set(BAD) - {"bool_in_x", "string_in_y", "length_str", "x_str",
                                                   "missing_vx", "extra_agent_key", "extra_key", "dt_none",
                                                   "valid_int", "poly_3d", "short_y", "frames_differ",
                                                   "both_maps"}))  # not expressible in protobuf
def test_bad_proto_gets_the_reference_error_with_the_request_index(core, case):
    mutate, field = BAD[case]
    m = dict_to_segment(pb2, _bad(mutate))
    assert core.validator.from_proto(m) is None
    got = _errors(lambda: core.prepare_message(m, 2))
    want = _errors(lambda: _reference(core, segment_to_dict(m, "segments[2]."), "segments[2]."))
    assert [e["msg"] for e in got] == [e["msg"] for e in want]
    if field != "body":
        assert got[0]["field"] == f"segments[2].{field}"


def test_one_bad_segment_in_a_list_gets_the_full_reference_error_list(core):
    bad1 = _wire(_bad(BAD["nan"][0]))
    bad2 = _wire(_bad(BAD["type"][0]))
    got = _errors(lambda: core.prepare_request([VALID[0], bad1, bad2]))
    assert [e["field"] for e in got] == ["[1].agents[1].x[4]", "[2].agents[0].type"]
    assert "at most 4" in _errors(lambda: core.prepare_request(VALID[:1] * 5))[0]["msg"]


def test_build_features_does_not_validate_a_validated_segment_again(core, monkeypatch):
    calls = []
    real = features.validate_segment

    def counting(seg, cfg):
        calls.append(seg.id)
        return real(seg, cfg)

    monkeypatch.setattr(features, "validate_segment", counting)
    fast = core.validator.from_json(VALID[0])
    build_features([fast], core.runtime.feature_config)
    assert calls == []
    plain = Segment(**{f: getattr(fast, f) for f in Segment.__dataclass_fields__})
    build_features([plain], core.runtime.feature_config)
    assert calls == [fast.id]


def test_a_map_that_fails_the_segment_rules_takes_the_reference_path(core):
    odd = MapIndex([*MAP, Polyline("centerline", np.array([[1000.0, 2000.0]]))])  # one point
    assert not odd.types_ok
    far = MapIndex([*MAP, Polyline("centerline", np.array([[0.0, 0.0], [5e6, 0.0]]))])
    assert far.max_abs > core.limits.max_coordinate_m
    assert MapIndex(MAP).types_ok and MapIndex(MAP).max_abs <= core.limits.max_coordinate_m


def test_a_maps_polylines_near_a_point_are_those_whose_box_comes_within_the_radius():
    """MapIndex.near gathers the crop out of the map's one points array: the same polylines, in
    map order, as a loop over their bounding boxes finds; a map failing the rules lists them."""
    rng = np.random.default_rng(12)
    walks = [np.cumsum(rng.normal(0, 8, (int(k), 2)), axis=0) for k in rng.integers(2, 12, 40)]
    lines = [Polyline("centerline", rng.uniform(-200, 200, 2) + w) for w in walks]
    index = MapIndex(lines)
    for center in rng.uniform(-150, 150, (6, 2)):
        for radius in (0.0, 30.0, 90.0, 1e4):
            boxed = [np.clip(center, pl.points.min(axis=0), pl.points.max(axis=0)) for pl in lines]
            want = [pl for pl, b in zip(lines, boxed, strict=True) if math.dist(center, b) <= radius]
            got = index.near(center, radius)
            assert [pl.type for pl in got] == [pl.type for pl in want]
            assert all(np.array_equal(a.points, b.points) for a, b in zip(got, want, strict=True))
    odd = MapIndex([*lines, Polyline("centerline", np.array([[0.0, 0.0]]))])
    assert odd.packed is None and len(odd.near(np.zeros(2), 1e4)) == len(lines) + 1


MAPS = RECORDING.parents[2] / "maps"


@pytest.mark.skipif(not MAPS.is_dir() or not RECORDING.is_file(), reason="needs ../shared/data (INTERACTION)")
def test_real_map_id_segments_go_fast_and_equal_the_reference(core):
    from service_support import real_segments

    from service.core import load_maps

    maps = load_maps(str(MAPS))
    real = ScoringCore(core.cfg, core.runtime, Metrics(), maps)
    name = RECORDING.parent.name
    assert maps[name].types_ok
    for d in real_segments(RECORDING, 4):
        d.pop("map", None)
        d["map_id"] = name
        d = _wire(d)
        fast = real.validator.from_json(d)
        assert fast is not None and fast.polylines
        _assert_identical(fast, _reference(real, d))


# --- Segment bytes read without message objects (service/wire_read.py) ---


def test_wire_reader_field_numbers_are_the_protos():
    from service import wire_read as W

    def numbers(message, *names):
        return tuple(message.DESCRIPTOR.fields_by_name[n].number for n in names)

    assert numbers(pb2.Segment, "id", "dt", "agents", "map", "map_id") == (
        W.SEG_ID, W.SEG_DT, W.SEG_AGENTS, W.SEG_MAP, W.SEG_MAP_ID)
    assert numbers(pb2.Agent, "id", "type", "length", "width", "x", "y", "vx", "vy", "heading", "valid") == (
        W.AGENT_ID, W.AGENT_TYPE, W.AGENT_LENGTH, W.AGENT_WIDTH, *W.AGENT_ARRAYS, W.AGENT_VALID)
    assert numbers(pb2.Polyline, "type", "x", "y") == (W.POLY_TYPE, W.POLY_X, W.POLY_Y)
    assert numbers(pb2.MapData, "polylines") == (W.MAP_POLYLINES,)
    assert numbers(pb2.ScoreRequest, "segments") == (W.REQUEST_SEGMENTS,)
    W.warm_up()  # reads a whole plain segment (it raises if the reader refused one)


@pytest.mark.parametrize("i", range(len(VALID)))
def test_segment_bytes_read_directly_equal_the_message_path(core, i):
    """Valid segments (flags, no dt, map_id, int values, real ones): read from the bytes, the
    segment equals the one validated from the parsed message, bit for bit; also when the bytes
    sit inside a larger buffer (a ScoreRequest's)."""
    raw = dict_to_segment(pb2, VALID[i]).SerializeToString()
    want = core.validator.from_proto(pb2.Segment.FromString(raw))
    got = core.validator.from_wire(raw)
    assert got is not None and want is not None
    _assert_identical(got, want)
    assert got.num_agents == want.num_agents
    request = pb2.ScoreRequest(segments=[dict_to_segment(pb2, VALID[0]), pb2.Segment.FromString(raw)])
    from service import wire_read

    spans = wire_read.split_request(request.SerializeToString(), 4)
    assert len(spans) == 2
    _assert_identical(core.validator.from_wire(request.SerializeToString(), *spans[1]), want)


def _edited(raw: bytes, fn) -> bytes:
    m = pb2.Segment.FromString(raw)
    fn(m)
    return m.SerializeToString()


def _key(number: int, wire: int) -> bytes:
    return bytes([number << 3 | wire])


def test_segment_bytes_not_in_plain_form_or_not_valid_go_through_protobuf(core):
    """Whatever the reader does not take with certainty returns None (the caller then parses the
    message, whose path answers or names the error): wire forms protobuf accepts but serializers
    do not write, broken bytes, and invalid values."""
    raw = dict_to_segment(pb2, VALID[0]).SerializeToString()
    assert core.validator.from_wire(raw) is not None
    agent = pb2.Agent(id="z", type="car", length=4.0, width=2.0, x=[1.0] * 10, y=[1.0] * 10, vx=[0.0] * 10,
                      vy=[0.0] * 10, heading=[0.0] * 10).SerializeToString()
    unpacked_x = agent.replace(_key(5, 2) + bytes([80]) + b"\x00\x00\x00\x00\x00\x00\xf0\x3f" * 10,
                               b"".join(_key(5, 1) + b"\x00\x00\x00\x00\x00\x00\xf0\x3f" for _ in range(10)))
    assert pb2.Agent.FromString(unpacked_x) == pb2.Agent.FromString(agent)  # the same message to protobuf
    from service.wire import _varint

    with_agent = _key(3, 2) + _varint(len(unpacked_x)) + unpacked_x
    truncated = raw[:-3]
    cases = {
        "repeated doubles unpacked": raw + with_agent,
        "an unknown field": raw + _key(15, 0) + b"\x01",
        "the id twice (last wins)": raw + _key(1, 2) + b"\x01q",
        "map and map_id both": _edited(raw, lambda m: None) + _key(5, 2) + b"\x04town",
        "truncated bytes": truncated,
        "not UTF-8": raw.replace(b"\x0a\x02v0", b"\x0a\x02\xff\xfe", 1),
        "a valid flag varint of 2": _edited(raw, lambda m: m.agents[0].valid.extend([True] * 10)).replace(
            b"\x52\x0a\x01", b"\x52\x0a\x02", 1),
        "history lengths differ": _edited(raw, lambda m: m.agents[0].x.append(1.0)),
        "a NaN position": _edited(raw, lambda m: m.agents[0].x.__setitem__(3, float("nan"))),
        "no agents": _edited(raw, lambda m: m.ClearField("agents")),
        "an unknown map_id": _edited(raw, lambda m: setattr(m, "map_id", "nowhere")),
    }
    assert raw.startswith(b"\x0a\x02v0")
    for name, bad in cases.items():
        assert core.validator.from_wire(bad) is None, name
    from service import wire_read

    assert wire_read.split_request(b"\x0a\x05abc", 4) is None  # a length past the end
    assert wire_read.split_request(b"\x12\x00", 4) is None  # not field 1
    five = pb2.ScoreRequest(segments=[pb2.Segment()] * 5).SerializeToString()
    assert wire_read.split_request(five, 4) is None  # more than the server takes
