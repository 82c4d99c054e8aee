"""Service hardening (issue 9): hostile or odd input, disconnects, overload, shutdown, leaks.

Every test talks to a real server on loopback (in-process `ServerHandle` or a subprocess)."""

from __future__ import annotations

import concurrent.futures
import json
import socket
import time

import httpx
import pytest
from service_support import OpenStream, build_test_model, make_segment, server_handle

from service.client import HttpClient

FAST = dict(max_batch_segments=8, batch_buckets=(1, 4), agent_buckets=(8,), polyline_buckets=(16,))


@pytest.fixture(scope="module")
def model_path(tmp_path_factory):
    return build_test_model(tmp_path_factory.mktemp("hard") / "test-model.onnx")


@pytest.fixture(scope="module")
def server(model_path):
    with server_handle(model_path, **FAST, max_payload_bytes=400_000) as handle:
        yield handle


@pytest.fixture(scope="module")
def slow_server(model_path):
    """Work sits in the queue ~1.5 s (the batching delay) before it is computed."""
    with server_handle(model_path, **FAST, max_queue_delay_ms=1500.0) as handle:
        yield handle


def _metric(handle, name: str) -> float:
    """The value of one sample line of /metrics, 0.0 when absent."""
    text = httpx.get(handle.http_url + "/metrics").text
    for line in text.splitlines():
        if line.startswith(name + " "):
            return float(line.rsplit(" ", 1)[1])
    return 0.0


def _wait_for(pred, timeout_s=20.0, what="condition"):
    end = time.monotonic() + timeout_s
    while not pred():
        assert time.monotonic() < end, f"{what} never happened"
        time.sleep(0.01)


# --- item 1: deeply nested JSON -----------------------------------------------------------------


@pytest.mark.parametrize("depth", [65, 1_025, 100_000])
def test_deeply_nested_json_is_a_counted_422_and_keeps_the_connection(server, depth):
    before = _metric(server, 'riskscreen_requests_total{code="422",protocol="http"}')
    with httpx.Client(base_url=server.http_url, timeout=10) as c:
        body = b"[" * depth + b"]" * depth
        r = c.post("/score", content=body, headers={"content-type": "application/json"})
        assert r.status_code == 422 and r.headers["x-request-id"]
        body = r.json()
        assert body["code"] == "INVALID_ARGUMENT" and body["detail"][0]["type"] == "json_too_deep"
        assert "nested" in body["error"] and body["request_id"] == r.headers["x-request-id"]
        assert r.headers.get("connection") != "close"
        assert c.post("/score", json=make_segment("after-deep")).status_code == 200  # same connection
    assert _metric(server, 'riskscreen_requests_total{code="422",protocol="http"}') == before + 1


def _depth_by_loop(text: bytes) -> int:
    """Oracle: the deepest bracket nesting, one byte at a time (strings already emptied)."""
    depth = deepest = 0
    for ch in text:
        if ch in b"[{":
            depth += 1
            deepest = max(deepest, depth)
        elif ch in b"]}":
            depth -= 1
    return deepest


def test_nesting_depth_equals_a_byte_loop_on_random_and_real_bodies(gl_recording_path):
    import numpy as np
    from service_support import real_segments

    from service.http_app import _outside_strings, json_nesting_depth

    rng = np.random.default_rng(7)
    alphabet = np.frombuffer(b'[]{}:,"1 a', np.uint8)
    for size in [1, 2, 5, 40, 300, 5_000]:
        for _ in range(20):
            text = alphabet[rng.integers(0, alphabet.size, size)].tobytes().replace(b'"', b"")
            assert json_nesting_depth(text) == _depth_by_loop(text), text[:80]
    deep = b"[" * 70 + b"{}" + b"]" * 70
    assert json_nesting_depth(deep) == _depth_by_loop(deep) == 71
    for seg in real_segments(gl_recording_path, 3):
        stripped = _outside_strings(json.dumps(seg).encode())
        assert json_nesting_depth(stripped) == _depth_by_loop(stripped) > 3


def _string_left_open(text: bytes) -> bool:
    """A byte loop: does `text` end inside a JSON string (escapes skipped)?"""
    inside, i = False, 0
    while i < len(text):
        if inside and text[i] == ord("\\"):
            i += 2
            continue
        if text[i] == ord('"'):
            inside = not inside
        i += 1
    return inside or (i > len(text))


def test_compiled_json_scan_equals_the_regex_form_on_random_and_real_bodies(gl_recording_path):
    """service.json_scan: same depth and colons outside strings as emptying the strings with the
    regular expression and counting; None exactly when a string is left open."""
    import numpy as np
    from service_support import real_segments

    from service.http_app import _outside_strings, json_nesting_depth
    from service.json_scan import json_shape

    def regex_form(text: bytes) -> tuple[int, int]:
        stripped = _outside_strings(text)
        return json_nesting_depth(stripped), stripped.count(b":")

    rng = np.random.default_rng(11)
    alphabet = np.frombuffer(b'[]{}:,"\\1 a\xc3\xa9', np.uint8)
    opened = closed = 0
    for size in [0, 1, 2, 3, 7, 40, 300, 3_000]:
        for _ in range(60):
            text = alphabet[rng.integers(0, alphabet.size, size)].tobytes()
            shape = json_shape(text)
            if _string_left_open(text):
                assert shape is None, text[:80]
                opened += 1
            else:
                assert shape == regex_form(text), text[:80]
                closed += 1
    assert opened > 50 and closed > 50  # both branches met
    for text in [b"", b'"', b'"\\', b'""', b'"\\""', b'{"a:b": "[{"}', b"]]]][[", b"[" * 70 + b"]" * 70]:
        shape = json_shape(text)
        assert shape is None if _string_left_open(text) else shape == regex_form(text), text
    for seg in real_segments(gl_recording_path, 3):
        text = json.dumps(seg).encode()
        assert json_shape(text) == regex_form(text) and json_shape(text)[0] > 3


def test_brackets_inside_strings_do_not_count_as_nesting(server):
    seg = make_segment("[[[[" * 20 + '\\"{{{{' * 20)
    r = httpx.post(server.http_url + "/score", json=seg, timeout=10)
    assert r.status_code == 200 and r.json()["id"] == seg["id"], r.text


# --- item 9: content type, duplicate keys ---------------------------------------------------------


@pytest.mark.parametrize(
    "content_type", ["text/plain", "application/x-www-form-urlencoded", "multipart/form-data", None]
)
def test_score_needs_a_json_content_type(server, content_type):
    headers = {} if content_type is None else {"content-type": content_type}
    r = httpx.post(
        server.http_url + "/score", content=json.dumps(make_segment()).encode(), headers=headers, timeout=10
    )
    assert r.status_code == 415 and r.json()["code"] == "UNSUPPORTED_MEDIA_TYPE"
    assert "application/json" in r.json()["error"]


def test_json_content_type_with_charset_is_accepted(server):
    r = httpx.post(
        server.http_url + "/score",
        content=json.dumps(make_segment("cs")).encode(),
        headers={"content-type": "application/json; charset=utf-8"},
        timeout=10,
    )
    assert r.status_code == 200


@pytest.mark.parametrize(
    "text",
    [
        '{"id": "a", "id": "b", "dt": 0.1, "agents": []}',
        '{"id": "a", "dt": 0.1, "agents": [{"id": "x", "type": "car", "type": "truck"}]}',
        '[{"id": "a"}, {"id": "b", "map": {"polylines": [], "polylines": []}}]',
    ],
)
def test_duplicate_json_keys_are_a_422_naming_the_key(server, text):
    r = httpx.post(
        server.http_url + "/score", content=text.encode(), headers={"content-type": "application/json"}
    )
    assert r.status_code == 422
    detail = r.json()["detail"][0]
    assert detail["type"] == "json_duplicate_key" and "duplicate key" in detail["msg"]


def test_same_key_in_different_objects_is_not_a_duplicate(server):
    segs = [make_segment("d0"), make_segment("d1", with_map=False)]
    r = httpx.post(server.http_url + "/score", json=segs, timeout=10)
    assert r.status_code == 200 and [x["id"] for x in r.json()] == ["d0", "d1"]


# --- item 3: disconnected HTTP clients --------------------------------------------------------------


def test_http_request_whose_client_went_away_is_never_computed(slow_server):
    before = slow_server.core.batcher.segments_computed
    body = json.dumps(make_segment("gone")).encode()
    host, port = slow_server.http_url.removeprefix("http://").split(":")
    with socket.create_connection((host, int(port))) as s:
        s.sendall(
            b"POST /score HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
            + f"Content-Length: {len(body)}\r\n\r\n".encode()
            + body
        )
        _wait_for(lambda: slow_server.core.batcher.depth == 1, what="the segment queued")
    # the socket is closed: the job is abandoned and skipped when its batch is cut
    _wait_for(lambda: slow_server.core.batcher.depth == 0, what="the queue emptied")
    _wait_for(
        lambda: _metric(slow_server, 'riskscreen_requests_total{code="499",protocol="http"}') >= 1,
        what="the 499 counted",
    )
    assert slow_server.core.batcher.segments_computed == before
    with HttpClient(slow_server.http_url) as c:
        assert c.score(make_segment("stays"))["id"] == "stays"
    assert slow_server.core.batcher.segments_computed == before + 1


# --- items 2, 5, 8: gRPC status codes, undecodable and oversize messages, no internals ------------

import grpc  # noqa: E402

from service.client import GrpcClient  # noqa: E402
from service.convert import dict_to_segment  # noqa: E402
from service.grpc_server import TRANSPORT_SLACK_BYTES, pb2, transport_limit  # noqa: E402

GARBAGE = b"\xff\xff\xff\xff"


def _raw_stubs(channel):
    score = channel.unary_unary(
        "/riskscreen.v1.RiskScorer/Score", request_serializer=None,
        response_deserializer=pb2.ScoreResponse.FromString,
    )
    stream = channel.stream_stream(
        "/riskscreen.v1.RiskScorer/ScoreStream", request_serializer=None,
        response_deserializer=pb2.Result.FromString,
    )
    return score, stream


def _segment_bytes(seg_id: str, **kw) -> bytes:
    return dict_to_segment(pb2, make_segment(seg_id, **kw)).SerializeToString()


def _big_segment_bytes(seg_id: str, size: int) -> bytes:
    """A decodable Segment message of about `size` bytes (a long map polyline)."""
    seg = make_segment(seg_id, n_agents=1)
    n = size // 16 + 64  # 16 bytes per point (packed doubles)
    seg["map"]["polylines"] = [{"type": "other", "points": [[float(i), 0.5] for i in range(n)]}]
    return dict_to_segment(pb2, seg).SerializeToString()


def test_grpc_undecodable_unary_request_is_invalid_argument(server):
    score, _ = _raw_stubs(ch := grpc.insecure_channel(server.grpc_target))
    with ch, pytest.raises(grpc.RpcError) as info:
        score(GARBAGE, timeout=10)
    assert info.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert "not a valid riskscreen.v1.ScoreRequest" in info.value.details()


def test_grpc_stream_answers_each_bad_message_and_goes_on(server):
    limit = server.cfg.max_payload_bytes
    messages = [
        _segment_bytes("ok-0"),
        GARBAGE,
        _segment_bytes("ok-1"),
        _big_segment_bytes("too-big", limit + TRANSPORT_SLACK_BYTES // 2),
        _segment_bytes("ok-2"),
    ]
    assert limit < len(messages[3]) < limit + TRANSPORT_SLACK_BYTES
    _, stream = _raw_stubs(ch := grpc.insecure_channel(server.grpc_target))
    with ch:
        call = stream(iter(messages), timeout=30)
        results = list(call)
        assert call.code() == grpc.StatusCode.OK
    assert [r.id for r in results] == ["ok-0", "", "ok-1", "too-big", "ok-2"]
    assert [r.error.code for r in results] == ["", "INVALID_ARGUMENT", "", "RESOURCE_EXHAUSTED", ""]
    assert "max_payload_bytes" in results[3].error.message


def test_grpc_stream_past_the_transport_limit_ends_resource_exhausted_after_what_was_sent(server):
    """gRPC itself ends a call whose message is over its receive limit (2x max_payload_bytes + 1
    MiB); the results sent before stay delivered and the status says why (not UNKNOWN)."""
    import queue

    outbox: queue.Queue = queue.Queue()

    def messages():
        while (item := outbox.get()) is not None:
            yield item

    _, stream = _raw_stubs(ch := grpc.insecure_channel(server.grpc_target))
    got = []
    with ch:
        call = stream(messages(), timeout=30)
        for i in range(3):
            outbox.put(_segment_bytes(f"owed-{i}"))
            got.append(next(call).id)
        outbox.put(_big_segment_bytes("far-too-big", transport_limit(server.cfg.max_payload_bytes) + 1000))
        outbox.put(None)
        with pytest.raises(grpc.RpcError) as info:
            got.extend(r.id for r in call)
    assert info.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
    assert got == ["owed-0", "owed-1", "owed-2"]


def test_grpc_deadline_and_cancel_are_logged_and_counted_with_their_status(slow_server):
    def count(code):
        return _metric(slow_server, f'riskscreen_requests_total{{code="{code}",protocol="grpc"}}')

    from service.batcher import WaitEstimate

    # no measured throughput, so admission lets the late call in and its deadline passes queued
    slow_server.call(setattr, slow_server.core.batcher, "wait_estimate", WaitEstimate())
    ok_before, dl_before, cc_before = count("OK"), count("DEADLINE_EXCEEDED"), count("CANCELLED")
    with GrpcClient(slow_server.grpc_target) as g, pytest.raises(Exception) as info:
        g.score(make_segment("late"), timeout_s=0.3)
    assert "DEADLINE_EXCEEDED" in str(info.value)
    _wait_for(lambda: count("DEADLINE_EXCEEDED") == dl_before + 1, what="the deadline counted")
    _wait_for(lambda: slow_server.core.batcher.depth == 0, what="the late job left the queue")
    with grpc.insecure_channel(slow_server.grpc_target) as ch:
        score, _ = _raw_stubs(ch)
        request = pb2.ScoreRequest(segments=[dict_to_segment(pb2, make_segment("cancelled"))])
        future = score.future(request.SerializeToString(), timeout=30)
        _wait_for(lambda: slow_server.core.batcher.depth >= 1, what="the call queued")
        future.cancel()
        _wait_for(lambda: count("CANCELLED") == cc_before + 1, what="the cancel counted")
    assert count("OK") == ok_before


def test_unexpected_errors_are_internal_without_internals_on_both_protocols(server, monkeypatch):
    def boom(*args, **kwargs):
        raise RuntimeError("/secret/path/model.onnx exploded")

    monkeypatch.setattr(server.core, "prepare_body", boom)  # HTTP's ways in (straight from the bytes,
    monkeypatch.setattr(server.core, "prepare_request", boom)  # and the fast and reference paths)
    monkeypatch.setattr(server.core, "prepare_wire", boom)  # gRPC's (straight from the bytes,
    monkeypatch.setattr(server.core, "prepare_message", boom)  # and through protobuf messages)
    r = httpx.post(server.http_url + "/score", json=make_segment("x"), headers={"x-request-id": "rid-500"})
    assert r.status_code == 500 and r.headers["x-request-id"] == "rid-500"
    assert r.json()["code"] == "INTERNAL" and "rid-500" in r.json()["error"]
    assert "secret" not in r.text and "RuntimeError" not in r.text
    with grpc.insecure_channel(server.grpc_target) as ch:
        score, stream = _raw_stubs(ch)
        with pytest.raises(grpc.RpcError) as info:
            score(pb2.ScoreRequest(segments=[dict_to_segment(pb2, make_segment("x"))]).SerializeToString())
        assert info.value.code() == grpc.StatusCode.INTERNAL
        assert "secret" not in info.value.details() and "RuntimeError" not in info.value.details()
        results = list(stream(iter([_segment_bytes("s0"), _segment_bytes("s1")]), timeout=10))
        assert [(r.id, r.error.code) for r in results] == [("s0", "INTERNAL"), ("s1", "INTERNAL")]
        assert all("secret" not in r.error.message for r in results)
    assert _metric(server, 'riskscreen_requests_total{code="500",protocol="http"}') >= 1
    monkeypatch.setattr(server.core, "model_info", boom)
    r = httpx.get(server.http_url + "/v1/model")
    assert r.status_code == 500 and r.json()["code"] == "INTERNAL" and "secret" not in r.text
    assert _metric(server, 'riskscreen_requests_total{code="INTERNAL",protocol="grpc"}') >= 1


# --- item 6: draining ends open streams once the queue is answered ---------------------------------


def test_drain_refuses_new_work_answers_owed_stream_results_then_ends_streams_unavailable(model_path):
    import threading

    release, entered = threading.Event(), threading.Event()
    handle = server_handle(model_path, **FAST, decode_overlap="off").start()  # runtime.score held
    try:
        real_score = handle.core.runtime.score

        def held_score(segments, top_k):
            entered.set()
            release.wait(30)
            return real_score(segments, top_k)

        handle.core.runtime.score = held_score
        opened = OpenStream(handle.grpc_target)

        pool = concurrent.futures.ThreadPoolExecutor(2)
        opened.put(make_segment("owed"))
        stream = pool.submit(opened.collect)
        assert entered.wait(20), "the stream's segment never reached the model"
        stopper = pool.submit(handle.stop, 30)
        _wait_for(lambda: handle.core.draining, what="draining")
        assert httpx.get(handle.http_url + "/v2/health/ready", timeout=5).status_code == 503
        r = httpx.post(handle.http_url + "/score", json=make_segment("late"), timeout=5)
        assert r.status_code == 503 and r.json()["code"] == "UNAVAILABLE" and "retry-after" in r.headers
        t0 = time.monotonic()
        release.set()
        streamed, code = stream.result(15)
        stopper.result(15)
        assert time.monotonic() - t0 < 8.0  # not the drain grace: the idle stream was ended
        assert [r["id"] for r in streamed] == ["owed"] and "error" not in streamed[0]
        assert code == "UNAVAILABLE"
        opened.close()
        pool.shutdown(wait=False)
    finally:
        release.set()
        handle.stop()


# --- item 4: admission by estimated wait ------------------------------------------------------------


@pytest.mark.parametrize("overlap", ["off", "on"])
def test_overload_refuses_at_once_instead_of_accepting_work_that_would_expire(model_path, overlap):
    handle = server_handle(model_path, **FAST, max_queue_delay_ms=1.0, decode_overlap=overlap).start()
    try:
        real_score = handle.core.runtime.score

        def slow_score(segments, top_k):  # 0.2 s per model call, whatever its size or the machine's load
            time.sleep(0.2)  # the burst's segments are alike: one is computed, so a call's time is its sleep
            return real_score(segments[:1], top_k) * len(segments)

        def slow_stages(segments, top_k):  # --decode-overlap: 0.1 s in each of the two stages
            time.sleep(0.1)
            return lambda: (time.sleep(0.1), real_score(segments[:1], top_k) * len(segments))[1]

        if overlap == "on":
            handle.core.runtime.score_in_stages = slow_stages
        else:
            handle.core.runtime.score = slow_score
        with HttpClient(handle.http_url) as c:
            for i in range(2):  # measurements for the estimate
                c.score(make_segment(f"warm-{i}"))
        deadline_before = _metric(handle, 'riskscreen_rejected_segments_total{reason="deadline"}')
        request = pb2.ScoreRequest(segments=[dict_to_segment(pb2, make_segment("burst"))]).SerializeToString()
        with grpc.insecure_channel(handle.grpc_target) as ch:
            score, _ = _raw_stubs(ch)
            futures = [score.future(request, timeout=0.9) for _ in range(40)]
            with httpx.Client(base_url=handle.http_url, timeout=10) as c:
                _wait_for(lambda: handle.core.batcher.depth > 0, what="a backlog")
                r = c.post("/score", json=make_segment("tight"), headers={"x-request-timeout": "0.05"})
            codes, hints = [], []
            for f in futures:
                try:
                    f.result()
                    codes.append("OK")
                except grpc.RpcError as exc:
                    codes.append(exc.code().name)
                    hints += [float(v) for k, v in exc.trailing_metadata() or () if k == "retry-after-s"]
        assert r.status_code == 503 and r.json()["code"] == "RESOURCE_EXHAUSTED"
        assert int(r.headers["retry-after"]) >= 1 and "estimated wait" in r.json()["error"]
        assert set(codes) <= {"OK", "RESOURCE_EXHAUSTED"}, codes  # none accepted and then expired
        assert "OK" in codes and "RESOURCE_EXHAUSTED" in codes
        assert hints and all(h > 0 for h in hints)  # gRPC's Retry-After: trailing metadata
        assert _metric(handle, 'riskscreen_rejected_segments_total{reason="deadline"}') == deadline_before
        assert _metric(handle, 'riskscreen_rejected_segments_total{reason="deadline_unmeetable"}') >= 1
    finally:
        handle.stop()


# --- item 8: no paths or internals in answers --------------------------------------------------------


def test_model_info_and_errors_carry_no_paths_or_internals(server, model_path):
    info = httpx.get(server.http_url + "/v1/model").json()
    text = json.dumps(info)
    assert "path" not in info and str(model_path.parent) not in text and "/tmp" not in text
    seg = make_segment("m", with_map=False, map_id="atlantis")
    r = httpx.post(server.http_url + "/score", json=seg)
    assert r.status_code == 422 and "unknown map 'atlantis'" in r.json()["error"]
    assert "loaded maps:" not in r.text


# --- item 13: the documented settings are the code's -------------------------------------------------


def test_settings_table_in_docs_matches_the_config_defaults():
    from service_support import REPO

    from service.config import settings_table

    doc = (REPO / "docs" / "SERVICE.md").read_text()
    table = settings_table()
    assert "`--batch-buckets` | `RISKSCREEN_BATCH_BUCKETS` | `1,2,4,8,16,32` |" in table
    assert table in doc, "docs/SERVICE.md settings table is stale: paste service.config.settings_table()"


# --- item 7: health does not wait behind scoring -----------------------------------------------------


def test_health_answers_while_a_large_body_is_being_validated(server, monkeypatch):
    import threading

    from service.http_app import OFF_LOOP_BODY_BYTES

    real_prepare, entered = server.core.prepare_body, threading.Event()

    def slow_prepare(body, *args, **kwargs):  # reading that takes a while, holding its thread
        entered.set()
        time.sleep(3.0)
        return real_prepare(body, *args, **kwargs)

    monkeypatch.setattr(server.core, "prepare_body", slow_prepare)  # the body is in plain form
    big = make_segment("big", n_agents=1)
    big["map"]["polylines"] = [{"type": "other", "points": [[float(i), 1.0] for i in range(200)]}] * 40
    body = json.dumps(big).encode()
    assert len(body) > OFF_LOOP_BODY_BYTES
    with concurrent.futures.ThreadPoolExecutor(1) as pool:
        scoring = pool.submit(
            httpx.post, server.http_url + "/score", content=body,
            headers={"content-type": "application/json"}, timeout=30,
        )
        assert entered.wait(10)
        for path in ("/v2/health/ready", "/v2/health/live"):
            assert httpx.get(server.http_url + path, timeout=1.5).status_code == 200  # not after 3 s
        assert scoring.result(30).status_code == 200


# --- item 12: conventions (Open Inference Protocol, reflection v1, model info, offline docs) ------


def test_open_inference_protocol_endpoints(server):
    get = lambda path: httpx.get(server.http_url + path, timeout=10)  # noqa: E731
    meta = get("/v2").json()
    assert meta["name"] == "riskscreen" and "version" in meta and meta["extensions"] == []
    model = get("/v2/models/test-model").json()
    assert model["name"] == "test-model" and model["versions"] == ["test-1"]
    inputs = {t["name"]: t for t in model["inputs"]}
    assert inputs["agent_hist"]["datatype"] == "FP32" and inputs["agent_hist"]["shape"][0] == -1
    assert inputs["agent_mask"]["datatype"] == "BOOL"
    assert {t["name"] for t in model["outputs"]} == {"traj", "risk", "mode_logits"}
    r = get("/v2/models/test-model/ready")
    assert r.status_code == 200 and r.json() == {"name": "test-model", "ready": True}
    for path in ("/v2/models/other", "/v2/models/other/ready"):
        assert get(path).status_code == 404 and get(path).json()["code"] == "NOT_FOUND"


def test_model_info_metric(server):
    text = httpx.get(server.http_url + "/metrics").text
    line = next(x for x in text.splitlines() if x.startswith("riskscreen_model_info{"))
    assert 'name="test-model"' in line and 'version="test-1"' in line and line.endswith(" 1.0")
    assert 'provider="CPUExecutionProvider"' in line and 'sha256="' in line


def test_docs_work_offline(server):
    r = httpx.get(server.http_url + "/docs")
    assert r.status_code == 200 and "swagger" in r.text.lower()
    assert "cdn" not in r.text and "https://" not in r.text.replace("https://fastapi", "")  # no CDN
    for asset in ("swagger-ui-bundle.js", "swagger-ui.css"):
        assert httpx.get(f"{server.http_url}/docs/assets/{asset}").status_code == 200


@pytest.mark.parametrize("version", ["v1", "v1alpha"])
def test_grpc_reflection_v1_and_v1alpha(server, version):
    from grpc_reflection.v1alpha import reflection_pb2

    with grpc.insecure_channel(server.grpc_target) as ch:
        info = ch.stream_stream(
            f"/grpc.reflection.{version}.ServerReflection/ServerReflectionInfo",
            request_serializer=reflection_pb2.ServerReflectionRequest.SerializeToString,
            response_deserializer=reflection_pb2.ServerReflectionResponse.FromString,
        )
        requests = [
            reflection_pb2.ServerReflectionRequest(list_services=""),
            reflection_pb2.ServerReflectionRequest(file_containing_symbol="riskscreen.v1.RiskScorer"),
        ]
        listed, described = list(info(iter(requests), timeout=10))
    names = {s.name for s in listed.list_services_response.service}
    want = {"riskscreen.v1.RiskScorer", "grpc.health.v1.Health", "grpc.reflection.v1.ServerReflection"}
    assert want <= names
    assert described.file_descriptor_response.file_descriptor_proto


# --- item 11: API keys, TLS, mutual TLS ----------------------------------------------------------------


def test_api_keys_guard_both_protocols_but_not_health(model_path, tmp_path):
    keys = tmp_path / "keys.txt"
    keys.write_text("# service keys\nkey-from-file\n\n")
    with server_handle(model_path, **FAST, api_keys_file=str(keys), api_keys="key-from-env") as h:
        url = h.http_url
        seg = make_segment("auth")
        r = httpx.post(url + "/score", json=seg)
        assert r.status_code == 401 and r.json()["code"] == "UNAUTHENTICATED" and r.headers["x-request-id"]
        assert httpx.post(url + "/score", json=seg, headers={"x-api-key": "wrong"}).status_code == 401
        assert httpx.get(url + "/v1/model").status_code == 401
        assert httpx.post(url + "/score", json=seg, headers={"x-api-key": "key-from-file"}).status_code == 200
        auth = {"authorization": "Bearer key-from-env"}
        assert httpx.post(url + "/score", json=seg, headers=auth).status_code == 200
        for path in ("/v2/health/live", "/v2/health/ready"):
            assert httpx.get(url + path).status_code == 200
        assert _metric(h, 'riskscreen_requests_total{code="401",protocol="http"}') == 0.0  # /metrics: 401
        text = httpx.get(url + "/metrics", headers=auth).text
        assert 'riskscreen_requests_total{code="401",protocol="http"} 2.0' in text

        from grpc_health.v1 import health_pb2, health_pb2_grpc

        request = pb2.ScoreRequest(segments=[dict_to_segment(pb2, seg)]).SerializeToString()
        with grpc.insecure_channel(h.grpc_target) as ch:
            score, stream = _raw_stubs(ch)
            with pytest.raises(grpc.RpcError) as info:
                score(request, timeout=10)
            assert info.value.code() == grpc.StatusCode.UNAUTHENTICATED
            with pytest.raises(grpc.RpcError) as info:
                list(stream(iter([_segment_bytes("s")]), timeout=10))
            assert info.value.code() == grpc.StatusCode.UNAUTHENTICATED
            by_file = (("x-api-key", "key-from-file"),)
            assert score(request, timeout=10, metadata=by_file).results[0].id == "auth"
            bearer = (("authorization", "Bearer key-from-env"),)
            got = list(stream(iter([_segment_bytes("s")]), timeout=10, metadata=bearer))
            assert got[0].id == "s" and not got[0].HasField("error")
            with GrpcClient(h.grpc_target, api_key="key-from-file") as g:
                assert g.score(make_segment("k"))["id"] == "k"
                assert next(g.stream(iter([make_segment("ks")])))["id"] == "ks"
            with HttpClient(url, api_key="key-from-env") as c:
                assert c.score(make_segment("kh"))["id"] == "kh"
            health = health_pb2_grpc.HealthStub(ch)
            status = health.Check(health_pb2.HealthCheckRequest(service=""), timeout=10)
            assert status.status == health_pb2.HealthCheckResponse.SERVING  # health needs no key


def _openssl(*args: str) -> None:
    import subprocess

    subprocess.run(["openssl", *args], check=True, capture_output=True, timeout=60)


@pytest.fixture(scope="module")
def certs(tmp_path_factory):
    """A test CA, a server certificate for 127.0.0.1/localhost and a client certificate (openssl CLI)."""
    import shutil

    if shutil.which("openssl") is None:
        pytest.skip("the openssl command is not installed (needed to make test certificates)")
    d = tmp_path_factory.mktemp("certs")
    ec = ["-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes"]
    _openssl("req", "-x509", *ec, "-keyout", str(d / "ca.key"), "-out", str(d / "ca.pem"), "-days", "2",
             "-subj", "/CN=riskscreen test CA", "-addext", "basicConstraints=critical,CA:TRUE",
             "-addext", "keyUsage=critical,keyCertSign,cRLSign")
    for name, ext in (
        ("server", "subjectAltName=IP:127.0.0.1,DNS:localhost\nextendedKeyUsage=serverAuth\n"),
        ("client", "extendedKeyUsage=clientAuth\n"),
    ):
        (d / f"{name}.ext").write_text("basicConstraints=CA:FALSE\nkeyUsage=digitalSignature\n" + ext)
        _openssl("req", *ec, "-keyout", str(d / f"{name}.key"), "-out", str(d / f"{name}.csr"),
                 "-subj", f"/CN={name}")
        _openssl("x509", "-req", "-in", str(d / f"{name}.csr"), "-CA", str(d / "ca.pem"),
                 "-CAkey", str(d / "ca.key"), "-CAcreateserial", "-out", str(d / f"{name}.pem"),
                 "-days", "2", "-extfile", str(d / f"{name}.ext"))
    return d


def test_tls_on_both_protocols(model_path, certs):
    import ssl

    knobs = dict(FAST, tls_cert=str(certs / "server.pem"), tls_key=str(certs / "server.key"))
    with server_handle(model_path, **knobs) as h:
        https = h.http_url.replace("http://", "https://")
        ctx = ssl.create_default_context(cafile=str(certs / "ca.pem"))
        r = httpx.post(https + "/score", json=make_segment("tls"), verify=ctx, timeout=10)
        assert r.status_code == 200 and r.json()["id"] == "tls"
        with pytest.raises(httpx.HTTPError):
            httpx.get(h.http_url + "/v2/health/live", timeout=5)  # plain text is not served
        creds = grpc.ssl_channel_credentials(root_certificates=(certs / "ca.pem").read_bytes())
        with grpc.secure_channel(h.grpc_target, creds) as ch:
            score, _ = _raw_stubs(ch)
            request = pb2.ScoreRequest(segments=[dict_to_segment(pb2, make_segment("tls-grpc"))])
            assert score(request.SerializeToString(), timeout=10).results[0].id == "tls-grpc"
        with HttpClient(https, verify=ctx) as c, GrpcClient(h.grpc_target, credentials=creds) as g:
            assert c.score(make_segment("c"))["id"] == "c" and g.score(make_segment("g"))["id"] == "g"


def test_mutual_tls_needs_a_client_certificate_signed_by_the_ca(model_path, certs):
    knobs = dict(
        FAST,
        tls_cert=str(certs / "server.pem"),
        tls_key=str(certs / "server.key"),
        tls_client_ca=str(certs / "ca.pem"),
    )
    ca = (certs / "ca.pem").read_bytes()
    request = pb2.ScoreRequest(segments=[dict_to_segment(pb2, make_segment("mtls"))]).SerializeToString()
    with server_handle(model_path, **knobs) as h:
        with grpc.secure_channel(h.grpc_target, grpc.ssl_channel_credentials(root_certificates=ca)) as ch:
            score, _ = _raw_stubs(ch)
            with pytest.raises(grpc.RpcError) as info:
                score(request, timeout=10)
            assert info.value.code() == grpc.StatusCode.UNAVAILABLE  # the handshake is refused
        creds = grpc.ssl_channel_credentials(
            root_certificates=ca,
            private_key=(certs / "client.key").read_bytes(),
            certificate_chain=(certs / "client.pem").read_bytes(),
        )
        with grpc.secure_channel(h.grpc_target, creds) as ch:
            score, _ = _raw_stubs(ch)
            assert score(request, timeout=10).results[0].id == "mtls"
        import ssl

        https = h.http_url.replace("http://", "https://") + "/v2/health/live"
        ctx = ssl.create_default_context(cafile=str(certs / "ca.pem"))
        with pytest.raises(httpx.HTTPError):  # HTTPS without a client certificate
            httpx.get(https, verify=ctx, timeout=5)
        ctx.load_cert_chain(str(certs / "client.pem"), str(certs / "client.key"))
        assert httpx.get(https, verify=ctx, timeout=5).status_code == 200


@pytest.mark.parametrize(
    "knobs, words",
    [
        (dict(tls_cert="x.pem"), "tls_cert and tls_key must be given together"),
        (dict(tls_cert="/nonexistent.pem", tls_key="/nonexistent.key"), "tls_cert: no such file"),
        (dict(api_keys_file="/nonexistent-keys"), "api_keys_file: no such file"),
    ],
)
def test_bad_security_settings_name_the_knob(knobs, words):
    from risk_labels.config import ConfigError
    from service.config import load_service_config

    with pytest.raises(ConfigError, match=words):
        load_service_config(overrides=knobs, environ={})


# --- the bad-input battery: never a 5xx / UNKNOWN, never a hang, nothing lost -----------------------

BAD_HTTP_BODIES = [
    b"",
    b"null",
    b"true",
    b"42",
    b'"a segment"',
    b"{",
    b"[" * 5000,
    b"{\"a\":" * 3000 + b"1" + b"}" * 3000,
    b"\xff\xfe\x00garbage",
    b'{"id": "\\ud800", "agents": []}',
    b'{"id": "x", "dt": 1e400, "agents": []}',
    b'{"id": "x", "dt": NaN, "agents": []}',
    b'{"id": 12345678901234567890123456789, "agents": []}',
    b'[[], {}, null, "x", 1]',
    b'{"id": "x", "agents": [{"id": "a", "x": [1e309]}]}',
    b'{"id": "x", "agents": {"id": "a"}}',
    b'{"id": "x", "map": {"polylines": [{"type": "lane", "points": [[1]]}]}, "agents": []}',
    b'{"id": "x", "id": "y"}',
    b"\xef\xbb\xbf{}",
]


def test_bad_input_battery_http(server):
    with httpx.Client(base_url=server.http_url, timeout=10) as c:
        for body in BAD_HTTP_BODIES:
            r = c.post("/score", content=body, headers={"content-type": "application/json"})
            assert 400 <= r.status_code < 500, (body[:60], r.status_code, r.text[:300])
            assert r.json()["code"] and r.headers["x-request-id"], body[:60]
        assert c.post("/score", json=make_segment("still-serving")).status_code == 200


def test_bad_input_battery_grpc(server):
    seg = dict_to_segment(pb2, make_segment("g"))
    nan = pb2.Segment()
    nan.CopyFrom(seg)
    nan.agents[0].x[3] = float("nan")
    short = pb2.Segment()
    short.CopyFrom(seg)
    del short.agents[1].y[:]
    unary_bodies = [
        b"",
        GARBAGE,
        b"\x0a\x05\xff\xff\xff\xff\xff",  # a Segment whose id is not UTF-8
        pb2.ScoreRequest(segments=[nan]).SerializeToString(),
        pb2.ScoreRequest(segments=[short]).SerializeToString(),
        pb2.ScoreRequest(segments=[pb2.Segment()]).SerializeToString(),
        pb2.ScoreRequest(segments=[seg] * 300).SerializeToString(),
    ]
    stream_messages = [GARBAGE, b"\x0a\x02\xc3\x28", b"", nan.SerializeToString(), short.SerializeToString(),
                       seg.SerializeToString()]
    with grpc.insecure_channel(server.grpc_target) as ch:
        score, stream = _raw_stubs(ch)
        for body in unary_bodies:
            with pytest.raises(grpc.RpcError) as info:
                score(body, timeout=10)
            refused = (grpc.StatusCode.INVALID_ARGUMENT, grpc.StatusCode.RESOURCE_EXHAUSTED)
            assert info.value.code() in refused, (body[:40], info.value.code(), info.value.details())
        call = stream(iter(stream_messages), timeout=30)
        results = list(call)
        assert call.code() == grpc.StatusCode.OK
    assert len(results) == len(stream_messages)  # one answer per message, in order
    assert [r.error.code for r in results[:-1]] == ["INVALID_ARGUMENT"] * (len(stream_messages) - 1)
    assert results[-1].id == "g" and not results[-1].HasField("error")
