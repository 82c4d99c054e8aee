"""Optional API-key authentication (HTTP and gRPC) and TLS settings (serve --api-keys-file,
--tls-cert/--tls-key, --tls-client-ca). Health endpoints are always exempt.

A key travels as `x-api-key: KEY` or `Authorization: Bearer KEY` (HTTP header or gRPC metadata).
Keys are kept as SHA-256 digests and compared in constant time.
"""

from __future__ import annotations

import hashlib
import hmac
from pathlib import Path
from typing import Any

import grpc

from service.config import ServiceConfig
from service.logs import log_request

API_KEY_HEADER = "x-api-key"
HTTP_EXEMPT = frozenset({"/v2/health/live", "/v2/health/ready"})
GRPC_EXEMPT_PREFIX = "/grpc.health.v1.Health/"


def load_api_keys(cfg: ServiceConfig) -> list[bytes]:
    """SHA-256 digests of the accepted keys (empty: authentication is off)."""
    keys = [k.strip() for k in cfg.api_keys.split(",") if k.strip()]
    if cfg.api_keys_file:
        for line in Path(cfg.api_keys_file).read_text().splitlines():
            line = line.split("#", 1)[0].strip()
            if line:
                keys.append(line)
    return [hashlib.sha256(k.encode()).digest() for k in keys]


def _presented(api_key: str | None, authorization: str | None) -> str | None:
    if api_key:
        return api_key
    if authorization and authorization[:7].lower() == "bearer ":
        return authorization[7:].strip()
    return None


def key_ok(digests: list[bytes], api_key: str | None, authorization: str | None) -> bool:
    key = _presented(api_key, authorization)
    if key is None:
        return False
    digest = hashlib.sha256(key.encode()).digest()
    ok = False
    for d in digests:  # no early exit: the time does not tell which key matched
        ok |= hmac.compare_digest(d, digest)
    return ok


class ApiKeyInterceptor(grpc.aio.ServerInterceptor):
    """UNAUTHENTICATED (counted and logged) for calls without an accepted key; health exempt."""

    def __init__(self, digests: list[bytes], metrics: Any) -> None:
        self.digests = digests
        self.metrics = metrics

    async def intercept_service(self, continuation: Any, details: Any) -> Any:
        handler = await continuation(details)
        method = details.method or ""
        if handler is None or method.startswith(GRPC_EXEMPT_PREFIX):
            return handler
        meta = {k.lower(): v for k, v in (details.invocation_metadata or ()) if isinstance(v, str)}
        if key_ok(self.digests, meta.get(API_KEY_HEADER), meta.get("authorization")):
            return handler
        protocol = "grpc-stream" if handler.request_streaming else "grpc"
        self.metrics.requests.labels(protocol, "UNAUTHENTICATED").inc()
        log_request(
            protocol="grpc",
            method=method.rsplit("/", 1)[-1],
            request_id=meta.get("x-request-id", ""),
            code="UNAUTHENTICATED",
            seconds=0.0,
            segments=0,
            error="missing or unknown API key",
        )
        return _refusing(handler)


def _refusing(handler: Any) -> Any:
    """A handler of the same kind as `handler` that answers UNAUTHENTICATED at once."""
    message = f"missing or unknown API key (send it as {API_KEY_HEADER} or authorization: Bearer)"

    async def unary(request: Any, context: grpc.aio.ServicerContext) -> Any:
        await context.abort(grpc.StatusCode.UNAUTHENTICATED, message)

    async def streaming(request: Any, context: grpc.aio.ServicerContext) -> Any:
        await context.abort(grpc.StatusCode.UNAUTHENTICATED, message)
        yield  # pragma: no cover - makes this an async generator

    kinds = {
        (False, False): grpc.unary_unary_rpc_method_handler,
        (True, False): grpc.stream_unary_rpc_method_handler,
        (False, True): grpc.unary_stream_rpc_method_handler,
        (True, True): grpc.stream_stream_rpc_method_handler,
    }
    make = kinds[(handler.request_streaming, handler.response_streaming)]
    fn = streaming if handler.response_streaming else unary
    return make(fn, request_deserializer=None, response_serializer=handler.response_serializer)


def grpc_credentials(cfg: ServiceConfig) -> grpc.ServerCredentials | None:
    """TLS (and with tls_client_ca, required client certificates) for the gRPC port; None = plain."""
    if not cfg.tls_cert:
        return None
    pair = (Path(cfg.tls_key).read_bytes(), Path(cfg.tls_cert).read_bytes())
    ca = Path(cfg.tls_client_ca).read_bytes() if cfg.tls_client_ca else None
    return grpc.ssl_server_credentials([pair], root_certificates=ca, require_client_auth=ca is not None)


def uvicorn_tls(cfg: ServiceConfig) -> dict[str, Any]:
    """uvicorn.Config keywords for TLS (and mutual TLS) on the HTTP port; {} = plain."""
    if not cfg.tls_cert:
        return {}
    import ssl

    kw: dict[str, Any] = {"ssl_certfile": cfg.tls_cert, "ssl_keyfile": cfg.tls_key}
    if cfg.tls_client_ca:
        kw.update(ssl_ca_certs=cfg.tls_client_ca, ssl_cert_reqs=ssl.CERT_REQUIRED)
    return kw


