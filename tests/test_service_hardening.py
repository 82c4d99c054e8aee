"""Service hardening (issue 9): hostile or odd input, disconnects, overload, shutdown, leaks.

Every test talks to a real server on loopback (in-process `ServerHandle` or a subprocess)."""

from __future__ import annotations

import json
import socket
import time

import httpx
import pytest
from service_support import build_test_model, make_segment, server_handle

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
