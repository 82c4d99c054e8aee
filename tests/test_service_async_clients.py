"""service.client's asyncio clients (AsyncHttpClient, AsyncGrpcClient) against a real in-process
server: the same answers as the synchronous clients, refusals as ScoringError, the stream's
per-message errors."""

from __future__ import annotations

import asyncio

import pytest
from service_support import build_test_model, make_segment, server_handle

from service.client import AsyncGrpcClient, AsyncHttpClient, GrpcClient, HttpClient, ScoringError

KNOBS = dict(max_batch_segments=8, batch_buckets=(1, 4), agent_buckets=(8,), polyline_buckets=(16,))
SEGMENTS = [make_segment(f"a{i}", n_agents=1 + i % 3, seed=40 + i) for i in range(3)]


def _bad_type(seg_id: str) -> dict:
    seg = make_segment(seg_id, n_agents=2, seed=7)
    seg["agents"][1]["type"] = "hovercraft"
    return seg


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    model = build_test_model(tmp_path_factory.mktemp("async") / "m.onnx")
    with server_handle(model, **KNOBS) as handle:
        yield handle


def _same(a: dict, b: dict) -> None:
    assert a["id"] == b["id"]
    assert a["scenario_score"] == pytest.approx(b["scenario_score"], rel=1e-6, abs=1e-12)


def test_async_http_client_answers_like_the_sync_one(server):
    with HttpClient(server.http_url) as sync:
        want = sync.score(SEGMENTS)

    async def run():
        client = AsyncHttpClient(server.http_url, max_connections=4)
        try:
            single = await client.score(SEGMENTS[0], request_id="req-1")
            batch = await client.score(SEGMENTS)
            many = await asyncio.gather(*(client.score(s) for s in SEGMENTS))
            with pytest.raises(ScoringError) as info:
                await client.score(_bad_type("bad"))
            return single, batch, many, info.value
        finally:
            await client.aclose()

    single, batch, many, err = asyncio.run(run())
    _same(single, want[0])
    for got in (batch, many):
        for a, b in zip(got, want, strict=True):
            _same(a, b)
    assert err.http_status == 422 and err.code == "INVALID_ARGUMENT"


def test_async_grpc_client_unary_and_stream(server):
    with GrpcClient(server.grpc_target) as sync:
        want = sync.score(SEGMENTS)

    async def agen(items):
        for s in items:
            yield s

    async def run():
        client = AsyncGrpcClient(server.grpc_target)
        try:
            single = await client.score(SEGMENTS[0])
            batch = await client.score(SEGMENTS)
            with pytest.raises(ScoringError) as info:
                await client.score([SEGMENTS[0], _bad_type("bad")])
            mixed = [SEGMENTS[0], _bad_type("bad-in-stream"), SEGMENTS[1]]
            from_list = [r async for r in client.stream(mixed)]
            from_agen = [r async for r in client.stream(agen(SEGMENTS))]
            return single, batch, info.value, from_list, from_agen
        finally:
            await client.close()

    single, batch, err, from_list, from_agen = asyncio.run(run())
    _same(single, want[0])
    for a, b in zip(batch, want, strict=True):
        _same(a, b)
    assert err.code == "INVALID_ARGUMENT" and "unknown agent type" in err.message
    assert [r["id"] for r in from_list] == ["a0", "bad-in-stream", "a1"]
    assert from_list[1]["error"]["code"] == "INVALID_ARGUMENT"
    _same(from_list[0], want[0])
    _same(from_list[2], want[1])
    for a, b in zip(from_agen, want, strict=True):
        _same(a, b)
