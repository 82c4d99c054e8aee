"""Server lifecycle: HTTP (uvicorn) and gRPC in one process on one event loop.

Start: load the model and maps, bind both ports (live at once), warm every shape bucket, then
report ready. SIGTERM/SIGINT (or `ServerHandle.stop()`): readiness false and gRPC health
NOT_SERVING at once, new work refused (503 / UNAVAILABLE), everything queued is scored and
answered; then open streams send what they owe and end UNAVAILABLE, other open gRPC calls get
FINAL_SEND_GRACE_S, and both servers stop. Past `drain_grace_s` whatever is left is answered
UNAVAILABLE and the process exits anyway.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import gc
import os
import signal
import socket
import threading
import time
from typing import Any

import uvicorn

from service.config import ServiceConfig, default_intra_op_threads
from service.logs import configure_logging, log_event
from service.metrics import Metrics
from service.security import uvicorn_tls
from service.sockets import bound_socket

STOP_POLL_S = 0.02
FINAL_SEND_GRACE_S = 2.0
"""After the queue is drained and streams were told to end: time for open gRPC calls to send
their last message; then the rest (e.g. health Watch streams) is cancelled."""


class _Uvicorn(uvicorn.Server):
    """uvicorn without its own signal handling: our lifecycle owns SIGTERM (drain first)."""

    @contextlib.contextmanager
    def capture_signals(self):
        yield


@dataclasses.dataclass
class Running:
    """What a started server exposes (ports chosen, the core, a way to stop it)."""

    http_port: int
    grpc_port: int
    core: Any
    stop: asyncio.Event
    done: asyncio.Event


def _bind(host: str, port: int, reuse_port: bool = False) -> socket.socket:
    """The HTTP listening socket; with `reuse_port` (a --workers worker) SO_REUSEPORT, so that
    every worker has its own socket on the same port and the kernel spreads connections."""
    sock = bound_socket(host, port, reuse_port=reuse_port, what="the HTTP port ")
    # accepted connections inherit it: without, a response's body waits behind its headers for the
    # client's delayed ACK (Nagle), ~40 ms per request on a keep-alive connection
    sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    sock.listen(2048)
    sock.setblocking(False)
    return sock


def _warm_up(runtime: Any, model_process: Any, warm: bool) -> None:
    """Before ready: start the model process if there is one (it opens and warms its own
    session), and with `warm` run every shape bucket and compiled loop once: the model's (with
    a model process, this worker's session for batches of one only), the gRPC reader's, the
    JSON body reader's and the JSON body scan's."""
    from service import precompile

    if model_process is not None:
        model_process.start()
        runtime.num_modes = model_process.num_modes
        if warm:  # this worker decodes what its model process computes, and scores lone segments
            runtime.warm_up(batch_sizes=(1,))
    elif warm:
        runtime.warm_up()
    if warm:  # the model's loops ran in runtime.warm_up
        precompile.compile_readers()


def runtime_options(cfg: ServiceConfig) -> dict[str, Any]:
    """service.runtime.ModelRuntime's arguments for this configuration (the server's and its model
    process's)."""
    return {
        "path": cfg.model,
        "providers": cfg.providers,
        "intra_op_threads": cfg.intra_op_threads or default_intra_op_threads(1),
        "intra_op_spinning": cfg.intra_op_spinning,
        "io_binding": cfg.io_binding,
        "max_batch_segments": cfg.max_batch_segments,
        "batch_buckets": cfg.batch_buckets,
        "agent_buckets": cfg.agent_buckets,
        "polyline_buckets": cfg.polyline_buckets,
        "max_agents": cfg.max_agents_per_segment,
    }


def freeze_startup_heap() -> None:
    """Move everything alive after start-up (modules, numba's and onnxruntime's Python objects, the
    app) out of the garbage collector's sight, so that its full collections scan only what requests
    create. Without it, each full collection walked the whole start-up heap: 16 pauses of 86 ms
    (median; 96 ms max) in 3 x 14 s of load, the cause of HTTP JSON's p99 (its parsed bodies are
    many small objects, so it triggers collections; protobuf messages are not tracked). Objects of
    start-up are long-lived anyway; gc.freeze is the documented way to keep them out."""
    gc.collect()
    gc.freeze()


async def serve(
    cfg: ServiceConfig,
    on_started: Any = None,
    install_signals: bool = True,
    reuse_port: bool = False,
    worker: int | None = None,
) -> None:
    """Run until stopped (signal or `Running.stop.set()`); `on_started(Running)` once ports are bound.

    `reuse_port` and `worker` (its index, logged with its pid): one of `--workers N` processes
    sharing the ports (service/workers.py)."""
    from service.core import ScoringCore, load_maps
    from service.grpc_server import create_grpc_server, set_serving
    from service.http_app import create_app
    from service.model_process import WHERE_DECODED, ModelProcess
    from service.runtime import ModelRuntime

    loop = asyncio.get_running_loop()
    metrics = Metrics()
    options = runtime_options(cfg)
    runtime = ModelRuntime(**options)  # checks the file and reads its metadata
    model_process = None
    if cfg.model_process:  # the child runs the batches; this worker's session the lone segments
        decoded = {where: metrics.model_process_decoded.labels(where=where) for where in WHERE_DECODED}
        model_process = ModelProcess(
            options, warm=cfg.warmup, on_restart=metrics.model_process_restarts.inc,
            on_decoded=lambda where: decoded[where].inc(),  # per batch: label children bound once
        )
    maps = load_maps(cfg.maps)
    metrics.model_info.labels(runtime.name, runtime.version, runtime.sha256, runtime.provider).set(1)
    scorer = None if model_process is None else model_process.scorer(runtime)
    core = ScoringCore(cfg, runtime, metrics, maps, scorer=scorer)
    from service.sink import open_sink

    core.sink = open_sink(cfg, metrics, runtime)  # None without --sink
    core.batcher.start()
    metrics.ready.set(0)

    ident = {} if worker is None else {"worker": worker, "pid": os.getpid()}
    http_sock = _bind(cfg.host, cfg.http_port, reuse_port)
    http_port = http_sock.getsockname()[1]
    ucfg = uvicorn.Config(
        create_app(core),
        log_config=None,
        access_log=False,
        lifespan="off",
        timeout_graceful_shutdown=max(1, int(cfg.drain_grace_s)),
        log_level="warning",
        **uvicorn_tls(cfg),
    )
    http = _Uvicorn(ucfg)
    grpc_server, grpc_port, health_servicer = create_grpc_server(
        core, cfg.host, cfg.grpc_port, reuse_port=reuse_port
    )
    await set_serving(health_servicer, False)
    await grpc_server.start()
    http_task = loop.create_task(http.serve(sockets=[http_sock]), name="riskscreen-http")

    stop, done = asyncio.Event(), asyncio.Event()
    running = Running(http_port, grpc_port, core, stop, done)
    if install_signals and threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGTERM, signal.SIGINT):
            loop.add_signal_handler(sig, stop.set)
    while not http.started and not http_task.done():
        await asyncio.sleep(STOP_POLL_S)
    log_event(
        "listening",
        host=cfg.host,
        http_port=http_port,
        grpc_port=grpc_port,
        tls=bool(cfg.tls_cert),
        mutual_tls=bool(cfg.tls_client_ca),
        api_keys=bool(cfg.api_keys or cfg.api_keys_file),
        **ident,
        **runtime.describe(),
    )
    if cfg.host not in ("127.0.0.1", "::1", "localhost") and not (cfg.api_keys or cfg.api_keys_file):
        log_event("warning_open_bind", host=cfg.host, message="not loopback and no API keys: anyone who "
                  "reaches this address can score (see --api-keys-file, --tls-cert)")
    if on_started is not None:
        on_started(running)

    with metrics.timing_gc():  # riskscreen_gc_pause_seconds, while this server runs
        try:
            if (cfg.warmup or model_process is not None) and not stop.is_set():
                warm = loop.run_in_executor(None, _warm_up, runtime, model_process, cfg.warmup)
                await asyncio.wait({warm, loop.create_task(stop.wait())}, return_when=asyncio.FIRST_COMPLETED)
                if warm.done():
                    warm.result()
            if not stop.is_set():
                freeze_startup_heap()
                core.ready = True
                metrics.ready.set(1)
                await set_serving(health_servicer, True)
                extra = {} if model_process is None else {"model_process_pid": model_process.pid}
                log_event("ready", provider=runtime.provider, modes=runtime.num_modes, **extra, **ident)
            await stop.wait()
        finally:
            await _drain(cfg, core, http, http_task, grpc_server, health_servicer)
            if model_process is not None:  # nothing is queued now: the child may go
                await loop.run_in_executor(None, model_process.close)
            done.set()


async def _drain(
    cfg: ServiceConfig,
    core: Any,
    http: _Uvicorn,
    http_task: asyncio.Task,
    grpc_server: Any,
    health_servicer: Any,
) -> None:
    t0 = time.perf_counter()
    core.ready = False
    core.draining = True
    core.metrics.ready.set(0)
    await health_servicer.enter_graceful_shutdown()
    core.batcher.close()
    queued = core.batcher.depth
    log_event("draining", queued=queued, grace_s=cfg.drain_grace_s)
    complete = await core.batcher.drained(cfg.drain_grace_s)
    if getattr(core, "sink", None) is not None:  # write (or spool) what the sink still holds
        await asyncio.get_running_loop().run_in_executor(None, core.sink.close, max(1.0, cfg.drain_grace_s))
    # every accepted segment is answered now. gRPC first: open streams send the results they owe
    # and end UNAVAILABLE (an idle stream does not hold the exit); unary calls get the rest of
    # the grace period while HTTP still answers 503; then HTTP closes its connections once their
    # responses are written.
    scorer = getattr(grpc_server, "riskscreen_scorer", None)
    if scorer is not None:
        scorer.end_streams()
    # nothing is queued now, so what is still open only needs to send its last message
    left = max(0.5, cfg.drain_grace_s - (time.perf_counter() - t0))
    await grpc_server.stop(grace=min(left, FINAL_SEND_GRACE_S))
    http.should_exit = True
    left = max(0.5, cfg.drain_grace_s - (time.perf_counter() - t0))
    with contextlib.suppress(asyncio.TimeoutError, asyncio.CancelledError):
        await asyncio.wait_for(http_task, timeout=left)
    log_event(
        "stopped",
        drained=complete,
        queued_at_stop=queued,
        seconds=round(time.perf_counter() - t0, 3),
        segments_scored=core.batcher.segments_computed,
    )


class ServerHandle:
    """A server on its own event loop in a background thread (tests, benchmarks, notebooks)."""

    def __init__(self, cfg: ServiceConfig) -> None:
        self.cfg = cfg
        self._running: Running | None = None
        self._started = threading.Event()
        self._error: BaseException | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread = threading.Thread(target=self._main, name="riskscreen-server", daemon=True)

    def _main(self) -> None:
        async def main() -> None:
            self._loop = asyncio.get_running_loop()

            def started(r: Running) -> None:
                self._running = r
                self._started.set()

            await serve(self.cfg, on_started=started, install_signals=False)

        try:
            asyncio.run(main())
        except BaseException as exc:  # noqa: BLE001 - reported to the starting thread
            self._error = exc
        finally:
            self._started.set()

    def start(self, ready_timeout_s: float = 120.0) -> ServerHandle:
        self._thread.start()
        self._started.wait(ready_timeout_s)
        if self._error is not None:
            raise RuntimeError(f"server failed to start: {self._error}") from self._error
        deadline = time.monotonic() + ready_timeout_s
        while not self.core.ready:
            if self._error is not None or not self._thread.is_alive():
                raise RuntimeError(f"server failed while warming up: {self._error}")
            if time.monotonic() > deadline:
                raise TimeoutError("server did not become ready")
            time.sleep(STOP_POLL_S)
        return self

    def _live(self) -> Running:
        """The running server; RuntimeError (not an assert, which -O removes) before start()."""
        if self._running is None or self._loop is None:
            raise RuntimeError("the server is not running (call start() first)")
        return self._running

    @property
    def core(self) -> Any:
        return self._live().core

    @property
    def http_url(self) -> str:
        return f"http://{self.cfg.host}:{self._live().http_port}"

    @property
    def grpc_target(self) -> str:
        return f"{self.cfg.host}:{self._live().grpc_port}"

    def call(self, fn: Any, *args: Any) -> Any:
        """Run `fn(*args)` on the server's loop thread and return its result (for test hooks)."""
        self._live()
        fut: Any = asyncio.run_coroutine_threadsafe(_as_coro(fn, *args), self._loop)
        return fut.result(30)

    def stop(self, timeout_s: float = 60.0) -> None:
        if self._loop is not None and self._running is not None and self._thread.is_alive():
            self._loop.call_soon_threadsafe(self._running.stop.set)
        self._thread.join(timeout_s)

    def __enter__(self) -> ServerHandle:
        return self.start()

    def __exit__(self, *exc: Any) -> None:
        self.stop()


async def _as_coro(fn: Any, *args: Any) -> Any:
    return fn(*args)


def run(cfg: ServiceConfig) -> int:
    """Blocking entry point of `riskscreen serve`; the exit code (with --workers: the supervisor's)."""
    configure_logging(cfg.log_level, cfg.access_log_flush_ms)
    if cfg.workers > 1:
        from service.workers import supervise

        return supervise(cfg)
    asyncio.run(serve(cfg))
    return 0
