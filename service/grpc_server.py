"""The gRPC API (grpc.aio, package riskscreen.v1): RiskScorer.Score and .ScoreStream, health, reflection.

Runs on the same event loop as the HTTP server and shares its ScoringCore (one queue, one model).
"""

from __future__ import annotations

import asyncio
import time
import uuid
from typing import Any

import grpc
from grpc_health.v1 import health, health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection

from service import grpc_stubs
from service.convert import error_result, scored_to_result
from service.core import ComputeFailed, DeadlineExceeded, Draining, InputError, QueueFull, ScoringCore
from service.logs import log_request

pb2, pb2_grpc = grpc_stubs.load()

SERVICE_NAME = pb2.DESCRIPTOR.services_by_name["RiskScorer"].full_name
REQUEST_ID_KEY = "x-request-id"

_STATUS = {
    InputError: grpc.StatusCode.INVALID_ARGUMENT,
    QueueFull: grpc.StatusCode.RESOURCE_EXHAUSTED,
    Draining: grpc.StatusCode.UNAVAILABLE,
    DeadlineExceeded: grpc.StatusCode.DEADLINE_EXCEEDED,
    ComputeFailed: grpc.StatusCode.INTERNAL,
}
_ANSWERABLE = tuple(_STATUS)


def _request_id(context: grpc.aio.ServicerContext) -> str:
    for key, value in context.invocation_metadata() or ():
        if key.lower() == REQUEST_ID_KEY and value:
            return str(value)
    return uuid.uuid4().hex


def _deadline(core: ScoringCore, context: grpc.aio.ServicerContext) -> float:
    remaining = context.time_remaining()
    default = core.cfg.default_deadline_ms / 1000.0
    return core.deadline_from_timeout(default if remaining is None else min(remaining, default))


class RiskScorer(pb2_grpc.RiskScorerServicer):
    def __init__(self, core: ScoringCore) -> None:
        self.core = core

    def _prepare(self, message: Any, index: int | None) -> tuple[Any, int]:
        return self.core.prepare_message(message, index)

    async def Score(self, request: Any, context: grpc.aio.ServicerContext) -> Any:
        rid = _request_id(context)
        await context.send_initial_metadata(((REQUEST_ID_KEY, rid),))
        t0 = time.perf_counter()
        status, message = grpc.StatusCode.OK, ""
        n = len(request.segments)
        try:
            if n == 0:
                raise InputError.one("segments", "at least one segment is required")
            if n > self.core.cfg.max_segments_per_request:
                raise InputError.one(
                    "segments",
                    f"{n} segments exceed max_segments_per_request={self.core.cfg.max_segments_per_request}",
                )
            prepared = [self._prepare(m, i) for i, m in enumerate(request.segments)]
            scored = await self.core.score(prepared, _deadline(self.core, context))
            response = pb2.ScoreResponse(
                results=[scored_to_result(pb2, s, self.core.runtime.version) for s in scored]
            )
        except _ANSWERABLE as exc:
            status, message = _STATUS[type(exc)], str(exc)
            if isinstance(exc, InputError):
                self.core.metrics.rejections.labels("invalid").inc()
        finally:
            elapsed = time.perf_counter() - t0
            self.core.metrics.request_seconds.labels("grpc").observe(elapsed)
            self.core.metrics.requests.labels("grpc", status.name).inc()
            log_request(
                protocol="grpc",
                method="Score",
                request_id=rid,
                code=status.name,
                seconds=elapsed,
                segments=n,
                error=message or None,
            )
        if status is not grpc.StatusCode.OK:
            await context.abort(status, message)
        return response

    async def _score_message(self, message: Any, deadline: float) -> Any:
        """One stream message -> a Result (an error Result for anything answerable)."""
        try:
            prepared = self._prepare(message, None)
            scored = await self.core.score_one(prepared, deadline)
            return scored_to_result(pb2, scored, self.core.runtime.version)
        except _ANSWERABLE as exc:
            field = exc.field if isinstance(exc, InputError) else ""
            if isinstance(exc, InputError):
                self.core.metrics.rejections.labels("invalid").inc()
            return error_result(pb2, message.id, _STATUS[type(exc)].name, str(exc), field)

    async def ScoreStream(self, request_iterator: Any, context: grpc.aio.ServicerContext):
        rid = _request_id(context)
        await context.send_initial_metadata(((REQUEST_ID_KEY, rid),))
        t0 = time.perf_counter()
        core = self.core
        # results go back in arrival order; at most max_stream_in_flight are being scored at once
        pending: asyncio.Queue[asyncio.Task | None] = asyncio.Queue(maxsize=core.cfg.max_stream_in_flight)
        counts = {"segments": 0, "errors": 0}

        async def read_all() -> None:
            try:
                async for message in request_iterator:
                    counts["segments"] += 1
                    deadline = _deadline(core, context)
                    await pending.put(asyncio.ensure_future(self._score_message(message, deadline)))
            finally:
                await pending.put(None)

        reader = asyncio.ensure_future(read_all())
        status = grpc.StatusCode.OK
        try:
            while True:
                task = await pending.get()
                if task is None:
                    break
                result = await task
                if result.HasField("error"):
                    counts["errors"] += 1
                    core.metrics.requests.labels("grpc-stream", result.error.code).inc()
                else:
                    core.metrics.requests.labels("grpc-stream", "OK").inc()
                yield result
            await reader  # surfaces a broken request stream
        except asyncio.CancelledError:
            status = grpc.StatusCode.CANCELLED
            raise
        finally:
            reader.cancel()
            while not pending.empty():
                leftover = pending.get_nowait()
                if leftover is not None:
                    leftover.cancel()
            elapsed = time.perf_counter() - t0
            core.metrics.request_seconds.labels("grpc-stream").observe(elapsed)
            log_request(
                protocol="grpc",
                method="ScoreStream",
                request_id=rid,
                code=status.name,
                seconds=elapsed,
                segments=counts["segments"],
                error=f"{counts['errors']} error results" if counts["errors"] else None,
            )


def create_grpc_server(
    core: ScoringCore, host: str, port: int, reuse_port: bool = False
) -> tuple[grpc.aio.Server, int, Any]:
    """(server, bound port, health servicer); call `await server.start()` on the serving loop.
    `reuse_port`: SO_REUSEPORT, for --workers processes sharing the port."""
    options = [
        ("grpc.max_receive_message_length", core.cfg.max_payload_bytes),
        ("grpc.max_send_message_length", max(core.cfg.max_payload_bytes, 64 * 1024 * 1024)),
        ("grpc.so_reuseport", 1 if reuse_port else 0),
    ]
    server = grpc.aio.server(options=options)
    pb2_grpc.add_RiskScorerServicer_to_server(RiskScorer(core), server)
    health_servicer = health.aio.HealthServicer()
    health_pb2_grpc.add_HealthServicer_to_server(health_servicer, server)
    reflection.enable_server_reflection(
        (SERVICE_NAME, health_pb2.DESCRIPTOR.services_by_name["Health"].full_name, reflection.SERVICE_NAME),
        server,
    )
    bound = server.add_insecure_port(f"{host}:{port}")
    if bound == 0:
        raise OSError(f"cannot bind the gRPC port {host}:{port}")
    return server, bound, health_servicer


async def set_serving(health_servicer: Any, serving: bool) -> None:
    status = health_pb2.HealthCheckResponse.SERVING if serving else health_pb2.HealthCheckResponse.NOT_SERVING
    for name in ("", SERVICE_NAME):
        await health_servicer.set(name, status)
