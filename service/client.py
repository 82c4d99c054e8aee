"""A small Python client for the scoring service: HTTP and gRPC, sync and async, unary and streaming.

Segments and results are the JSON dicts of the HTTP API on both protocols (docs/SERVICE.md).

    from service.client import HttpClient, GrpcClient
    with HttpClient("http://127.0.0.1:8000") as c:
        result = c.score(segment)              # one dict in, one dict out
        results = c.score([seg1, seg2])        # a list in, a list out
    with GrpcClient("127.0.0.1:50051") as c:
        results = c.score([seg1, seg2])
        for r in c.stream(iter_of_segments):   # bidirectional stream; error results carry "error"
            ...
"""

from __future__ import annotations

import dataclasses
import uuid
from collections.abc import AsyncIterable, AsyncIterator, Iterable, Iterator
from typing import Any, Self

import grpc
import httpx

from service import grpc_stubs
from service.convert import dict_to_segment, result_to_dict

pb2, pb2_grpc = grpc_stubs.load()

MAX_MESSAGE_BYTES = 64 * 1024 * 1024  # default gRPC message limit of both clients, each direction


@dataclasses.dataclass
class ScoringError(Exception):
    """The service refused or failed a request. `code` is the gRPC-style name on both protocols."""

    code: str  # INVALID_ARGUMENT, RESOURCE_EXHAUSTED, DEADLINE_EXCEEDED, UNAVAILABLE, INTERNAL, ...
    message: str
    http_status: int | None = None
    detail: list[dict[str, Any]] | None = None
    retry_after_s: float | None = None
    request_id: str | None = None

    def __str__(self) -> str:
        return f"{self.code}: {self.message}"


def segment_to_json(segment: Any) -> dict[str, Any]:
    """A `model.features.Segment` (e.g. a training window's history) -> the JSON segment of the API."""
    import numpy as np

    agents = []
    for i, agent_id in enumerate(segment.agent_ids):
        valid = np.asarray(segment.valid[i], dtype=bool)
        agents.append(
            {
                "id": str(agent_id),
                "type": str(segment.agent_types[i]),
                "length": float(segment.length[i]),
                "width": float(segment.width[i]),
                **{
                    k: np.where(valid, np.asarray(getattr(segment, k)[i], dtype=np.float64), 0.0).tolist()
                    for k in ("x", "y", "vx", "vy", "heading")
                },
                "valid": valid.tolist(),
            }
        )
    out: dict[str, Any] = {"id": str(segment.id), "dt": float(segment.dt), "agents": agents}
    if segment.polylines:
        out["map"] = {
            "polylines": [
                {"type": p.type, "points": np.asarray(p.points, dtype=np.float64).tolist()}
                for p in segment.polylines
            ]
        }
    return out


class _ClosedOnExit:
    """`with Client(...) as c:` closes the connection on leaving the block (the sync clients)."""

    def close(self) -> None:
        raise NotImplementedError

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


def _headers(request_id: str | None, timeout_s: float | None) -> dict[str, str]:
    h = {"x-request-id": request_id or uuid.uuid4().hex}
    if timeout_s is not None:
        h["x-request-timeout"] = f"{timeout_s:g}"
    return h


def _http_result(response: httpx.Response) -> Any:
    if response.status_code == 200:
        return response.json()
    try:
        body = response.json()
    except ValueError:
        body = {"error": response.text, "code": "UNKNOWN"}
    retry = response.headers.get("retry-after")
    raise ScoringError(
        code=str(body.get("code", "UNKNOWN")),
        message=str(body.get("error", body)),
        http_status=response.status_code,
        detail=body.get("detail"),
        retry_after_s=float(retry) if retry else None,
        request_id=response.headers.get("x-request-id"),
    )


class HttpClient(_ClosedOnExit):
    """Synchronous HTTP client (httpx, keep-alive)."""

    def __init__(
        self, base_url: str, timeout_s: float = 60.0, *, api_key: str | None = None, verify: Any = True
    ) -> None:
        """`api_key`: sent as x-api-key; `verify`: httpx's TLS verification (a CA file's ssl context)."""
        headers = {"x-api-key": api_key} if api_key else None
        self._http = httpx.Client(base_url=base_url, timeout=timeout_s, headers=headers, verify=verify)

    def score(
        self,
        segments: dict[str, Any] | list[dict[str, Any]],
        *,
        request_id: str | None = None,
        timeout_s: float | None = None,
    ) -> Any:
        """One segment -> one result; a list -> a list. `timeout_s` is the server-side queue deadline."""
        return _http_result(self._http.post("/score", json=segments, headers=_headers(request_id, timeout_s)))

    def post_raw(self, body: bytes, headers: dict[str, str] | None = None) -> httpx.Response:
        """POST bytes as-is (for tests of malformed input)."""
        return self._http.post(
            "/score", content=body, headers={"content-type": "application/json", **(headers or {})}
        )

    def get(self, path: str) -> httpx.Response:
        return self._http.get(path)

    def model_info(self) -> dict[str, Any]:
        return self.get("/v1/model").json()

    def close(self) -> None:
        self._http.close()


class AsyncHttpClient:
    """asyncio HTTP client (for load generation)."""

    def __init__(self, base_url: str, timeout_s: float = 60.0, max_connections: int = 256) -> None:
        limits = httpx.Limits(max_connections=max_connections, max_keepalive_connections=max_connections)
        self._http = httpx.AsyncClient(base_url=base_url, timeout=timeout_s, limits=limits)

    async def score(
        self,
        segments: dict[str, Any] | list[dict[str, Any]],
        *,
        request_id: str | None = None,
        timeout_s: float | None = None,
    ) -> Any:
        return _http_result(
            await self._http.post("/score", json=segments, headers=_headers(request_id, timeout_s))
        )

    async def aclose(self) -> None:
        await self._http.aclose()


def _rpc_error(exc: grpc.RpcError) -> ScoringError:
    return ScoringError(code=exc.code().name, message=exc.details() or "")


def _metadata(request_id: str | None) -> tuple[tuple[str, str], ...]:
    return (("x-request-id", request_id or uuid.uuid4().hex),)


def _channel_options(max_message_bytes: int) -> list[tuple[str, int]]:
    """Both directions allow the same message size (a large batch goes out and comes back)."""
    return [
        ("grpc.max_receive_message_length", max_message_bytes),
        ("grpc.max_send_message_length", max_message_bytes),
    ]


def _score_request(segments: dict[str, Any] | list[dict[str, Any]]) -> tuple[bool, Any]:
    """(single, ScoreRequest): one dict is sent as a batch of one and answered as one dict."""
    single = isinstance(segments, dict)
    items = [segments] if single else list(segments)
    return single, pb2.ScoreRequest(segments=[dict_to_segment(pb2, s) for s in items])


def _score_results(response: Any, single: bool) -> Any:
    results = [result_to_dict(r) for r in response.results]
    return results[0] if single else results


class GrpcClient(_ClosedOnExit):
    """Synchronous gRPC client: `score` (unary, a batch) and `stream` (bidirectional)."""

    def __init__(
        self,
        target: str,
        max_message_bytes: int = MAX_MESSAGE_BYTES,
        *,
        api_key: str | None = None,
        credentials: grpc.ChannelCredentials | None = None,
    ) -> None:
        """`api_key`: sent as x-api-key metadata; `credentials`: TLS (grpc.ssl_channel_credentials)."""
        options = _channel_options(max_message_bytes)
        if credentials is None:
            self._channel = grpc.insecure_channel(target, options=options)
        else:
            self._channel = grpc.secure_channel(target, credentials, options=options)
        self.stub = pb2_grpc.RiskScorerStub(self._channel)
        self._auth = (("x-api-key", api_key),) if api_key else ()

    def score(
        self,
        segments: dict[str, Any] | list[dict[str, Any]],
        *,
        request_id: str | None = None,
        timeout_s: float | None = None,
    ) -> Any:
        """One segment -> one result dict; a list -> a list. Raises ScoringError on a refused call."""
        single, request = _score_request(segments)
        try:
            meta = _metadata(request_id) + self._auth
            response = self.stub.Score(request, timeout=timeout_s, metadata=meta)
        except grpc.RpcError as exc:
            raise _rpc_error(exc) from None
        return _score_results(response, single)

    def stream(
        self,
        segments: Iterable[dict[str, Any]],
        *,
        request_id: str | None = None,
        timeout_s: float | None = None,
    ) -> Iterator[dict[str, Any]]:
        """Results in the order sent; a bad segment yields {"id", "error": {code, message, field}}."""
        messages = (dict_to_segment(pb2, s) for s in segments)
        try:
            meta = _metadata(request_id) + self._auth
            for r in self.stub.ScoreStream(messages, timeout=timeout_s, metadata=meta):
                yield result_to_dict(r)
        except grpc.RpcError as exc:
            raise _rpc_error(exc) from None

    def close(self) -> None:
        self._channel.close()


class AsyncGrpcClient:
    """grpc.aio client (for load generation): unary `score` and streaming `stream`."""

    def __init__(self, target: str, max_message_bytes: int = MAX_MESSAGE_BYTES) -> None:
        self._channel = grpc.aio.insecure_channel(target, options=_channel_options(max_message_bytes))
        self.stub = pb2_grpc.RiskScorerStub(self._channel)

    async def score(
        self,
        segments: dict[str, Any] | list[dict[str, Any]],
        *,
        request_id: str | None = None,
        timeout_s: float | None = None,
    ) -> Any:
        single, request = _score_request(segments)
        try:
            response = await self.stub.Score(request, timeout=timeout_s, metadata=_metadata(request_id))
        except grpc.RpcError as exc:
            raise _rpc_error(exc) from None
        return _score_results(response, single)

    async def stream(
        self,
        segments: AsyncIterable[dict[str, Any]] | Iterable[dict[str, Any]],
        *,
        request_id: str | None = None,
    ) -> AsyncIterator[dict[str, Any]]:
        async def messages():
            if hasattr(segments, "__aiter__"):
                async for s in segments:
                    yield dict_to_segment(pb2, s)
            else:
                for s in segments:
                    yield dict_to_segment(pb2, s)

        call = self.stub.ScoreStream(messages(), metadata=_metadata(request_id))
        try:
            async for r in call:
                yield result_to_dict(r)
        except grpc.RpcError as exc:
            raise _rpc_error(exc) from None

    async def close(self) -> None:
        await self._channel.close()
