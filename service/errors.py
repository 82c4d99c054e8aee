"""The service's error table: every refusal or failure that a client is answered with is a
`ServiceError` subclass that carries its HTTP status and its gRPC status code, so HTTP
(`service.http_app`) and gRPC (`service.grpc_server`) answer the same condition the same way.

| error | HTTP | gRPC / JSON `code` | raised by |
|---|---|---|---|
| InputError | 422 | INVALID_ARGUMENT | validation (service.core) |
| PayloadTooLarge | 413 | PAYLOAD_TOO_LARGE | HTTP body over max_payload_bytes |
| WrongContentType | 415 | UNSUPPORTED_MEDIA_TYPE | HTTP body not application/json |
| MessageTooLarge | 413 | RESOURCE_EXHAUSTED | gRPC message over max_payload_bytes |
| QueueFull | 503 + Retry-After | RESOURCE_EXHAUSTED | admission (service.batcher) |
| Draining | 503 + Retry-After | UNAVAILABLE | shutting down (service.batcher) |
| DeadlineExceeded | 504 | DEADLINE_EXCEEDED | deadline passed in the queue |
| ComputeFailed | 500 | INTERNAL | the model call raised |
"""

from __future__ import annotations


class ServiceError(Exception):
    """A condition both protocols answer; subclasses set the class attributes."""

    http_status: int = 500
    code: str = "INTERNAL"  # the gRPC status name; also the `code` of the JSON error body
    rejected_reason: str | None = None  # riskscreen_rejected_requests_total{reason} when refused unqueued
    retry_after_s: float | None = None  # the client may retry after this long (HTTP Retry-After)
    retry_hint: bool = False  # answer HTTP with the configured Retry-After when retry_after_s is None
    detail: list[dict] | None = None  # per-field errors of the JSON error body (InputError's)


class PayloadTooLarge(ServiceError):
    """An HTTP body over max_payload_bytes, refused before parsing."""

    http_status, code, rejected_reason = 413, "PAYLOAD_TOO_LARGE", "payload_too_large"


class WrongContentType(ServiceError):
    """A /score body that is not declared application/json."""

    http_status, code, rejected_reason = 415, "UNSUPPORTED_MEDIA_TYPE", "unsupported_media_type"


class MessageTooLarge(ServiceError):
    """A gRPC message over max_payload_bytes (RESOURCE_EXHAUSTED, per stream message where possible)."""

    http_status, code = 413, "RESOURCE_EXHAUSTED"


class QueueFull(ServiceError):
    """The queue cannot take the request's segments now: it is full, or its estimated wait is
    longer than the request's deadline. `retry_after_s`: the estimated time until the queue is
    answered (None before any measurement)."""

    http_status, code, retry_hint = 503, "RESOURCE_EXHAUSTED", True

    def __init__(self, message: str, retry_after_s: float | None = None) -> None:
        super().__init__(message)
        self.retry_after_s = retry_after_s


class Draining(ServiceError):
    """The server is shutting down and takes no new work."""

    http_status, code, retry_hint = 503, "UNAVAILABLE", True


class DeadlineExceeded(ServiceError):
    """The request's deadline passed before its segment was computed."""

    http_status, code = 504, "DEADLINE_EXCEEDED"


class ComputeFailed(ServiceError):
    """The model call for this segment's batch raised; the message says only that (details are logged)."""

    http_status, code = 500, "INTERNAL"
