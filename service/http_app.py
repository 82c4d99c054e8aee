"""The HTTP API (FastAPI): POST /score, health, metrics, model info, OpenAPI at /docs.

The /score body is read by hand (not by FastAPI's body parsing) so that an oversized payload is
refused before it is parsed, and so that one segment or a list of them is accepted with one
clear error per bad field.
"""

from __future__ import annotations

import json
import math
import time
import uuid
from typing import Any

import orjson
from fastapi import FastAPI, Request
from fastapi.openapi.utils import get_openapi
from fastapi.responses import JSONResponse, Response

from service.core import ComputeFailed, DeadlineExceeded, Draining, InputError, QueueFull, ScoringCore
from service.logs import log_request

REQUEST_ID_HEADER = "x-request-id"
TIMEOUT_HEADER = "x-request-timeout"
MAX_TIMEOUT_S = 3600.0


class PayloadTooLarge(Exception):
    pass


def _error(
    status: int,
    code: str,
    message: str,
    request_id: str,
    *,
    detail: list[dict] | None = None,
    headers: dict[str, str] | None = None,
) -> JSONResponse:
    body: dict[str, Any] = {"error": message, "code": code, "request_id": request_id}
    if detail is not None:
        body["detail"] = detail
    return JSONResponse(body, status_code=status, headers=headers)


async def _read_body(request: Request, limit: int) -> bytes:
    declared = request.headers.get("content-length")
    if declared is not None and declared.isdigit() and int(declared) > limit:
        raise PayloadTooLarge(f"body of {declared} bytes exceeds max_payload_bytes={limit}")
    chunks, size = [], 0
    async for chunk in request.stream():
        size += len(chunk)
        if size > limit:
            raise PayloadTooLarge(f"body exceeds max_payload_bytes={limit}")
        chunks.append(chunk)
    return b"".join(chunks)


def _load_json(body: bytes) -> Any:
    """orjson for speed; the standard parser as the fallback, which reads NaN / Infinity literals
    so that validation can name the field they are in (and words other errors its own way)."""
    try:
        return orjson.loads(body)
    except orjson.JSONDecodeError:
        return json.loads(body)


def dump_json(content: Any) -> bytes:
    """Results (with numpy arrays) -> JSON bytes; values were checked finite by the runtime."""
    return orjson.dumps(content, option=orjson.OPT_SERIALIZE_NUMPY)


def _timeout_s(request: Request) -> float | None:
    raw = request.headers.get(TIMEOUT_HEADER)
    if raw is None:
        return None
    try:
        value = float(raw)
    except ValueError:
        raise InputError.one(
            f"header {TIMEOUT_HEADER}", f"must be a number of seconds, got {raw!r}"
        ) from None
    if not math.isfinite(value) or value <= 0 or value > MAX_TIMEOUT_S:
        raise InputError.one(
            f"header {TIMEOUT_HEADER}", f"must be in (0, {MAX_TIMEOUT_S:g}] seconds, got {raw!r}"
        )
    return value


def create_app(core: ScoringCore) -> FastAPI:
    """The FastAPI app over one ScoringCore (shared with the gRPC server in the same process)."""
    app = FastAPI(
        title="riskscreen scoring service",
        version=core.runtime.version,
        description="Scores driving segments: per-agent future risk, scenario score, top-K futures.",
    )
    schemas = core.schemas
    metrics = core.metrics
    retry_after = {"Retry-After": str(core.cfg.retry_after_s)}

    @app.middleware("http")
    async def request_context(request: Request, call_next):
        """Request id (from x-request-id or new), one JSON log line, request metrics."""
        rid = request.headers.get(REQUEST_ID_HEADER) or uuid.uuid4().hex
        request.state.request_id = rid
        request.state.segments = 0
        t0 = time.perf_counter()
        response = await call_next(request)
        elapsed = time.perf_counter() - t0
        response.headers[REQUEST_ID_HEADER] = rid
        if request.url.path == "/score":
            metrics.request_seconds.labels("http").observe(elapsed)
            metrics.requests.labels("http", str(response.status_code)).inc()
            log_request(
                protocol="http",
                method=f"{request.method} {request.url.path}",
                request_id=rid,
                code=response.status_code,
                seconds=elapsed,
                segments=request.state.segments,
                error=getattr(request.state, "error", None),
            )
        return response

    @app.post(
        "/score",
        summary="Score one segment or a list of segments",
        response_model=schemas.Result | list[schemas.Result],
        responses={
            413: {"model": schemas.ErrorInfo, "description": "payload larger than max_payload_bytes"},
            422: {
                "model": schemas.ErrorInfo,
                "description": "invalid input: `detail` names each field and reason",
            },
            503: {"model": schemas.ErrorInfo, "description": "queue full (Retry-After) or draining"},
            504: {
                "model": schemas.ErrorInfo,
                "description": "deadline (X-Request-Timeout) passed in the queue",
            },
        },
        openapi_extra={
            "requestBody": {
                "required": True,
                "content": {"application/json": {"schema": schemas.request_schema()}},
            },
            "parameters": [
                {
                    "name": "X-Request-Timeout",
                    "in": "header",
                    "required": False,
                    "schema": {"type": "number", "exclusiveMinimum": 0, "maximum": MAX_TIMEOUT_S},
                    "description": "seconds the request may wait in the queue (default: default_deadline_ms)",
                },
                {
                    "name": "X-Request-Id",
                    "in": "header",
                    "required": False,
                    "schema": {"type": "string"},
                    "description": "echoed back and logged; generated when absent",
                },
            ],
        },
    )
    async def score(request: Request) -> Response:
        rid = request.state.request_id
        try:
            body = await _read_body(request, core.cfg.max_payload_bytes)
            try:
                payload = _load_json(body)
            except (ValueError, UnicodeDecodeError) as exc:
                raise InputError.one("body", f"not valid JSON: {exc}", "json_invalid") from None
            timeout = _timeout_s(request)
            prepared = core.prepare_request(payload)
            request.state.segments = len(prepared)
            scored = await core.score(prepared, core.deadline_from_timeout(timeout))
        except PayloadTooLarge as exc:
            request.state.error = str(exc)
            core.metrics.rejections.labels("payload_too_large").inc()
            return _error(413, "PAYLOAD_TOO_LARGE", str(exc), rid)
        except InputError as exc:
            request.state.error = str(exc)
            core.metrics.rejections.labels("invalid").inc()
            return _error(422, "INVALID_ARGUMENT", str(exc), rid, detail=exc.errors)
        except QueueFull as exc:
            request.state.error = str(exc)
            return _error(503, "RESOURCE_EXHAUSTED", str(exc), rid, headers=retry_after)
        except Draining as exc:
            request.state.error = str(exc)
            return _error(503, "UNAVAILABLE", str(exc), rid, headers=retry_after)
        except DeadlineExceeded as exc:
            request.state.error = str(exc)
            return _error(504, "DEADLINE_EXCEEDED", str(exc), rid)
        except ComputeFailed as exc:
            request.state.error = str(exc)
            return _error(500, "INTERNAL", str(exc), rid)
        results = [core.result_json(s) for s in scored]
        return Response(
            dump_json(results if isinstance(payload, list) else results[0]), media_type="application/json"
        )

    @app.get("/v2/health/live", summary="Liveness: the process serves requests")
    async def live() -> dict[str, bool]:
        return {"live": True}

    @app.get(
        "/v2/health/ready",
        summary="Readiness: model warmed up and not draining",
        responses={503: {"description": "not ready (warming up or draining)"}},
    )
    async def ready() -> Response:
        ok = core.ready and not core.draining
        body: dict[str, Any] = {"ready": ok}
        if getattr(core, "sink", None) is not None:  # reported only: a database outage is spooled
            body["sink"] = core.sink.status()
        return JSONResponse(body, status_code=200 if ok else 503)

    @app.get("/metrics", summary="Prometheus metrics", response_class=Response)
    async def prometheus() -> Response:
        metrics.queue_depth.set(core.batcher.depth)
        return Response(metrics.render(), media_type=metrics.content_type)

    @app.get("/v1/model", summary="The served model: name, version, sha256, provider, input limits")
    async def model() -> dict[str, Any]:
        return core.model_info()

    def openapi() -> dict[str, Any]:
        """FastAPI's schema plus the Segment models, which the hand-read /score body refers to."""
        if app.openapi_schema:
            return app.openapi_schema
        doc = get_openapi(
            title=app.title, version=app.version, description=app.description, routes=app.routes
        )
        components = doc.setdefault("components", {}).setdefault("schemas", {})
        seg_schema = schemas.Segment.model_json_schema(ref_template="#/components/schemas/{model}")
        for name, sub in seg_schema.pop("$defs", {}).items():
            components.setdefault(name, sub)
        components["Segment"] = seg_schema
        app.openapi_schema = doc
        return doc

    app.openapi = openapi
    return app
