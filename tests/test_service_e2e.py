"""End-to-end tests against real servers on loopback (HTTP + gRPC in one in-process server thread)."""

from __future__ import annotations

import concurrent.futures
import copy
import json

import grpc
import httpx
import numpy as np
import pytest
from service_support import build_test_model, direct_results, make_segment, server_handle

from service.client import GrpcClient, HttpClient, ScoringError
from service.schemas import EXPLANATION_FIELDS

FAST = dict(
    max_batch_segments=8,
    batch_buckets=(1, 4),
    agent_buckets=(8,),
    polyline_buckets=(16,),
)


@pytest.fixture(scope="module")
def model_path(tmp_path_factory):
    return build_test_model(tmp_path_factory.mktemp("svc") / "test-model.onnx")


@pytest.fixture(scope="module")
def server(model_path):
    knobs = dict(FAST, max_payload_bytes=200_000, max_segments_per_request=16, max_queue_delay_ms=5.0)
    with server_handle(model_path, **knobs) as handle:
        yield handle



def test_the_start_up_heap_is_out_of_the_collectors_sight_once_ready(server):
    """serve() freezes what start-up left alive (service.server.freeze_startup_heap) before it turns
    ready, so full collections no longer walk numba's, onnxruntime's and the app's objects (the
    cause of 86 ms pauses in HTTP's p99). The server runs in this process, so its freeze shows here."""
    import gc

    assert httpx.get(f"{server.http_url}/v2/health/ready", timeout=10).status_code == 200
    assert gc.get_freeze_count() > 10_000


def test_garbage_collection_pauses_are_measured_while_the_server_runs(server):
    """riskscreen_gc_pause_seconds{generation}: every collection of the process while a server
    runs (here a full one forced in this, the server's, process) is timed into the histogram."""
    import gc
    import re

    def full_collections() -> float:
        text = httpx.get(f"{server.http_url}/metrics", timeout=10).text
        found = re.search(r'^riskscreen_gc_pause_seconds_count\{generation="2"\} (\S+)$', text, re.M)
        return float(found.group(1)) if found else 0.0

    before = full_collections()
    gc.collect()
    gc.collect()
    assert full_collections() >= before + 2

@pytest.fixture(scope="module")
def http(server):
    with HttpClient(server.http_url, timeout_s=30) as c:
        yield c


@pytest.fixture(scope="module")
def grpc_client(server):
    with GrpcClient(server.grpc_target) as c:
        yield c


def _assert_same(result: dict, want: dict) -> None:
    assert result["id"] == want["id"]
    assert result["scenario_score"] == pytest.approx(want["score"], rel=1e-5, abs=1e-9)
    for name in EXPLANATION_FIELDS:  # the explanation and evidence, on both protocols
        if isinstance(want[name], str | bool):
            assert result[name] == want[name], name
        else:
            assert result[name] == pytest.approx(want[name], rel=1e-5, abs=1e-9), name
    assert [a["id"] for a in result["agents"]] == [a["id"] for a in want["agents"]]
    for a, b in zip(result["agents"], want["agents"], strict=True):
        assert a["valid"] == b["valid"]
        assert a["conflict_probability"] == pytest.approx(b["conflict_probability"], rel=1e-5, abs=1e-9)
        np.testing.assert_allclose(a["risk"], b["risk"], rtol=1e-5, atol=1e-9)
        np.testing.assert_allclose(
            [t["probability"] for t in a["trajectories"]], b["probabilities"], rtol=1e-5
        )
        np.testing.assert_allclose(
            [t["points"] for t in a["trajectories"]], b["trajectories"], rtol=1e-6, atol=1e-4
        )


SEGMENTS = [
    make_segment(f"seg-{i}", n_agents=1 + i % 5, t=10 - (i % 3), seed=i, with_map=i % 2 == 0)
    for i in range(6)
]


def test_http_results_match_the_model_called_directly(server, http, model_path):
    want = direct_results(model_path, SEGMENTS, server.core)
    got = http.score(SEGMENTS)
    assert isinstance(got, list) and len(got) == len(SEGMENTS)
    for r, w in zip(got, want, strict=True):
        _assert_same(r, w)
        assert r["model_version"] == "test-1" and r["queue_ms"] >= 0 and r["compute_ms"] > 0
    single = http.score(SEGMENTS[0])
    assert isinstance(single, dict)
    _assert_same(single, want[0])


def test_grpc_unary_and_stream_match_the_model_called_directly(server, grpc_client, model_path):
    want = direct_results(model_path, SEGMENTS, server.core)
    for r, w in zip(grpc_client.score(SEGMENTS), want, strict=True):
        _assert_same(r, w)
    streamed = list(grpc_client.stream(iter(SEGMENTS)))
    assert [r["id"] for r in streamed] == [s["id"] for s in SEGMENTS]  # arrival order
    for r, w in zip(streamed, want, strict=True):
        _assert_same(r, w)


def test_concurrent_clients_are_batched_and_each_gets_its_own_answer(server, model_path):
    segs = [make_segment(f"c{i}", n_agents=1 + i % 3, seed=100 + i) for i in range(24)]
    want = {w["id"]: w for w in direct_results(model_path, segs, server.core)}
    before = server.core.batcher.batches_run

    def one(s):
        with HttpClient(server.http_url) as c:
            return c.score(s)

    with concurrent.futures.ThreadPoolExecutor(8) as pool:
        got = list(pool.map(one, segs))
    for r in got:
        _assert_same(r, want[r["id"]])
    assert server.core.batcher.batches_run - before <= len(segs)


def test_constant_velocity_model_decodes_into_input_coordinates(http):
    """The test model keeps each agent's velocity: decoded futures must continue the track."""
    seg = make_segment("cv", n_agents=1, seed=7, with_map=False)
    a = seg["agents"][0]
    r = http.score(seg)
    best = r["agents"][0]["trajectories"]
    mode = int(np.argmax([0.0 - 0.2 * k for k in range(6)]))  # the test model's kbias makes mode 0 likeliest
    pts = np.array(best[mode]["points"])
    t = np.arange(1, 31) * 0.1
    np.testing.assert_allclose(pts[:, 0], a["x"][-1] + a["vx"][-1] * t, atol=1e-3)
    np.testing.assert_allclose(pts[:, 1], a["y"][-1] + a["vy"][-1] * t, atol=1e-3)


# --- bad input ------------------------------------------------------------------------------------


def _bad(fn):
    seg = copy.deepcopy(make_segment("bad", n_agents=3, seed=3))
    fn(seg)
    return seg


BAD_INPUTS = {
    "nan": (lambda s: s["agents"][1]["x"].__setitem__(4, float("nan")), "agents[1].x[4]", "finite"),
    "inf": (lambda s: s["agents"][0]["vx"].__setitem__(0, float("inf")), "agents[0].vx[0]", "finite"),
    "mismatched_lengths": (lambda s: s["agents"][2]["y"].pop(), "agents[2].y", "equal length"),
    "empty_agents": (lambda s: s["agents"].clear(), "agents", "at least 1"),
    "too_many_agents": (
        lambda s: s["agents"].extend(dict(s["agents"][0], id=f"x{i}") for i in range(40)),
        "agents",
        "at most 32",
    ),
    "unknown_agent_type": (
        lambda s: s["agents"][0].__setitem__("type", "hovercraft"),
        "agents[0].type",
        "unknown agent type",
    ),
    "wrong_type_length": (
        lambda s: s["agents"][0].__setitem__("length", "long"),
        "agents[0].length",
        "number",
    ),
    "wrong_type_x": (lambda s: s["agents"][0].__setitem__("x", "abc"), "agents[0].x", "list"),
    "zero_dt": (lambda s: s.__setitem__("dt", 0.0), "dt", "greater than 0"),
    "unknown_map": (lambda s: (s.pop("map"), s.__setitem__("map_id", "atlantis")), "map_id", "unknown map"),
}


@pytest.mark.parametrize("case", sorted(BAD_INPUTS))
def test_http_bad_input_gets_422_naming_the_field_and_server_keeps_serving(http, case):
    mutate, field, words = BAD_INPUTS[case]
    r = http.post_raw(json.dumps(_bad(mutate)).encode())
    assert r.status_code == 422, r.text
    body = r.json()
    assert body["code"] == "INVALID_ARGUMENT" and body["detail"][0]["field"] == field
    assert words in body["detail"][0]["msg"] and field in body["error"]
    assert http.score(SEGMENTS[1])["id"] == "seg-1"  # still serving


@pytest.mark.parametrize("case", sorted(set(BAD_INPUTS) - {"wrong_type_length", "wrong_type_x"}))
def test_grpc_bad_input_gets_invalid_argument_naming_the_field(grpc_client, case):
    mutate, field, words = BAD_INPUTS[case]
    with pytest.raises(ScoringError) as info:
        grpc_client.score([SEGMENTS[0], _bad(mutate)])
    assert info.value.code == "INVALID_ARGUMENT"
    assert f"segments[1].{field}" in info.value.message and words in info.value.message
    assert grpc_client.score([SEGMENTS[1]])[0]["id"] == "seg-1"


def test_http_malformed_bodies(http):
    assert http.post_raw(b"{not json").status_code == 422
    r = http.post_raw(b"[]")
    assert r.status_code == 422 and "at least 1" in r.text
    r = http.post_raw(json.dumps([SEGMENTS[0]] * 17).encode())
    assert r.status_code == 422 and "at most 16" in r.text
    r = http.post_raw(json.dumps(SEGMENTS[0]).encode(), headers={"x-request-timeout": "soon"})
    assert r.status_code == 422 and "x-request-timeout" in r.json()["error"]


def test_oversized_payload_is_refused_before_parsing(http, grpc_client):
    huge = make_segment("huge", n_agents=2)
    huge["map"]["polylines"] = [{"type": "other", "points": [[float(i), 0.0] for i in range(900)]}] * 20
    r = http.post_raw(json.dumps(huge).encode())
    assert r.status_code == 413 and r.json()["code"] == "PAYLOAD_TOO_LARGE"
    with pytest.raises(ScoringError) as info:
        grpc_client.score(huge)
    assert info.value.code == "RESOURCE_EXHAUSTED"  # grpc's own message size limit (max_payload_bytes)
    assert http.score(SEGMENTS[2])["id"] == "seg-2"


def test_stream_with_bad_messages_in_the_middle_answers_every_message(grpc_client, model_path, server):
    bad_nan = _bad(BAD_INPUTS["nan"][0])
    bad_nan["id"] = "bad-nan"
    bad_type = _bad(BAD_INPUTS["unknown_agent_type"][0])
    bad_type["id"] = "bad-type"
    stream = [SEGMENTS[0], SEGMENTS[1], bad_nan, SEGMENTS[2], bad_type, SEGMENTS[3]]
    results = list(grpc_client.stream(iter(stream)))
    assert [r["id"] for r in results] == [s["id"] for s in stream]
    assert (
        results[2]["error"]["code"] == "INVALID_ARGUMENT" and results[2]["error"]["field"] == "agents[1].x[4]"
    )
    assert (
        results[4]["error"]["code"] == "INVALID_ARGUMENT"
        and "unknown agent type" in results[4]["error"]["message"]
    )
    want = direct_results(model_path, [SEGMENTS[i] for i in range(4)], server.core)
    for r, w in zip([results[0], results[1], results[3], results[5]], want, strict=True):
        _assert_same(r, w)


# --- model info, health, metrics, ids -------------------------------------------------------------


def test_model_info_health_and_metrics(http, server, model_path):
    info = http.model_info()
    assert info["name"] == "test-model" and info["version"] == "test-1" and len(info["sha256"]) == 64
    assert info["provider"] == "CPUExecutionProvider"
    assert info["limits"]["max_agents"] == 32 and info["limits"]["history"] == 10
    import hashlib

    assert info["sha256"] == hashlib.sha256(model_path.read_bytes()).hexdigest()
    assert http.get("/v2/health/live").json() == {"live": True}
    assert http.get("/v2/health/ready").status_code == 200
    http.score(SEGMENTS[0])
    text = http.get("/metrics").text
    for name in (
        "riskscreen_request_duration_seconds_bucket",
        "riskscreen_queue_duration_seconds_bucket",
        "riskscreen_compute_duration_seconds_bucket",
        "riskscreen_batch_segments_bucket",
        "riskscreen_batch_agents_bucket",
        'riskscreen_requests_total{code="200",protocol="http"}',
        'riskscreen_rejected_requests_total{reason="invalid"}',
        "riskscreen_queue_depth",
        "riskscreen_ready 1.0",
    ):
        assert name in text, name
    assert http.get("/docs").status_code == 200
    schema = http.get("/openapi.json").json()
    assert "Segment" in schema["components"]["schemas"] and "/score" in schema["paths"]


def test_request_id_is_echoed_on_both_protocols(server, http):
    r = http.post_raw(json.dumps(SEGMENTS[0]).encode(), headers={"x-request-id": "req-123"})
    assert r.headers["x-request-id"] == "req-123"
    assert http.get("/v2/health/live").headers["x-request-id"]
    from service.client import pb2, pb2_grpc
    from service.convert import dict_to_segment

    with grpc.insecure_channel(server.grpc_target) as ch:
        stub = pb2_grpc.RiskScorerStub(ch)
        _, call = stub.Score.with_call(
            pb2.ScoreRequest(segments=[dict_to_segment(pb2, SEGMENTS[0])]),
            metadata=(("x-request-id", "grpc-456"),),
        )
        assert ("x-request-id", "grpc-456") in tuple(call.initial_metadata())


def test_grpc_health_and_reflection(server):
    from grpc_health.v1 import health_pb2, health_pb2_grpc
    from grpc_reflection.v1alpha import reflection_pb2, reflection_pb2_grpc

    with grpc.insecure_channel(server.grpc_target) as ch:
        h = health_pb2_grpc.HealthStub(ch)
        for name in ("", "riskscreen.v1.RiskScorer"):
            assert (
                h.Check(health_pb2.HealthCheckRequest(service=name)).status
                == health_pb2.HealthCheckResponse.SERVING
            )
        refl = reflection_pb2_grpc.ServerReflectionStub(ch)
        reply = next(
            refl.ServerReflectionInfo(iter([reflection_pb2.ServerReflectionRequest(list_services="")]))
        )
        names = {s.name for s in reply.list_services_response.service}
        assert {"riskscreen.v1.RiskScorer", "grpc.health.v1.Health"} <= names


def test_map_id_uses_maps_loaded_at_start(model_path, tmp_path):
    osm = tmp_path / "maps" / "tiny_map.osm"
    osm.parent.mkdir()
    osm.write_text(
        '<?xml version="1.0"?><osm version="0.6">'
        '<node id="1" lat="0.0" lon="0.0"/><node id="2" lat="0.0" lon="0.0005"/>'
        '<way id="10"><nd ref="1"/><nd ref="2"/>'
        '<tag k="type" v="line_thin"/><tag k="subtype" v="solid"/></way>'
        "</osm>"
    )
    with server_handle(model_path, **FAST, maps=str(osm.parent)) as handle, HttpClient(handle.http_url) as c:
        assert c.model_info()["maps"] == ["tiny_map"]
        seg = make_segment("m", n_agents=2, with_map=False, map_id="tiny_map")
        for a in seg["agents"]:
            a["x"] = [v - 1000 for v in a["x"]]
            a["y"] = [v - 2000 for v in a["y"]]
        assert c.score(seg)["id"] == "m"
        seg["map_id"] = "nowhere"
        with pytest.raises(ScoringError) as info:
            c.score(seg)
        assert info.value.http_status == 422 and "unknown map 'nowhere'" in info.value.message
        assert "tiny_map" not in info.value.message  # loaded maps are listed by /v1/model only


# --- overload and deadlines -------------------------------------------------------------------------


@pytest.fixture(scope="module")
def slow_server(model_path):
    """A tiny queue and a long batching delay: work sits in the queue for ~1.5 s."""
    knobs = dict(FAST, max_queue_segments=4, max_queue_delay_ms=1500.0, max_batch_segments=64)
    with server_handle(model_path, **knobs) as handle:
        yield handle


def test_overload_returns_503_and_resource_exhausted_quickly_and_answers_accepted_work(slow_server):
    segs = [make_segment(f"q{i}", n_agents=2, seed=i) for i in range(4)]
    with concurrent.futures.ThreadPoolExecutor(2) as pool:
        accepted = pool.submit(lambda: HttpClient(slow_server.http_url).score(segs))
        _wait_for_depth(slow_server, 4)
        # refused at once, not queued: a request that waited for the queue would be computed once
        # the batch left (200, not 503); the timeouts only bound a hang on a loaded CI machine
        with httpx.Client(base_url=slow_server.http_url, timeout=5.0) as c:
            r = c.post("/score", json=make_segment("extra"))
        assert (
            r.status_code == 503
            and int(r.headers["retry-after"]) >= 1  # the estimated wait, whole seconds
            and r.json()["code"] == "RESOURCE_EXHAUSTED"
        )
        with GrpcClient(slow_server.grpc_target) as g, pytest.raises(ScoringError) as info:
            g.score(make_segment("extra-grpc"), timeout_s=5.0)
        assert info.value.code == "RESOURCE_EXHAUSTED"
        with GrpcClient(slow_server.grpc_target) as g:
            streamed = list(g.stream(iter([make_segment("extra-stream")]), timeout_s=5.0))
        assert streamed[0]["error"]["code"] == "RESOURCE_EXHAUSTED"
        assert [r["id"] for r in accepted.result(30)] == ["q0", "q1", "q2", "q3"]
    metrics = HttpClient(slow_server.http_url).get("/metrics").text
    assert 'riskscreen_rejected_segments_total{reason="queue_full"} 3.0' in metrics


def test_deadline_passed_in_queue_gives_504_and_deadline_exceeded_without_computing(slow_server):
    from service.batcher import WaitEstimate

    # forget the measured throughput, so admission lets the late requests in (as right after start)
    slow_server.call(setattr, slow_server.core.batcher, "wait_estimate", WaitEstimate())
    before = slow_server.core.batcher.segments_computed
    with httpx.Client(base_url=slow_server.http_url, timeout=10.0) as c:
        r = c.post("/score", json=make_segment("late"), headers={"x-request-timeout": "0.2"})
    assert r.status_code == 504 and r.json()["code"] == "DEADLINE_EXCEEDED"
    with GrpcClient(slow_server.grpc_target) as g, pytest.raises(ScoringError) as info:
        g.score(make_segment("late-grpc"), timeout_s=0.3)
    assert info.value.code == "DEADLINE_EXCEEDED"
    _wait_for_depth(slow_server, 0)
    ok = HttpClient(slow_server.http_url).score(make_segment("after"))  # this one is computed
    assert ok["id"] == "after"
    assert slow_server.core.batcher.segments_computed - before == 1  # the two late ones never were


def _wait_for_depth(handle, depth, timeout_s=20.0):
    import time

    end = time.monotonic() + timeout_s
    while handle.core.batcher.depth != depth:
        assert time.monotonic() < end, f"queue depth {handle.core.batcher.depth} never reached {depth}"
        time.sleep(0.01)


# --- schemathesis ----------------------------------------------------------------------------------


def test_schemathesis_finds_no_server_error(server, http):
    """Property-based requests from the OpenAPI schema (positive and negative): never a 5xx."""
    import schemathesis
    from hypothesis import HealthCheck, given, settings
    from hypothesis.errors import Unsatisfiable

    schema = schemathesis.openapi.from_dict(http.get("/openapi.json").json())
    failures, calls = [], {}
    for result in schema.get_all_operations():
        op = result.ok()
        for mode in (schemathesis.GenerationMode.POSITIVE, schemathesis.GenerationMode.NEGATIVE):
            examples = 40 if op.path == "/score" else 5

            @settings(
                max_examples=examples, deadline=None, database=None, suppress_health_check=list(HealthCheck)
            )
            @given(case=op.as_strategy(generation_mode=mode))
            def check(case):
                response = case.call(base_url=server.http_url, timeout=10)
                calls[case.path] = calls.get(case.path, 0) + 1
                if response.status_code >= 500:
                    failures.append((case.method, case.path, response.status_code, response.text[:300]))

            try:
                check()
            except Unsatisfiable:  # a GET without parameters has no negative variant
                assert mode == schemathesis.GenerationMode.NEGATIVE and op.path != "/score"
    assert not failures, failures[:3]
    assert calls["/score"] >= 40  # the fuzzing really reached the scoring endpoint
    assert http.score(SEGMENTS[0])["id"] == "seg-0"
