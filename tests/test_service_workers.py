"""`serve --workers 2` as a real server on loopback: both workers answer on both ports, /metrics
sums over them, SIGTERM stops every process; the HTTP sockets' options."""

from __future__ import annotations

import os
import re
import signal
import time

import grpc
import httpx
import pytest
from service_support import ServerProcess, build_test_model, make_segment

from service.client import pb2, pb2_grpc
from service.convert import dict_to_segment

SMALL = [
    "--max-batch-segments", "4", "--batch-buckets", "1", "--agent-buckets", "8",
    "--polyline-buckets", "16", "--providers", "CPUExecutionProvider", "--intra-op-threads", "1",
    "--drain-grace-s", "5",
]


def _metric(text: str, name: str) -> dict[str, float]:
    """{labels: value} of one metric family in Prometheus text."""
    out = {}
    for line in text.splitlines():
        m = re.match(rf"^{name}(\{{[^}}]*\}})? (\S+)$", line)
        if m:
            out[m.group(1) or ""] = float(m.group(2))
    return out


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # a zombie (exited, not yet reaped by its parent) counts as stopped
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(")")[-1].split()[0] != "Z"
    except FileNotFoundError:
        return False


@pytest.mark.slow
def test_two_workers_share_both_ports_sum_metrics_and_stop_on_sigterm(tmp_path):
    model = build_test_model(tmp_path / "m.onnx")
    server = ServerProcess(["--model", str(model), "--workers", "2", "--http-port", "0", "--grpc-port", "0",
                            *SMALL])
    try:
        sup = server.wait_event("supervisor", 60)
        pids = sup["pids"]
        assert len(pids) == 2
        deadline = time.monotonic() + 180
        while len({e.get("pid") for e in server.events if e.get("event") == "ready"}) < 2:
            assert time.monotonic() < deadline, server.output()[-3000:]
            assert server.proc.poll() is None, server.output()[-3000:]
            time.sleep(0.2)
        http_url = f"http://127.0.0.1:{sup['http_port']}"
        target = f"127.0.0.1:{sup['grpc_port']}"
        listening = [e for e in server.events if e.get("event") == "listening"]
        assert {(e["http_port"], e["grpc_port"]) for e in listening} == {(sup["http_port"], sup["grpc_port"])}

        def per_worker() -> dict[str, float]:
            text = httpx.get(f"{http_url}/metrics", timeout=10).text
            return _metric(text, "riskscreen_worker_segments_scored")

        # gRPC: a fresh connection per call (own subchannel pool); the kernel spreads them
        sent = 0
        for i in range(40):
            with grpc.insecure_channel(target, options=[("grpc.use_local_subchannel_pool", 1)]) as ch:
                stub = pb2_grpc.RiskScorerStub(ch)
                seg = dict_to_segment(pb2, make_segment(f"g{i}", n_agents=2, seed=i))
                reply = stub.Score(pb2.ScoreRequest(segments=[seg]), timeout=30)
                assert reply.results[0].id == f"g{i}"
            sent += 1
            if i >= 9 and sum(v > 0 for v in per_worker().values()) == 2:
                break
        grpc_split = per_worker()
        assert sum(v > 0 for v in grpc_split.values()) == 2, grpc_split  # both workers answered gRPC
        # HTTP: a fresh connection per request
        for i in range(40):
            r = httpx.post(f"{http_url}/score", json=make_segment(f"h{i}", n_agents=2, seed=i), timeout=30)
            assert r.status_code == 200 and r.json()["id"] == f"h{i}"
            sent += 1
            split = per_worker()
            if i >= 9 and all(split[k] > grpc_split[k] for k in grpc_split):
                break
        split = per_worker()
        assert all(split[k] > grpc_split[k] for k in grpc_split), (grpc_split, split)  # both answered HTTP
        text = httpx.get(f"{http_url}/metrics", timeout=10).text
        assert _metric(text, "riskscreen_segments_scored_total") == {"": float(sent)}  # summed over both
        assert sum(split.values()) == sent
        requests = _metric(text, "riskscreen_requests_total")
        http_ok = sum(v for k, v in requests.items() if 'protocol="http"' in k and 'code="200"' in k)
        grpc_ok = sum(v for k, v in requests.items() if 'protocol="grpc"' in k and 'code="OK"' in k)
        assert http_ok + grpc_ok == sent
        assert _metric(text, "riskscreen_ready") == {"": 1.0}

        server.proc.send_signal(signal.SIGTERM)
        assert server.wait_exit(60) == 0
        stopped = time.monotonic() + 10
        while any(_alive(p) for p in pids) and time.monotonic() < stopped:
            time.sleep(0.1)
        assert not any(_alive(p) for p in pids)
        assert not os.path.exists(sup["metrics_dir"])
    finally:
        server.kill()


@pytest.mark.slow
def test_workers_do_not_outlive_a_killed_supervisor(tmp_path):
    model = build_test_model(tmp_path / "m.onnx")
    server = ServerProcess(["--model", str(model), "--workers", "2", "--http-port", "0", "--grpc-port", "0",
                            "--no-warmup", *SMALL])
    pids: list[int] = []
    try:
        pids = server.wait_event("supervisor", 60)["pids"]
        deadline = time.monotonic() + 120
        while len({e.get("pid") for e in server.events if e.get("event") == "ready"}) < 2:
            assert time.monotonic() < deadline and server.proc.poll() is None, server.output()[-3000:]
            time.sleep(0.2)
        server.proc.kill()  # SIGKILL: no chance to forward anything
        server.proc.wait(10)
        gone = time.monotonic() + 30
        while any(_alive(p) for p in pids) and time.monotonic() < gone:
            time.sleep(0.1)
        assert not any(_alive(p) for p in pids)
    finally:
        server.kill()
        for p in pids:
            if _alive(p):
                os.kill(p, signal.SIGKILL)


def test_http_listening_socket_disables_nagle():
    """Accepted connections inherit TCP_NODELAY (else a body waits for the client's delayed ACK)."""
    import socket

    from service.server import _bind

    for reuse in (False, True):
        sock = _bind("127.0.0.1", 0, reuse_port=reuse)
        try:
            assert sock.getsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY) == 1
            sock.setblocking(True)
            peer = socket.create_connection(sock.getsockname())
            conn, _ = sock.accept()
            assert conn.getsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY) == 1
            conn.close()
            peer.close()
        finally:
            sock.close()


def test_a_worker_that_cannot_start_stops_the_supervisor_with_its_code(tmp_path):
    server = ServerProcess(["--model", str(tmp_path / "missing.onnx"), "--workers", "2", "--http-port", "0",
                            "--grpc-port", "0", *SMALL])
    try:
        assert server.wait_exit(120) == 2
        failed = [e for e in server.events if e.get("event") == "worker_failed"]
        assert failed and "missing.onnx" in failed[0]["error"]
        stopped = [e for e in server.events if e.get("event") == "supervisor_stopped"]
        assert stopped and stopped[0]["code"] == 2
    finally:
        server.kill()


def test_workers_refuse_a_port_another_server_listens_on():
    import socket

    from service.workers import reserve_port

    other = socket.socket()
    other.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)  # even one that allows sharing
    other.bind(("127.0.0.1", 0))
    other.listen(1)
    try:
        with pytest.raises(OSError, match="another server is listening"):
            reserve_port("127.0.0.1", other.getsockname()[1])
        free = reserve_port("127.0.0.1", 0)
        assert free.getsockname()[1] > 0
        free.close()
    finally:
        other.close()
