"""ServiceConfig: every knob of `riskscreen serve`, with defaults here, env vars and CLI on top.

Precedence (lowest first): the defaults below, a TOML file (`--config`), environment variables
`RISKSCREEN_<FIELD>` (e.g. RISKSCREEN_HTTP_PORT=8080), then command-line options. Each field's
help text lives in its metadata so the CLI, the env-var table in docs/SERVICE.md and `--help`
cannot drift apart.
"""

from __future__ import annotations

import dataclasses
import functools
import os
import typing
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from risk_labels.config import ConfigError, load_config

REPO_ROOT = Path(__file__).resolve().parents[1]
BUNDLED_MODEL_PATH = REPO_ROOT / "model" / "bundled" / "riskscreen-small.onnx"
"""The model `riskscreen serve` serves when no --model is given (the one place for this path)."""

ENV_PREFIX = "RISKSCREEN_"
AUTO_ON_OFF = ("auto", "on", "off")  # the values of io_binding and decode_overlap


def _knob(default: Any, help: str, **kw: Any) -> Any:
    if isinstance(default, list | tuple | dict):
        return dataclasses.field(default_factory=lambda: default, metadata={"help": help, **kw})
    return dataclasses.field(default=default, metadata={"help": help, **kw})


@dataclasses.dataclass(frozen=True)
class ServiceConfig:
    """Everything the scoring service can tune (units in the help texts)."""

    model: str = _knob(str(BUNDLED_MODEL_PATH), "ONNX model file to serve (default: the bundled model)")
    maps: str = _knob(
        "", "folder of Lanelet2 .osm maps loaded at start; segments may then name one by map_id"
    )
    host: str = _knob("127.0.0.1", "address both servers bind (0.0.0.0 in the container)")
    http_port: int = _knob(8000, "HTTP port (0 = pick a free one)")
    grpc_port: int = _knob(50051, "gRPC port (0 = pick a free one)")
    workers: int = _knob(
        1, "server processes sharing both ports (SO_REUSEPORT), each with its own model session; "
        "/metrics sums over them"
    )
    max_batch_segments: int = _knob(64, "most segments in one model call")
    max_batch_agents: int = _knob(
        1024, "most agent rows (segments x padded agents, a batch's estimated cost) in one model call"
    )
    max_queue_delay_ms: float = _knob(2.0, "ms the batcher waits after the first queued segment for more")
    half_backlog: bool = _knob(
        False, "take about half of a backlog that queued while the model was busy (double buffering; "
        "off: all of it, within the batch limits)"
    )
    model_process: bool = _knob(
        False, "build features and run onnxruntime in a child process of each worker, off the event "
        "loop's GIL, decoding in the worker meanwhile (in the child too while the worker's decoding "
        "is behind): one worker then uses two cores (on a machine with one core per worker, leave it off)"
    )
    decode_overlap: str = _knob(
        "auto", "decode a batch on a second thread while the next batch computes: auto (on when a "
        "worker has at least two cores: cores / workers >= 2), on, off (the model thread decodes each "
        "batch before computing the next); --model-process has its own two stages",
    )
    whole_batches: bool = _knob(
        False, "with --model-process, take all that is queued in one batch (within the limits) even "
        "while no batch is being decoded; off: halves of at least 8 segments then, so that one half "
        "computes while the other is decoded (with every client in one batch the two processes ran "
        "in turn)"
    )
    max_queue_segments: int = _knob(1024, "bounded queue: segments waiting beyond this are refused (503)")
    default_deadline_ms: float = _knob(
        30000.0, "ms a request may wait in the queue when it names no deadline"
    )
    max_segments_per_request: int = _knob(256, "most segments in one HTTP request or one unary gRPC call")
    max_agents_per_segment: int = _knob(0, "agents per segment; 0 = the model's own limit (feature config)")
    max_polylines_per_segment: int = _knob(
        1024, "map polylines a segment may send (cropped to the model's M)"
    )
    max_points_per_polyline: int = _knob(1024, "points per sent polyline")
    max_payload_bytes: int = _knob(8 * 1024 * 1024, "largest HTTP body or gRPC message accepted, bytes")
    max_stream_in_flight: int = _knob(256, "segments of one gRPC stream being scored at once (backpressure)")
    agent_buckets: tuple[int, ...] = _knob(
        (8, 12, 16, 24, 32), "padded agent counts N (the model's max is added)"
    )
    polyline_buckets: tuple[int, ...] = _knob((16, 64), "padded polyline counts M (the model's max is added)")
    batch_buckets: tuple[int, ...] = _knob(
        (1, 2, 4, 8, 16, 32), "batch sizes B a batch is cut to (max_batch_segments is added)"
    )
    top_k: int = _knob(6, "futures returned per agent (at most the model's K)")
    providers: tuple[str, ...] = _knob(
        ("CUDAExecutionProvider", "CPUExecutionProvider"),
        "onnxruntime providers in order of preference; the first available one is used",
    )
    intra_op_threads: int = _knob(
        0, "onnxruntime intra-op threads per worker (0 = the cores less one, left to the event loop; "
        "with --workers N, the cores / N)"
    )
    intra_op_spinning: bool = _knob(
        False, "let onnxruntime's intra-op threads spin-wait between operators (off: they sleep, leaving "
        "the CPU to the event loop; spinning is faster only on otherwise idle cores)"
    )
    io_binding: str = _knob(
        "auto", "bind model inputs and outputs through onnxruntime IO binding: auto (on with a GPU "
        "provider, off on the CPU, where it gains nothing), on, off"
    )
    warmup: bool = _knob(True, "run every shape bucket once before reporting ready")
    drain_grace_s: float = _knob(
        20.0, "s after SIGTERM to answer queued work before exiting anyway (idle streams end at once)"
    )
    retry_after_s: int = _knob(
        1, "Retry-After seconds of 503 answers that have no measured wait (draining, before the first batch)"
    )
    log_level: str = _knob("info", "log level (debug, info, warning, error)")
    access_log_flush_ms: float = _knob(
        200.0, "request log lines are written in bursts, at most this many ms apart (0 = each at once; "
        "other lines are always written at once)"
    )
    sink: str = _knob("", "database URL every scored segment is written to (sqlite:///PATH or "
                      "postgresql+psycopg://USER@HOST/DB); empty = no sink")
    sink_spool: str = _knob("", "folder where the sink keeps results while its database is down "
                            "(default: <tmp>/riskscreen-spool)")
    sink_queue_segments: int = _knob(10000, "results the sink buffers in memory; more are dropped (counted)")
    api_keys_file: str = _knob(
        "", "file of accepted API keys, one per line (# comments); with it or api_keys set, every "
        "request but health needs one (x-api-key or Authorization: Bearer)"
    )
    api_keys: str = _knob("", "accepted API keys, comma-separated (prefer api_keys_file); empty = none")
    tls_cert: str = _knob("", "PEM certificate (chain) for TLS on both ports; empty = plain text")
    tls_key: str = _knob("", "PEM private key of tls_cert")
    tls_client_ca: str = _knob(
        "", "PEM CA bundle: with it, clients must present a certificate it signed (mutual TLS, both ports)"
    )

    def __post_init__(self) -> None:
        positive = (
            "workers",
            "max_batch_segments",
            "max_batch_agents",
            "max_queue_segments",
            "max_segments_per_request",
            "max_polylines_per_segment",
            "max_points_per_polyline",
            "max_payload_bytes",
            "max_stream_in_flight",
            "top_k",
            "sink_queue_segments",
        )
        for name in positive:
            if getattr(self, name) <= 0:
                raise ConfigError(f"{name} must be > 0, got {getattr(self, name)}")
        for name in ("max_queue_delay_ms", "default_deadline_ms", "drain_grace_s", "access_log_flush_ms"):
            if getattr(self, name) < 0:
                raise ConfigError(f"{name} must be >= 0, got {getattr(self, name)}")
        for name in ("http_port", "grpc_port"):
            if not 0 <= getattr(self, name) <= 65535:
                raise ConfigError(f"{name} must be a port number 0..65535, got {getattr(self, name)}")
        for name in ("agent_buckets", "polyline_buckets", "batch_buckets"):
            if any(b <= 0 for b in getattr(self, name)):
                raise ConfigError(f"{name} must hold positive sizes, got {getattr(self, name)}")
        if not self.providers:
            raise ConfigError("providers must name at least one onnxruntime execution provider")
        for name in ("io_binding", "decode_overlap"):
            if getattr(self, name) not in AUTO_ON_OFF:
                choices = ", ".join(AUTO_ON_OFF)
                raise ConfigError(f"{name} must be one of {choices}, got {getattr(self, name)!r}")
        if bool(self.tls_cert) != bool(self.tls_key):
            raise ConfigError("tls_cert and tls_key must be given together")
        if self.tls_client_ca and not self.tls_cert:
            raise ConfigError("tls_client_ca (mutual TLS) needs tls_cert and tls_key")
        for name in ("tls_cert", "tls_key", "tls_client_ca", "api_keys_file"):
            if getattr(self, name) and not os.path.isfile(getattr(self, name)):
                raise ConfigError(f"{name}: no such file {getattr(self, name)!r}")
        if self.sink:
            from service.sink import check_url  # sqlalchemy only when a sink is configured

            check_url(self.sink)


def knob_names() -> list[str]:
    return [f.name for f in dataclasses.fields(ServiceConfig)]


def knob_help(name: str) -> str:
    field = {f.name: f for f in dataclasses.fields(ServiceConfig)}[name]
    return field.metadata["help"]


def env_var(name: str) -> str:
    return ENV_PREFIX + name.upper()


@functools.cache
def _knob_types() -> dict[str, Any]:
    # resolving the hints costs about 1 ms, and every CLI start asks once per knob
    return typing.get_type_hints(ServiceConfig)


def knob_type(name: str) -> Any:
    return _knob_types()[name]


def parse_knob(name: str, text: str) -> Any:
    """A knob's value from its text form (env vars, CLI): ints, floats, booleans, comma lists."""
    kind = knob_type(name)
    try:
        if kind is bool:
            low = text.strip().lower()
            if low in ("1", "true", "yes", "on"):
                return True
            if low in ("0", "false", "no", "off"):
                return False
            raise ValueError("expected true/false")
        if kind is int:
            return int(text)
        if kind is float:
            return float(text)
        if typing.get_origin(kind) is tuple:
            inner = typing.get_args(kind)[0]
            return tuple(inner(p.strip()) for p in text.split(",") if p.strip())
        return text
    except ValueError as exc:
        raise ConfigError(f"{name}: cannot read {text!r} ({exc})") from None


def load_service_config(
    toml_path: str | Path | None = None,
    overrides: Mapping[str, Any] | None = None,
    environ: Mapping[str, str] | None = None,
) -> ServiceConfig:
    """Defaults <- TOML file <- RISKSCREEN_* environment <- `overrides` (CLI; None values ignored)."""
    environ = os.environ if environ is None else environ
    merged: dict[str, Any] = {}
    for name in knob_names():
        if env_var(name) in environ:
            merged[name] = parse_knob(name, environ[env_var(name)])
    for name, value in (overrides or {}).items():
        if value is None:
            continue
        if name not in knob_names():
            raise ConfigError(f"unknown service setting {name!r}")
        merged[name] = parse_knob(name, value) if isinstance(value, str) else value
    return load_config(ServiceConfig, toml_path, merged)


def _default_text(name: str) -> str:
    field = {f.name: f for f in dataclasses.fields(ServiceConfig)}[name]
    value = field.default_factory() if field.default is dataclasses.MISSING else field.default  # type: ignore[misc]
    if isinstance(value, tuple | list):
        return ",".join(str(v) for v in value)
    text = str(value)
    root = str(REPO_ROOT) + os.sep
    return text[len(root) :] if text.startswith(root) else text


def settings_table() -> str:
    """The settings table of docs/SERVICE.md, from the knobs themselves (a test keeps them equal).

    Print it with `python -c "from service.config import settings_table; print(settings_table())"`."""
    rows = ["| option | env var | default | meaning |", "|---|---|---|---|"]
    for name in knob_names():
        flag = "--" + name.replace("_", "-")
        rows.append(f"| `{flag}` | `{env_var(name)}` | `{_default_text(name)}` | {knob_help(name)} |")
    return "\n".join(rows)


def usable_cores() -> int:
    """The cores this process may run on (its CPU affinity: a container's cpuset, `taskset`), which
    os.cpu_count() ignores; the per-worker defaults below split these."""
    try:
        return len(os.sched_getaffinity(0)) or 1
    except AttributeError:  # no sched_getaffinity (macOS)
        return os.cpu_count() or 1


def decode_overlap_on(setting: str, workers: int, cores: int | None = None) -> bool:
    """Whether a worker decodes on a second thread (--decode-overlap). auto: when it has two cores
    or more. Decoding is Python (GIL-bound) and onnxruntime is not, so the next batch's network
    runs while this one is decoded, on the core the event loop leaves; a worker with one core has
    no such core and pays the thread hops (docs/SERVICE.md, "Fifteenth pass")."""
    if setting != "auto":
        return setting == "on"
    cores = cores or usable_cores()
    return cores // max(1, workers) >= 2


def default_intra_op_threads(workers: int, cores: int | None = None) -> int:
    """onnxruntime threads per worker when --intra-op-threads is 0. One worker leaves a core to its
    event loop (on 2 cores one thread: the second one mostly waited for the event loop's core, and
    every parallel operator waited for it; docs/SERVICE.md, "Session options"); N workers split
    the cores."""
    cores = cores or usable_cores()
    return max(1, cores - 1) if workers <= 1 else max(1, cores // workers)
