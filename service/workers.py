"""`riskscreen serve --workers N`: N server processes sharing the HTTP and gRPC ports.

The parent (a supervisor that serves nothing itself) reserves both ports with SO_REUSEPORT
sockets (so port 0 picks one port for all), makes a temporary Prometheus multiprocess folder
(PROMETHEUS_MULTIPROC_DIR) and starts N workers (`python -m service.workers`, its settings in
an environment variable). Each worker is a whole server (service.server.serve): its own model
session, batcher and event loop, its own HTTP socket and gRPC server bound to the same ports with
SO_REUSEPORT (the kernel spreads new connections over them), and /metrics of any worker reports
the sum over all workers (prometheus_client's MultiProcessCollector over the shared folder).

SIGTERM/SIGINT to the parent: forwarded to every worker, each drains as a single server does;
the parent waits (drain_grace_s plus a margin, then kills), removes the metrics folder and exits.
If a worker exits on its own, the others are stopped too and the parent exits with that
worker's code (restarting is left to the process manager: systemd, Kubernetes, compose). On
Linux a worker also gets SIGTERM when the supervisor dies (PR_SET_PDEATHSIG), so none outlives it.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

from service.config import ServiceConfig, decode_overlap_on, default_intra_op_threads
from service.logs import configure_logging, log_event
from service.sockets import bound_socket

CONFIG_ENV = "RISKSCREEN_WORKER_CONFIG"
INDEX_ENV = "RISKSCREEN_WORKER_INDEX"
MULTIPROC_ENV = "PROMETHEUS_MULTIPROC_DIR"
STOP_MARGIN_S = 15.0  # beyond drain_grace_s before a worker that does not exit is killed
POLL_S = 0.1


def reserve_port(host: str, port: int) -> socket.socket:
    """A bound (not listening) SO_REUSEPORT socket: holds the port number for the workers.

    SO_REUSEPORT would also let this bind beside another server of the same user that uses it
    (a second `serve --workers`), which would then share its connections: a port that already
    accepts connections is refused instead."""
    if port and _accepts(host, port):
        raise OSError(f"cannot bind {host}:{port}: another server is listening there")
    return bound_socket(host, port, reuse_port=True, what="")


def _accepts(host: str, port: int) -> bool:
    target = {"0.0.0.0": "127.0.0.1", "::": "::1", "": "127.0.0.1"}.get(host, host)
    try:
        with socket.create_connection((target, port), timeout=0.5):
            return True
    except OSError:
        return False


def die_with_parent(sig: int = signal.SIGTERM) -> None:
    """(Linux) Have the kernel send `sig` to this process when the thread that started it ends,
    even by SIGKILL: a worker (before exec) when its supervisor dies, a model process when its
    worker does."""
    try:
        import ctypes

        ctypes.CDLL(None, use_errno=True).prctl(1, sig)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass  # not Linux: what is left behind is the process manager's to stop


def config_to_env(cfg: ServiceConfig) -> str:
    return json.dumps(dataclasses.asdict(cfg))


def config_from_env(text: str) -> ServiceConfig:
    data = json.loads(text)
    return ServiceConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in data.items()})


def worker_config(cfg: ServiceConfig, http_port: int, grpc_port: int) -> ServiceConfig:
    """What each of cfg.workers processes runs: one worker on the shared ports, with the settings
    that depend on its share of the cores resolved here (a worker sees workers=1)."""
    n = cfg.workers
    return dataclasses.replace(
        cfg,
        http_port=http_port,
        grpc_port=grpc_port,
        workers=1,
        intra_op_threads=cfg.intra_op_threads or default_intra_op_threads(n),
        decode_overlap="on" if decode_overlap_on(cfg.decode_overlap, n) else "off",
    )


def supervise(cfg: ServiceConfig) -> int:
    """Run cfg.workers worker processes until SIGTERM/SIGINT or one of them exits; the exit code."""
    n = cfg.workers
    reserved = [reserve_port(cfg.host, cfg.http_port), reserve_port(cfg.host, cfg.grpc_port)]
    http_port, grpc_port = (s.getsockname()[1] for s in reserved)
    metrics_dir = tempfile.mkdtemp(prefix="riskscreen-metrics-")
    worker_cfg = worker_config(cfg, http_port, grpc_port)
    env = dict(os.environ)
    env[MULTIPROC_ENV] = metrics_dir
    env[CONFIG_ENV] = config_to_env(worker_cfg)
    root = str(Path(__file__).resolve().parents[1])
    env["PYTHONPATH"] = os.pathsep.join(p for p in (root, env.get("PYTHONPATH", "")) if p)
    stop = threading.Event()

    def on_signal(signum: int, frame: Any) -> None:
        stop.set()

    previous = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGTERM, signal.SIGINT)}
    procs: list[subprocess.Popen] = []
    code = 0
    try:
        for i in range(n):
            worker_env = dict(env, **{INDEX_ENV: str(i)})
            command = [sys.executable, "-m", "service.workers"]
            procs.append(subprocess.Popen(command, env=worker_env, preexec_fn=die_with_parent))
        log_event(
            "supervisor",
            workers=n,
            pids=[p.pid for p in procs],
            host=cfg.host,
            http_port=http_port,
            grpc_port=grpc_port,
            metrics_dir=metrics_dir,
        )
        while not stop.is_set():
            exited = [p for p in procs if p.poll() is not None]
            if exited:
                code = exited[0].returncode or 1
                log_event("worker_exited", pid=exited[0].pid, code=exited[0].returncode)
                break
            stop.wait(POLL_S)
        for p in procs:
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + cfg.drain_grace_s + STOP_MARGIN_S
        for p in procs:
            try:
                p.wait(max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(10)
                code = code or 1
        if code == 0:
            code = next((p.returncode for p in procs if p.returncode not in (0, -signal.SIGTERM)), 0)
        log_event("supervisor_stopped", code=code, worker_codes=[p.returncode for p in procs])
        return code
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        for s in reserved:
            s.close()
        shutil.rmtree(metrics_dir, ignore_errors=True)


def worker_main() -> None:
    """Entry of one worker process (started by `supervise`)."""
    import asyncio

    from service.server import serve

    cfg = config_from_env(os.environ[CONFIG_ENV])
    configure_logging(cfg.log_level, cfg.access_log_flush_ms)
    index = int(os.environ.get(INDEX_ENV, "0"))
    try:
        asyncio.run(serve(cfg, reuse_port=True, worker=index))
    except Exception as exc:  # noqa: BLE001 - reported, then the exit code tells the supervisor
        log_event("worker_failed", worker=index, error=f"{type(exc).__name__}: {exc}")
        sys.exit(2)


if __name__ == "__main__":
    worker_main()
