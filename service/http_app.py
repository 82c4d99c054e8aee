"""The HTTP API (FastAPI): POST /score, health, metrics, model info, OpenAPI at /docs.

The /score body is read by hand (not by FastAPI's body parsing) so that an oversized payload is
refused before it is parsed, and so that one segment or a list of them is accepted with one
clear error per bad field.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import json
import logging
import math
import re
import time
import uuid
from collections.abc import Callable
from typing import Any

import numpy as np
import orjson
from fastapi import FastAPI, Request
from fastapi.openapi.docs import get_swagger_ui_html
from fastapi.openapi.utils import get_openapi
from fastapi.responses import HTMLResponse, JSONResponse, Response
from fastapi.staticfiles import StaticFiles
from starlette.requests import ClientDisconnect

from service.core import InputError, ScoringCore
from service.errors import PayloadTooLarge, ServiceError, WrongContentType
from service.json_scan import json_shape
from service.logs import log_request
from service.metrics import Metrics
from service.runtime import ModelRuntime
from service.schemas import Schemas
from service.security import API_KEY_HEADER, HTTP_EXEMPT, key_ok, load_api_keys

REQUEST_ID_HEADER = "x-request-id"
TIMEOUT_HEADER = "x-request-timeout"
MAX_TIMEOUT_S = 3600.0
MAX_JSON_DEPTH = 64
"""Deepest nesting of arrays/objects a /score body may have (a segment needs 7); checked on the
bytes before parsing, so a deeply nested body never reaches a recursive parser."""
OFF_LOOP_BODY_BYTES = 64 * 1024
"""/score bodies larger than this are parsed and validated in a worker thread, not on the loop."""
CLIENT_CLOSED = 499  # nginx's "client closed request": logged and counted, never sent

log = logging.getLogger("riskscreen.service")


def _swagger_assets() -> str | None:
    try:
        import swagger_ui_bundle
    except ImportError:
        return None
    return str(swagger_ui_bundle.swagger_ui_path)


def _server_version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("riskscreen")
    except PackageNotFoundError:
        return "0"


SWAGGER_ASSETS = _swagger_assets()
SINK_PRIVATE = frozenset({"database", "last_error"})
SERVER_VERSION = _server_version()
_OIP_TYPES = {"float": "FP32", "double": "FP64", "bool": "BOOL", "int64": "INT64", "int32": "INT32"}


def _tensor_metadata(t: Any) -> dict[str, Any]:
    """An onnxruntime NodeArg or service.runtime.TensorSpec -> Open Inference Protocol tensor
    metadata (-1 = variable size)."""
    kind = t.type.removeprefix("tensor(").removesuffix(")")
    return {
        "name": t.name,
        "datatype": _OIP_TYPES.get(kind, kind.upper()),
        "shape": [d if isinstance(d, int) else -1 for d in t.shape],
    }


class ClientGone(Exception):
    """The HTTP client disconnected before its answer was ready: nothing more is computed."""


_JSON_STRING = re.compile(rb'"(?:[^"\\]|\\.)*"', re.S)
_BRACKET_STEP = np.zeros(256, np.int8)  # byte -> +1 opens an array/object, -1 closes one, 0 other
_BRACKET_STEP[list(b"[{")] = 1
_BRACKET_STEP[list(b"]}")] = -1


def _outside_strings(body: bytes) -> bytes:
    """The body with every JSON string emptied, so brackets and colons in text do not count."""
    return _JSON_STRING.sub(b'""', body) if b'"' in body else body


def json_nesting_depth(stripped: bytes) -> int:
    """Deepest array/object nesting of a JSON text (strings already emptied); vectorised."""
    steps = _BRACKET_STEP[np.frombuffer(stripped, np.uint8)]
    steps = steps[steps != 0]
    return max(0, int(np.cumsum(steps, dtype=np.int64).max())) if steps.size else 0


def _count_parsed_keys(value: Any) -> int:
    """Keys of the objects in a parsed JSON value. A list is looked into only when its first
    member is an object or a list of non-scalars, so coordinate lists cost nothing; a list that
    hides an object further in is undercounted, which only sends the body down the exact path."""
    n, stack = 0, [value]
    while stack:
        v = stack.pop()
        if isinstance(v, dict):
            n += len(v)
            stack.extend(v.values())
        elif isinstance(v, list) and v:
            first = v[0]
            nested = isinstance(first, list) and first and isinstance(first[0], dict | list)
            if isinstance(first, dict) or nested:
                stack.extend(v)
    return n


def _no_duplicate_keys(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in pairs:
        if key in out:
            raise InputError.one("body", f"duplicate key {key!r} in a JSON object", "json_duplicate_key")
        out[key] = value
    return out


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
    so that validation can name the field they are in (and words other errors its own way).

    Before parsing, the nesting depth is capped at MAX_JSON_DEPTH (a compiled scan of the bytes,
    service.json_scan, or strings emptied and a bracket table when a string is left open);
    after it, duplicate object keys are refused: the colons outside strings must match the keys
    parsed, and only when they do not is the body re-read key by key to name the duplicate."""
    shape = json_shape(body)  # one compiled pass; None (a string left open): the regex form
    if shape is None:
        stripped = _outside_strings(body)
        shape = json_nesting_depth(stripped), stripped.count(b":")
    depth, colons = shape
    if depth > MAX_JSON_DEPTH:
        msg = f"JSON nested {depth} levels deep; at most {MAX_JSON_DEPTH} are allowed"
        raise InputError.one("body", msg, "json_too_deep")
    try:
        payload = orjson.loads(body)
    except orjson.JSONDecodeError:
        payload = json.loads(body)
    if colons != _count_parsed_keys(payload):
        json.loads(body, object_pairs_hook=_no_duplicate_keys)  # raises InputError naming the key
    return payload


def _check_content_type(request: Request) -> None:
    raw = request.headers.get("content-type", "")
    media = raw.split(";", 1)[0].strip().lower()
    if media != "application/json" and not (media.startswith("application/") and media.endswith("+json")):
        shown = f"{raw!r}" if raw else "none"
        raise WrongContentType(f"Content-Type must be application/json, got {shown}")


async def _unless_disconnected(request: Request, work: Any) -> Any:
    """Await `work`, cancelling it (its queued segments are then never computed) if the client
    disconnects meanwhile; ClientGone then.

    The body has been read, so the server's next ASGI message for this request can only be
    `http.disconnect` (or its end of the response): one waiting `receive()` tells at once,
    without polling the connection."""
    task = asyncio.ensure_future(work)
    watch = asyncio.ensure_future(request.receive())
    try:
        done, _ = await asyncio.wait({task, watch}, return_when=asyncio.FIRST_COMPLETED)
        if task not in done and watch.result().get("type") == "http.disconnect":
            raise ClientGone("the client disconnected before its answer was ready")
        return await task
    finally:
        for pending in (watch, task):
            if not pending.done():
                pending.cancel()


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
        docs_url=None,  # served below from the installed swagger-ui-bundle: works offline
        redoc_url=None,
    )
    score = _add_score_route(app, core)
    _add_health_routes(app, core)
    _add_info_routes(app, core)
    _add_inference_protocol_routes(app, core)
    _add_docs(app)
    app.openapi = _openapi_with_segment_models(app, core.schemas)
    app.add_middleware(_RequestContext, metrics=core.metrics, api_keys=load_api_keys(core.cfg), score=score)
    return app


# Route handlers below carry no docstrings on purpose: FastAPI would publish one as the operation's
# description and change the OpenAPI document. Each is built once per app, never per request.


def _unauthenticated(rid: str) -> JSONResponse:
    """The 401 for a request without a known API key (says where the key goes)."""
    return _error(
        401,
        "UNAUTHENTICATED",
        f"missing or unknown API key (send it as {API_KEY_HEADER} or Authorization: Bearer)",
        rid,
        headers={"WWW-Authenticate": "Bearer"},
    )


_WANTED_HEADERS = frozenset({REQUEST_ID_HEADER.encode(), API_KEY_HEADER.encode(), b"authorization"})


class _RequestContext:
    """Request id (from x-request-id or new, echoed in the answer), API key check, and for /score
    (and any unhandled error) the request metrics and one JSON log line.

    A plain ASGI middleware: `@app.middleware("http")` would run every request's app through an
    extra task and a pair of memory streams, CPU that the event loop (shared with the model
    thread's GIL) pays per request. Route handlers read and write `request.state`, which is this
    scope's "state" dict."""

    def __init__(
        self, app: Any, metrics: Metrics, api_keys: list[bytes], score: Callable[[Request], Any]
    ) -> None:
        self.app, self.metrics, self.api_keys, self.score = app, metrics, api_keys, score

    async def __call__(self, scope: Any, receive: Any, send: Any) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        headers: dict[str, str] = {}
        for k, v in scope["headers"]:  # the first of repeated headers, as Starlette's Headers.get
            if k in _WANTED_HEADERS:
                headers.setdefault(k.decode(), v.decode("latin-1"))
        rid = headers.get(REQUEST_ID_HEADER) or uuid.uuid4().hex
        state = scope.setdefault("state", {})
        state["request_id"], state["segments"] = rid, 0
        rid_header = (REQUEST_ID_HEADER.encode(), rid.encode("latin-1"))
        sent = {"status": 500, "started": False}

        async def send_with_id(message: Any) -> None:
            if message["type"] == "http.response.start":
                sent["status"], sent["started"] = message["status"], True
                kept = [h for h in message.get("headers", ()) if h[0].lower() != rid_header[0]]
                message = {**message, "headers": [*kept, rid_header]}
            await send(message)

        path = scope["path"]
        t0 = time.perf_counter()
        unhandled = False
        try:
            if (
                self.api_keys
                and path not in HTTP_EXEMPT
                and not key_ok(self.api_keys, headers.get(API_KEY_HEADER), headers.get("authorization"))
            ):
                state["error"] = "missing or unknown API key"
                await _unauthenticated(rid)(scope, receive, send_with_id)
            elif path == "/score" and scope["method"] == "POST":
                # the route's own handler, without the router, its exception and exit-stack
                # middlewares and FastAPI's parameter solving (it takes the Request and answers
                # every error itself): CPU per request on the loop the model thread's GIL shares
                response = await self.score(Request(scope, receive))
                await response(scope, receive, send_with_id)
            else:
                await self.app(scope, receive, send_with_id)
        except Exception as exc:  # noqa: BLE001 - answered, logged and counted like any other error
            log.exception("unhandled error in %s %s (request_id %s)", scope["method"], path, rid)
            state["error"] = f"internal error ({type(exc).__name__})"
            unhandled = True
            if not sent["started"]:  # once the answer has begun, only the connection can end
                await _error(500, "INTERNAL", f"internal error; quote request id {rid}", rid)(
                    scope, receive, send_with_id
                )
        if path == "/score" or unhandled:
            elapsed = time.perf_counter() - t0
            self.metrics.request_seconds.labels("http").observe(elapsed)
            self.metrics.requests.labels("http", str(sent["status"])).inc()
            log_request(
                protocol="http",
                method=f"{scope['method']} {path}",
                request_id=rid,
                code=sent["status"],
                seconds=elapsed,
                segments=state.get("segments", 0),
                error=state.get("error"),
            )


def _decode(core: ScoringCore, body: bytes) -> tuple[bool, list[Any]]:
    """Body bytes -> (whether the body is a list, prepared segments); InputError when anything is
    wrong. Read straight from the bytes when it is in plain form (service.json_read), else parsed
    (orjson) and validated."""
    fast = core.prepare_body(body)
    if fast is not None:
        return fast
    try:
        payload = _load_json(body)
    except (ValueError, UnicodeDecodeError) as exc:
        raise InputError.one("body", f"not valid JSON: {exc}", "json_invalid") from None
    return isinstance(payload, list), core.prepare_request(payload)


def _score_responses(schemas: Schemas) -> dict[int | str, dict[str, Any]]:
    """The error answers of POST /score, as the OpenAPI document lists them."""
    return {
        413: {"model": schemas.ErrorInfo, "description": "payload larger than max_payload_bytes"},
        415: {"model": schemas.ErrorInfo, "description": "Content-Type is not application/json"},
        422: {
            "model": schemas.ErrorInfo,
            "description": "invalid input: `detail` names each field and reason",
        },
        503: {"model": schemas.ErrorInfo, "description": "queue full (Retry-After) or draining"},
        504: {
            "model": schemas.ErrorInfo,
            "description": "deadline (X-Request-Timeout) passed in the queue",
        },
    }


def _score_openapi_extra(schemas: Schemas) -> dict[str, Any]:
    """The hand-read /score body and its headers, which FastAPI cannot see, for the OpenAPI document."""
    return {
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
    }


def _service_error_response(
    exc: ServiceError, core: ScoringCore, rid: str, retry_after: dict[str, str]
) -> JSONResponse:
    """One row of service.errors' table -> its HTTP answer (counted when it is a rejection)."""
    if exc.rejected_reason is not None:
        core.metrics.rejected_requests.labels(exc.rejected_reason).inc()
    headers = None
    if exc.retry_after_s is not None:
        headers = {"Retry-After": str(max(1, math.ceil(exc.retry_after_s)))}
    elif exc.retry_hint:
        headers = retry_after
    return _error(exc.http_status, exc.code, str(exc), rid, headers=headers, detail=exc.detail)


def _add_score_route(app: FastAPI, core: ScoringCore) -> Callable[[Request], Any]:
    """POST /score: read, parse and validate the body, queue its segments, answer their results.
    Returns the handler, which _RequestContext calls itself (the route documents it)."""
    schemas = core.schemas
    # parsing large bodies: its own threads (not the model's, not asyncio's default executor)
    decode_pool = concurrent.futures.ThreadPoolExecutor(max_workers=2, thread_name_prefix="riskscreen-decode")
    retry_after = {"Retry-After": str(core.cfg.retry_after_s)}

    @app.post(
        "/score",
        summary="Score one segment or a list of segments",
        response_model=schemas.Result | list[schemas.Result],
        responses=_score_responses(schemas),
        openapi_extra=_score_openapi_extra(schemas),
    )
    async def score(request: Request) -> Response:
        rid = request.state.request_id
        try:
            _check_content_type(request)
            body = await _read_body(request, core.cfg.max_payload_bytes)
            timeout = _timeout_s(request)
            if len(body) <= OFF_LOOP_BODY_BYTES:
                listed, prepared = _decode(core, body)
            else:  # a large body is parsed beside the event loop: health probes do not wait for it
                loop = asyncio.get_running_loop()
                listed, prepared = await loop.run_in_executor(decode_pool, _decode, core, body)
            request.state.segments = len(prepared)
            if await request.is_disconnected():
                raise ClientGone("the client disconnected before its segments were queued")
            scored = await _unless_disconnected(
                request, core.score(prepared, core.deadline_from_timeout(timeout))
            )
        except (ClientGone, ClientDisconnect) as exc:
            request.state.error = str(exc) or "the client disconnected while sending the body"
            return Response(status_code=CLIENT_CLOSED)  # nobody reads it; logged and counted as 499
        except ServiceError as exc:  # one row of service.errors' table
            request.state.error = str(exc)
            return _service_error_response(exc, core, rid, retry_after)
        results = [core.result_json(s) for s in scored]
        return Response(
            dump_json(results if listed else results[0]), media_type="application/json"
        )

    return score


def _add_health_routes(app: FastAPI, core: ScoringCore) -> None:
    """Liveness and readiness probes (readiness also reports the sink's state, never its secrets)."""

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
            # state and counts only: the database URL and error texts (paths) stay in the log
            status = core.sink.status()
            body["sink"] = {k: v for k, v in status.items() if k not in SINK_PRIVATE}
        return JSONResponse(body, status_code=200 if ok else 503)


def _add_info_routes(app: FastAPI, core: ScoringCore) -> None:
    """GET /metrics (Prometheus) and GET /v1/model (what is served, with its input limits)."""
    metrics = core.metrics

    @app.get("/metrics", summary="Prometheus metrics", response_class=Response)
    async def prometheus() -> Response:
        metrics.queue_depth.set(core.batcher.depth)
        return Response(metrics.render(), media_type=metrics.content_type)

    @app.get("/v1/model", summary="The served model: name, version, sha256, provider, input limits")
    async def model() -> dict[str, Any]:
        return core.model_info()


def _unknown_model(runtime: ModelRuntime, name: str) -> JSONResponse:
    """The 404 for an Open Inference Protocol call naming a model this server does not serve."""
    return JSONResponse(
        {"error": f"unknown model {name!r}; this server serves {runtime.name!r}", "code": "NOT_FOUND"},
        status_code=404,
    )


def _add_inference_protocol_routes(app: FastAPI, core: ScoringCore) -> None:
    """Open Inference Protocol (v2) server and model metadata, and model readiness."""
    runtime = core.runtime

    @app.get("/v2", summary="Server metadata (Open Inference Protocol)")
    async def server_metadata() -> dict[str, Any]:
        return {"name": "riskscreen", "version": SERVER_VERSION, "extensions": []}

    @app.get("/v2/models/{name}", summary="Model metadata (Open Inference Protocol): its tensors")
    async def model_metadata(name: str) -> Response:
        if name != runtime.name:
            return _unknown_model(runtime, name)
        return JSONResponse(
            {
                "name": runtime.name,
                "versions": [runtime.version],
                "platform": "onnxruntime_onnx",
                "inputs": [_tensor_metadata(t) for t in runtime.tensors["inputs"]],
                "outputs": [_tensor_metadata(t) for t in runtime.tensors["outputs"]],
            }
        )

    @app.get(
        "/v2/models/{name}/ready",
        summary="Model readiness (Open Inference Protocol)",
        responses={503: {"description": "not ready"}, 404: {"description": "unknown model"}},
    )
    async def model_ready(name: str) -> Response:
        if name != runtime.name:
            return _unknown_model(runtime, name)
        ok = core.ready and not core.draining
        return JSONResponse({"name": name, "ready": ok}, status_code=200 if ok else 503)


def _add_docs(app: FastAPI) -> None:
    """/docs from the installed swagger-ui-bundle (no CDN), or a plain page pointing at the schema."""
    if SWAGGER_ASSETS is not None:
        app.mount("/docs/assets", StaticFiles(directory=SWAGGER_ASSETS), name="swagger-assets")

    @app.get("/docs", include_in_schema=False)
    async def docs() -> HTMLResponse:
        if SWAGGER_ASSETS is None:  # swagger-ui-bundle missing: a plain page, still no CDN
            return HTMLResponse(
                f"<html><head><title>{app.title}</title></head><body><h1>{app.title}</h1>"
                '<p>Swagger UI is not installed (pip install swagger-ui-bundle); the schema is at '
                '<a href="/openapi.json">/openapi.json</a>.</p></body></html>'
            )
        return get_swagger_ui_html(
            openapi_url="/openapi.json",
            title=f"{app.title} - docs",
            swagger_js_url="/docs/assets/swagger-ui-bundle.js",
            swagger_css_url="/docs/assets/swagger-ui.css",
            swagger_favicon_url="/docs/assets/favicon-32x32.png",
        )


def _openapi_with_segment_models(app: FastAPI, schemas: Schemas) -> Callable[[], dict[str, Any]]:
    """The app's `openapi` method: FastAPI's document plus the models the hand-read body refers to."""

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

    return openapi
