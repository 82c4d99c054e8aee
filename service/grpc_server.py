"""The gRPC API (grpc.aio, package riskscreen.v1): RiskScorer.Score and .ScoreStream, health, reflection.

Runs on the same event loop as the HTTP server and shares its ScoringCore (one queue, one model).
"""

from __future__ import annotations

import asyncio
import logging
import time
import uuid
from typing import Any

import grpc
from google.protobuf.message import DecodeError
from grpc_health.v1 import health, health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection, reflection_pb2, reflection_pb2_grpc

from service import grpc_stubs, wire, wire_read
from service.convert import error_result
from service.core import InputError, QueueFull, ScoringCore
from service.errors import MessageTooLarge, ServiceError
from service.logs import log_request
from service.security import ApiKeyInterceptor, grpc_credentials, load_api_keys

pb2, pb2_grpc = grpc_stubs.load()
log = logging.getLogger("riskscreen.service")

SERVICE_NAME = pb2.DESCRIPTOR.services_by_name["RiskScorer"].full_name
REQUEST_ID_KEY = "x-request-id"
REFLECTION_V1 = "grpc.reflection.v1.ServerReflection"
RETRY_AFTER_KEY = "retry-after-s"  # trailing metadata of RESOURCE_EXHAUSTED: the estimated wait, s


def _let_the_model_thread_run() -> None:
    """Give up the GIL for a moment (`time.sleep(0)` releases it around a zero sleep). Why:
    grpc.aio's event loop makes few system calls of its own (gRPC's C threads do the socket
    I/O), so the model thread, back from onnxruntime or a numpy call that released the GIL,
    otherwise waits for it until the loop blocks or the 5 ms switch interval passes; the model
    thread bounds throughput. Called twice per request or stream message (same-run A/B, tiny
    network: 1.21-1.22x segments/s at 8 and 32 clients; docs/SERVICE.md, "Twelfth pass")."""
    time.sleep(0)


def _request_id(context: grpc.aio.ServicerContext) -> str:
    for key, value in context.invocation_metadata() or ():
        if key.lower() == REQUEST_ID_KEY and value:
            return str(value)
    return uuid.uuid4().hex


def _deadline(core: ScoringCore, context: grpc.aio.ServicerContext) -> float:
    remaining = context.time_remaining()
    default = core.cfg.default_deadline_ms / 1000.0
    return core.deadline_from_timeout(default if remaining is None else min(remaining, default))


TRANSPORT_SLACK_BYTES = 1024 * 1024


def transport_limit(max_payload_bytes: int) -> int:
    """What gRPC itself receives: twice max_payload_bytes plus 1 MiB, so a message somewhat over
    the limit is answered on its own (a stream goes on). Past this, gRPC ends the call with
    RESOURCE_EXHAUSTED before the server sees the message, and results not yet sent are lost."""
    return 2 * max_payload_bytes + TRANSPORT_SLACK_BYTES


def _cancel_status(context: grpc.aio.ServicerContext) -> grpc.StatusCode:
    """Why a handler was cancelled: its deadline passed, or the client went away."""
    remaining = context.time_remaining()
    return grpc.StatusCode.DEADLINE_EXCEEDED if remaining is not None and remaining <= 0 else (
        grpc.StatusCode.CANCELLED
    )


def _decode(cls: Any, raw: bytes, limit: int, what: str) -> Any:
    """Raw request bytes -> a message: MessageTooLarge or InputError instead of UNKNOWN."""
    if len(raw) > limit:
        raise MessageTooLarge(f"{what} message of {len(raw)} bytes exceeds max_payload_bytes={limit}")
    try:
        return cls.FromString(raw)
    except DecodeError:
        raise InputError.one("message", f"not a valid {cls.DESCRIPTOR.full_name} protobuf message") from None


def _leading_id(raw: bytes) -> str:
    """The id of a Segment message not worth decoding whole (too large): field 1, when it comes
    first, as serializers write it; "" otherwise."""
    if not raw or raw[0] != 0x0A:  # field 1, length-delimited
        return ""
    length, shift, pos = 0, 0, 1
    while pos < min(len(raw), 6):
        byte = raw[pos]
        length |= (byte & 0x7F) << shift
        pos += 1
        if not byte & 0x80:
            break
        shift += 7
    if length > 256 or pos + length > len(raw):
        return ""
    try:
        return raw[pos : pos + length].decode("utf-8")
    except UnicodeDecodeError:
        return ""


class RiskScorer(pb2_grpc.RiskScorerServicer):
    """Both RPCs take raw bytes (see `_method_handlers`): decoding errors are answered per call or
    per stream message, never as UNKNOWN. `end_streams()` ends open streams during a drain."""

    def __init__(self, core: ScoringCore) -> None:
        self.core = core
        self.closing = False
        self._readers: set[asyncio.Task] = set()

    def end_streams(self) -> int:
        """Stop reading every open stream: each answers what it owes, then ends UNAVAILABLE."""
        self.closing = True
        for reader in list(self._readers):
            reader.cancel()
        return len(self._readers)

    def _prepare(self, message: Any, index: int | None) -> tuple[Any, int]:
        return self.core.prepare_message(message, index)

    def _prepare_request_bytes(self, raw: bytes) -> list[tuple[Any, int]] | None:
        """Every segment of ScoreRequest bytes validated straight from the bytes (service.wire_read),
        or None when any one is not: the caller then parses the request with protobuf, so that
        answers and errors are the message path's."""
        spans = wire_read.split_request(raw, self.core.cfg.max_segments_per_request)
        if not spans:
            return None
        prepared = []
        for start, length in spans:
            one = self.core.prepare_wire(raw, start, length)
            if one is None:
                return None
            prepared.append(one)
        return prepared

    async def Score(self, raw: bytes, context: grpc.aio.ServicerContext) -> Any:
        rid = _request_id(context)
        await context.send_initial_metadata(((REQUEST_ID_KEY, rid),))
        t0 = time.perf_counter()
        status, message = grpc.StatusCode.OK, ""
        trailers: tuple[tuple[str, str], ...] = ()
        n = 0
        try:
            prepared = self._prepare_request_bytes(raw)
            if prepared is None:  # not in plain form, or not certainly valid: through protobuf
                request = _decode(pb2.ScoreRequest, raw, self.core.cfg.max_payload_bytes, "ScoreRequest")
                n, most = len(request.segments), self.core.cfg.max_segments_per_request
                if n == 0:
                    raise InputError.one("segments", "at least one segment is required")
                if n > most:
                    raise InputError.one("segments", f"{n} segments exceed max_segments_per_request={most}")
                prepared = [self._prepare(m, i) for i, m in enumerate(request.segments)]
            n = len(prepared)
            _let_the_model_thread_run()
            scored = await self.core.score(prepared, _deadline(self.core, context))
            version = self.core.runtime.version
            response = wire.response_bytes([wire.result_bytes(s, version) for s in scored])
            _let_the_model_thread_run()
        except ServiceError as exc:  # one row of service.errors' table
            status, message = grpc.StatusCode[exc.code], str(exc)
            if isinstance(exc, InputError):
                self.core.metrics.rejected_requests.labels("invalid").inc()
            if isinstance(exc, QueueFull) and exc.retry_after_s is not None:
                trailers = ((RETRY_AFTER_KEY, f"{exc.retry_after_s:.3f}"),)
        except asyncio.CancelledError:
            status = _cancel_status(context)
            message = "deadline passed" if status is grpc.StatusCode.DEADLINE_EXCEEDED else "client cancelled"
            raise
        except Exception:  # noqa: BLE001 - answered INTERNAL without internals, logged with them
            log.exception("unhandled error in Score (request_id %s)", rid)
            status, message = grpc.StatusCode.INTERNAL, f"internal error; quote request id {rid}"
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
            await context.abort(status, message, trailing_metadata=trailers)
        return response

    async def _score_message(self, raw: bytes, deadline: float) -> Any:
        """One stream message -> its serialized Result (service.wire), or an error Result message
        for anything wrong with it."""
        segment_id = ""
        try:
            prepared = self.core.prepare_wire(raw)
            if prepared is not None:
                segment_id = prepared[0].id
            else:  # through protobuf (see _prepare_request_bytes)
                message = _decode(pb2.Segment, raw, self.core.cfg.max_payload_bytes, "Segment")
                segment_id = message.id
                prepared = self._prepare(message, None)
            _let_the_model_thread_run()
            scored = await self.core.score_one(prepared, deadline)
            result = wire.result_bytes(scored, self.core.runtime.version)
            _let_the_model_thread_run()
            return result
        except ServiceError as exc:
            field = exc.field if isinstance(exc, InputError) else ""
            if isinstance(exc, InputError):
                self.core.metrics.rejected_requests.labels("invalid").inc()
            if isinstance(exc, MessageTooLarge):
                self.core.metrics.rejected_requests.labels("payload_too_large").inc()
                segment_id = _leading_id(raw)
            return error_result(pb2, segment_id, exc.code, str(exc), field)
        except Exception:  # noqa: BLE001 - one bad message must not end the stream
            log.exception("unhandled error in a ScoreStream message")
            segment_id = segment_id or _leading_id(raw)  # the failure may come before the id is read
            return error_result(pb2, segment_id, "INTERNAL", "internal error scoring this message")

    async def ScoreStream(self, request_iterator: Any, context: grpc.aio.ServicerContext):
        rid = _request_id(context)
        await context.send_initial_metadata(((REQUEST_ID_KEY, rid),))
        t0 = time.perf_counter()
        core = self.core
        # results go back in arrival order; at most max_stream_in_flight are being scored at once
        pending: asyncio.Queue[asyncio.Task | None] = asyncio.Queue(maxsize=core.cfg.max_stream_in_flight)
        counts = {"segments": 0, "errors": 0}
        status, detail = grpc.StatusCode.OK, None
        if self.closing:
            status, detail = grpc.StatusCode.UNAVAILABLE, "the server is shutting down; retry elsewhere"
            context.set_code(status)
            context.set_details(detail)
            core.metrics.streams.labels(status.name).inc()
            return

        async def read_all() -> None:
            try:
                async for message in request_iterator:
                    counts["segments"] += 1
                    deadline = _deadline(core, context)
                    await pending.put(asyncio.ensure_future(self._score_message(message, deadline)))
            finally:
                await pending.put(None)

        reader = asyncio.ensure_future(read_all())
        self._readers.add(reader)
        try:
            while True:
                task = await pending.get()
                if task is None:
                    break
                result = await task  # a scored segment's bytes (service.wire), or an error Result
                if isinstance(result, bytes):
                    core.metrics.requests.labels("grpc-stream", "OK").inc()
                else:
                    counts["errors"] += 1
                    core.metrics.requests.labels("grpc-stream", result.error.code).inc()
                yield result
            # every owed result is sent; now say why the stream ends
            await asyncio.wait({reader})  # it has put its end marker: done, or a step from it
            if reader.cancelled() and self.closing:
                status, detail = grpc.StatusCode.UNAVAILABLE, "the server is shutting down; retry elsewhere"
            elif not reader.cancelled() and reader.exception() is not None:
                exc = reader.exception()
                code = getattr(exc, "code", None)
                status = code() if callable(code) else grpc.StatusCode.INTERNAL
                detail = "the request stream failed"
                log.warning("ScoreStream %s: request stream failed: %r", rid, exc)
            if status is not grpc.StatusCode.OK:
                context.set_code(status)
                context.set_details(detail)
        except asyncio.CancelledError:
            status = _cancel_status(context)
            raise
        except Exception:  # noqa: BLE001 - logged with internals, answered without
            log.exception("unhandled error in ScoreStream (request_id %s)", rid)
            status, detail = grpc.StatusCode.INTERNAL, f"internal error; quote request id {rid}"
            context.set_code(status)
            context.set_details(detail)
        finally:
            self._readers.discard(reader)
            reader.cancel()
            while not pending.empty():
                leftover = pending.get_nowait()
                if leftover is not None:
                    leftover.cancel()
            elapsed = time.perf_counter() - t0
            core.metrics.request_seconds.labels("grpc-stream").observe(elapsed)
            core.metrics.streams.labels(status.name).inc()
            errors = f"{counts['errors']} error results" if counts["errors"] else None
            log_request(
                protocol="grpc",
                method="ScoreStream",
                request_id=rid,
                code=status.name,
                seconds=elapsed,
                segments=counts["segments"],
                error="; ".join(e for e in (detail, errors) if e) or None,
            )


def _method_handlers(scorer: RiskScorer) -> dict[str, Any]:
    """RiskScorer's methods with raw-bytes requests (decoded by the handlers themselves)."""
    return {
        "Score": grpc.unary_unary_rpc_method_handler(
            scorer.Score, request_deserializer=None, response_serializer=wire.serialize
        ),
        "ScoreStream": grpc.stream_stream_rpc_method_handler(
            scorer.ScoreStream, request_deserializer=None, response_serializer=wire.serialize
        ),
    }


def create_grpc_server(
    core: ScoringCore, host: str, port: int, reuse_port: bool = False
) -> tuple[grpc.aio.Server, int, Any]:
    """(server, bound port, health servicer); call `await server.start()` on the serving loop.
    `reuse_port`: SO_REUSEPORT, for --workers processes sharing the port."""
    options = [
        ("grpc.max_receive_message_length", transport_limit(core.cfg.max_payload_bytes)),
        ("grpc.max_send_message_length", max(core.cfg.max_payload_bytes, 64 * 1024 * 1024)),
        ("grpc.so_reuseport", 1 if reuse_port else 0),
    ]
    digests = load_api_keys(core.cfg)
    interceptors = [ApiKeyInterceptor(digests, core.metrics)] if digests else None
    server = grpc.aio.server(options=options, interceptors=interceptors)
    scorer = RiskScorer(core)
    handlers = _method_handlers(scorer)
    server.add_generic_rpc_handlers((grpc.method_handlers_generic_handler(SERVICE_NAME, handlers),))
    server.add_registered_method_handlers(SERVICE_NAME, handlers)
    server.riskscreen_scorer = scorer  # for the drain: service.server._drain calls end_streams()
    health_servicer = health.aio.HealthServicer()
    health_pb2_grpc.add_HealthServicer_to_server(health_servicer, server)
    _add_reflection(server)
    credentials = grpc_credentials(core.cfg)
    if credentials is None:
        bound = server.add_insecure_port(f"{host}:{port}")
    else:
        bound = server.add_secure_port(f"{host}:{port}", credentials)
    if bound == 0:
        raise OSError(f"cannot bind the gRPC port {host}:{port}")
    return server, bound, health_servicer


def _add_reflection(server: grpc.aio.Server) -> None:
    """Server reflection as v1alpha (grpcio-reflection) and v1: grpcio-reflection ships only
    v1alpha, whose messages are wire-identical to v1's, so the same servicer answers both."""
    names = (
        SERVICE_NAME,
        health_pb2.DESCRIPTOR.services_by_name["Health"].full_name,
        REFLECTION_V1,
        reflection.SERVICE_NAME,
    )
    servicer = reflection.aio.ReflectionServicer(names)
    reflection_pb2_grpc.add_ServerReflectionServicer_to_server(servicer, server)
    v1 = grpc.stream_stream_rpc_method_handler(
        servicer.ServerReflectionInfo,
        request_deserializer=reflection_pb2.ServerReflectionRequest.FromString,
        response_serializer=reflection_pb2.ServerReflectionResponse.SerializeToString,
    )
    server.add_generic_rpc_handlers(
        (grpc.method_handlers_generic_handler(REFLECTION_V1, {"ServerReflectionInfo": v1}),)
    )


async def set_serving(health_servicer: Any, serving: bool) -> None:
    status = health_pb2.HealthCheckResponse.SERVING if serving else health_pb2.HealthCheckResponse.NOT_SERVING
    for name in ("", SERVICE_NAME):
        await health_servicer.set(name, status)
