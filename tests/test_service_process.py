"""The service as a real process: `python -m service serve`, SIGTERM draining, no torch, CLI errors."""

from __future__ import annotations

import concurrent.futures
import os
import signal
import subprocess
import sys
import textwrap
import time

import grpc
import httpx
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc
from service_support import REPO, OpenStream, ServerProcess, build_test_model, make_segment

from service.client import GrpcClient, HttpClient

SMALL = [
    "--http-port",
    "0",
    "--grpc-port",
    "0",
    "--providers",
    "CPUExecutionProvider",
    "--batch-buckets",
    "1,4",
    "--agent-buckets",
    "8",
    "--polyline-buckets",
    "16",
]


@pytest.fixture(scope="module")
def model_path(tmp_path_factory):
    return build_test_model(tmp_path_factory.mktemp("proc") / "proc-model.onnx")


def _queue_depth(url: str) -> float:
    for line in httpx.get(url + "/metrics", timeout=5).text.splitlines():
        if line.startswith("riskscreen_queue_depth "):
            return float(line.split()[1])
    return -1.0


def test_sigterm_answers_all_queued_work_then_exits(model_path):
    # a long batching delay keeps the work queued; knobs set by env var and by CLI
    server = ServerProcess(
        ["--model", str(model_path), "--max-queue-delay-ms", "4000", *SMALL],
        env={"RISKSCREEN_DRAIN_GRACE_S": "20", "RISKSCREEN_MAX_BATCH_SEGMENTS": "32"},
    )
    try:
        server.wait_ready()
        info = HttpClient(server.http_url).model_info()
        assert (
            info["batching"]["max_queue_delay_ms"] == 4000.0 and info["batching"]["max_batch_segments"] == 32
        )

        pool = concurrent.futures.ThreadPoolExecutor(8)
        http_jobs = [
            pool.submit(
                HttpClient(server.http_url).score, [make_segment(f"h{i}-{j}", seed=j) for j in range(1 + i)]
            )
            for i in range(3)
        ]
        grpc_jobs = [
            pool.submit(GrpcClient(server.grpc_target).score, [make_segment(f"g{i}", seed=i)])
            for i in range(2)
        ]
        # an open stream: two messages before SIGTERM, one after it (answered UNAVAILABLE)
        opened = OpenStream(server.grpc_target)

        opened.put(make_segment("st0"))
        opened.put(make_segment("st1"))
        stream = pool.submit(opened.collect)
        queued = 1 + 2 + 3 + 2 + 2
        end = time.monotonic() + 30
        while _queue_depth(server.http_url) < queued:
            assert time.monotonic() < end, "work never queued"
            time.sleep(0.05)

        # a health watcher (what a load balancer does) sees SERVING now
        channel = grpc.insecure_channel(server.grpc_target)
        watch = health_pb2_grpc.HealthStub(channel).Watch(health_pb2.HealthCheckRequest(service=""))
        assert next(watch).status == health_pb2.HealthCheckResponse.SERVING

        os.kill(server.proc.pid, signal.SIGTERM)
        draining = server.wait_event("draining", 20)
        assert draining["queued"] == queued
        # health NOT_SERVING is pushed to watchers at once (the refusals while draining are
        # checked in-process: tests/test_service_hardening.py, the queue drains too fast here)
        assert next(watch).status == health_pb2.HealthCheckResponse.NOT_SERVING
        for i, job in enumerate(http_jobs):
            assert [r["id"] for r in job.result(30)] == [f"h{i}-{j}" for j in range(1 + i)]
        for i, job in enumerate(grpc_jobs):
            assert job.result(30)[0]["id"] == f"g{i}"
        # the open stream gets what it is owed, then ends UNAVAILABLE (it does not hold the exit)
        streamed, code = stream.result(30)
        assert [r["id"] for r in streamed] == ["st0", "st1"] and not any("error" in r for r in streamed)
        assert code == "UNAVAILABLE"
        opened.close()
        assert server.wait_exit(30) == 0
        channel.close()
        stopped = server.wait_event("stopped", 5)
        assert stopped["drained"] is True and stopped["segments_scored"] == queued
        requests = [e for e in server.events if e.get("event") == "request"]
        assert all(e.get("request_id") for e in requests)
        assert any(e["method"] == "ScoreStream" and e["code"] == "UNAVAILABLE" for e in requests)
        pool.shutdown(wait=False)
    finally:
        server.kill()


TORCH_BLOCKER = textwrap.dedent(
    """
    import importlib.abc, sys

    class BlockTorch(importlib.abc.MetaPathFinder):
        def find_spec(self, name, path=None, target=None):
            if name == "torch" or name.startswith("torch."):
                raise ImportError(f"torch is blocked in this test (imported as {name!r})")
            return None

    sys.meta_path.insert(0, BlockTorch())
    for mod in [m for m in sys.modules if m == "torch" or m.startswith("torch.")]:
        del sys.modules[mod]
    """
)


def _run_without_torch(body: str, timeout_s: float = 120) -> subprocess.CompletedProcess:
    code = TORCH_BLOCKER + textwrap.dedent(body)
    env = dict(os.environ, PYTHONPATH=str(REPO), OMP_NUM_THREADS="1")
    return subprocess.run(
        [sys.executable, "-c", code], cwd=REPO, env=env, capture_output=True, text=True, timeout=timeout_s
    )


def test_sigterm_with_an_open_idle_stream_exits_within_seconds(model_path):
    server = ServerProcess(["--model", str(model_path), *SMALL])  # default drain grace (20 s)
    try:
        server.wait_ready()
        opened = OpenStream(server.grpc_target)

        with concurrent.futures.ThreadPoolExecutor(1) as pool:
            opened.put(make_segment("idle-0"))
            stream = pool.submit(opened.collect)
            end = time.monotonic() + 30
            while _scored(server) < 1:
                assert time.monotonic() < end, "the stream's first message was never scored"
                time.sleep(0.05)
            t0 = time.monotonic()
            os.kill(server.proc.pid, signal.SIGTERM)
            streamed, code = stream.result(15)
            assert server.wait_exit(15) == 0
            assert time.monotonic() - t0 < 8.0  # far below the 20 s grace: nothing was queued
            opened.close()
        assert [r["id"] for r in streamed] == ["idle-0"] and code == "UNAVAILABLE"
    finally:
        server.kill()


def _scored(server: ServerProcess) -> float:
    for line in httpx.get(server.http_url + "/metrics", timeout=5).text.splitlines():
        if line.startswith("riskscreen_segments_scored_total "):
            return float(line.split()[1])
    return 0.0


def test_service_imports_starts_and_scores_without_torch(model_path):
    proc = _run_without_torch(
        f"""
        import sys
        sys.path.insert(0, {str(REPO / "tests")!r})
        import service, service.server, service.cli, service.client, service.http_app, service.grpc_server
        from service.config import load_service_config
        from service.server import ServerHandle
        from service.client import HttpClient, GrpcClient
        from service_support import make_segment
        cfg = load_service_config(overrides=dict(model={str(model_path)!r}, http_port=0, grpc_port=0,
                                  providers=("CPUExecutionProvider",), batch_buckets=(1,),
                                  max_batch_segments=2, agent_buckets=(8,), polyline_buckets=(16,)),
                                  environ={{}})
        with ServerHandle(cfg) as h:
            assert HttpClient(h.http_url).score(make_segment("a"))["id"] == "a"
            assert GrpcClient(h.grpc_target).score([make_segment("b")])[0]["id"] == "b"
        assert "torch" not in sys.modules
        print("TORCH-FREE-OK")
        """
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "TORCH-FREE-OK" in proc.stdout


def test_riskscreen_serve_command_loads_without_torch():
    """`riskscreen serve` goes through riskscreen.cli, which imports every stage's CLI module."""
    proc = _run_without_torch(
        """
        import sys
        from typer.testing import CliRunner
        from riskscreen.cli import app
        result = CliRunner().invoke(app, ["serve", "--help"], env={"COLUMNS": "400"})
        assert result.exit_code == 0, result.output
        assert "--max-batch-segments" in result.output and "RISKSCREEN_MAX_BATCH_SEGMENTS" in result.output
        assert "torch" not in sys.modules
        print("CLI-OK")
        """
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "CLI-OK" in proc.stdout


@pytest.mark.parametrize(
    "args, words",
    [
        (["--model", "/nonexistent/model.onnx"], "does not exist"),
        (["--max-batch-segments", "0"], "max_batch_segments"),
        (["--agent-buckets", "8,x"], "agent_buckets"),
    ],
)
def test_serve_refuses_bad_settings_with_exit_code_2(args, words):
    env = dict(os.environ, PYTHONPATH=str(REPO))
    proc = subprocess.run(
        [sys.executable, "-m", "service", "serve", "--http-port", "0", "--grpc-port", "0", *args],
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 2
    assert words in proc.stderr + proc.stdout


def test_serve_with_no_model_argument_serves_the_bundled_model():
    from service.config import BUNDLED_MODEL_PATH

    if not BUNDLED_MODEL_PATH.is_file():
        pytest.skip(f"bundled model {BUNDLED_MODEL_PATH} not in the repo yet")
    server = ServerProcess(["--http-port", "0", "--grpc-port", "0", "--providers", "CPUExecutionProvider"])
    try:
        server.wait_ready(timeout_s=300)
        with HttpClient(server.http_url) as c:
            info = c.model_info()
            assert "path" not in info and info["name"] == BUNDLED_MODEL_PATH.stem  # no paths in answers
            assert server.wait_event("listening", 5)["path"] == str(BUNDLED_MODEL_PATH)  # the log has it
            result = c.score(make_segment("bundled"))
        assert result["id"] == "bundled" and result["model_version"] == info["version"]
        os.kill(server.proc.pid, signal.SIGTERM)
        assert server.wait_exit(60) == 0
    finally:
        server.kill()
