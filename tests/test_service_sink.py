"""`riskscreen serve --sink URL`: results persisted asynchronously, spooled while the database is
down and replayed after, a full disk reported and survived, liveness untouched.

The outage test runs a real server process on loopback against its own PostgreSQL database and,
in the middle of a load, closes that database (ALTER DATABASE ... ALLOW_CONNECTIONS false and
pg_terminate_backend on its sessions: the server itself keeps running for everyone else).
"""

from __future__ import annotations

import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import httpx
import numpy as np
import pytest
import sqlalchemy as sa
from service_support import REPO, ServerProcess, build_test_model, make_segment, server_handle

from risk_labels.config import ConfigError
from store.engine import create_engine

SHA = "c" * 64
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
    return build_test_model(tmp_path_factory.mktemp("sink") / "sink-model.onnx")


def _results(n: int, prefix: str = "DR_S/vehicle_tracks_000") -> list[dict]:
    rng = np.random.default_rng(0)
    return [
        {
            "id": f"{prefix}@{10 * i + 1}",
            "score": float(i),
            "agents": [
                {
                    "id": str(j),
                    "valid": True,
                    "risk": rng.random(30),
                    "trajectories": rng.random((2, 30, 2)),
                    "probabilities": np.array([0.6, 0.4]),
                }
                for j in range(3)
            ],
        }
        for i in range(n)
    ]


def _count(url: str, q: str = "SELECT count(*) FROM windows") -> int:
    engine = create_engine(url)
    try:
        with engine.connect() as conn:
            return int(conn.execute(sa.text(q)).scalar())
    finally:
        engine.dispose()


def _wait(cond, timeout_s: float, what: str, poll_s: float = 0.05):
    deadline = time.monotonic() + timeout_s
    while True:
        value = cond()
        if value:
            return value
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(poll_s)


def _sink_metrics(base: str) -> dict[str, float]:
    out = {}
    for line in httpx.get(base + "/metrics", timeout=10).text.splitlines():
        if line.startswith("riskscreen_sink_rows_total{"):
            outcome = line.split('outcome="', 1)[1].split('"', 1)[0]
            out[outcome] = float(line.rsplit(" ", 1)[1])
        elif line.startswith("riskscreen_sink_") and not line.startswith("riskscreen_sink_rows"):
            name, value = line.rsplit(" ", 1)
            out[name.removeprefix("riskscreen_sink_")] = float(value)
    return out


def _sink(url: str, spool: Path, **kw):
    from service.sink import ResultSink

    return ResultSink(url, model={"sha256": SHA, "path": "m.onnx"}, dt=0.1, spool_dir=spool, **kw).start()


# ---------------------------------------------------------------------------------------------
# the sink on its own
# ---------------------------------------------------------------------------------------------


def test_every_submitted_result_is_written_with_its_agents(db_url, tmp_path):
    sink = _sink(db_url, tmp_path / "spool")
    results = _results(450)
    for i in range(0, 450, 7):
        sink.submit(results[i : i + 7])
    sink.close(60)
    assert sink.counts.written == 450 and sink.counts.dropped == sink.counts.spooled == 0
    assert _count(db_url) == 450
    assert _count(db_url, "SELECT count(*) FROM agent_risk") == 1350
    assert _count(db_url, "SELECT count(*) FROM screen_runs WHERE finished IS NOT NULL") == 1
    # the explanation of a service window: driver = the agent with the largest risk peak
    engine = create_engine(db_url)
    with engine.connect() as conn:
        rec, frame, driver, peak_t = conn.execute(
            sa.text("SELECT recording, start_frame, driver, peak_t_s FROM windows WHERE start_frame = 11")
        ).one()
    engine.dispose()
    agents = results[1]["agents"]
    best = max(range(3), key=lambda j: agents[j]["risk"].max())
    assert (rec, frame, driver) == ("DR_S/vehicle_tracks_000", 11, str(best))
    assert peak_t == pytest.approx(0.1 * (int(np.argmax(agents[best]["risk"])) + 1))


def test_a_closed_database_is_spooled_then_replayed(pg_db, tmp_path):
    url, admin = pg_db
    name = url.rsplit("/", 1)[1]
    admin.execute(f'ALTER DATABASE "{name}" ALLOW_CONNECTIONS false')
    sink = _sink(url, tmp_path / "spool")
    sink.submit(_results(1500))
    _wait(lambda: sink.counts.spooled == 1500, 60, "1500 results spooled")
    assert sink.status()["state"] == "spooling" and "not currently accepting connections" in sink.last_error
    assert list((tmp_path / "spool").glob("*.jsonl"))
    admin.execute(f'ALTER DATABASE "{name}" ALLOW_CONNECTIONS true')
    more = _results(4000, prefix="DR_S/vehicle_tracks_001")
    deadline, sent = time.monotonic() + 120, 0
    # results keep coming while the spool is replayed: it must still empty (new ones go straight in)
    while not (sink.state == "writing" and sink.status()["spooled_pending"] == 0):
        assert time.monotonic() < deadline and sent < len(more), (
            f"spool not replayed under load: {sink.status()}"
        )
        sink.submit(more[sent : sent + 10])
        sent += 10
        time.sleep(0.01)
    spooled = sink.counts.spooled
    for _ in range(30):  # and once recovered, nothing more is spooled
        sink.submit(more[sent : sent + 10])
        sent += 10
        time.sleep(0.01)
    sink.close(60)
    assert sink.counts.spooled == spooled == sink.counts.replayed and sink.counts.dropped == 0
    assert sink.counts.written + sink.counts.replayed == 1500 + sent
    assert _count(url) == 1500 + sent
    assert not list((tmp_path / "spool").glob("*.jsonl"))


def test_a_spool_left_by_a_previous_server_is_replayed_at_start(tmp_path):
    from service.sink import Spool

    spool = Spool(tmp_path / "spool")
    import orjson

    from store.rows import result_rows
    from store.writer import check_rows

    lines = []
    for res in _results(30):
        row, ags = result_rows(res, 0.1)
        rows, agents = check_rows([row], [ags])
        lines.append(orjson.dumps({"row": rows[0], "agents": agents[0]}, option=orjson.OPT_SERIALIZE_NUMPY))
    spool.append(lines[:20] + [b'{"row": {"recording": "half a line'] + lines[20:])
    spool.rotate()
    url = f"sqlite:///{tmp_path / 'db.sqlite'}"
    sink = _sink(url, tmp_path / "spool")
    _wait(lambda: sink.counts.replayed == 30, 30, "the old spool replayed")
    sink.close(10)
    assert _count(url) == 30 and sink.counts.dropped == 1  # the torn line is counted, not fatal
    assert "unreadable" in sink.last_error


def test_a_full_queue_drops_and_counts_instead_of_blocking(tmp_path):
    from service.sink import ResultSink

    sink = ResultSink(
        f"sqlite:///{tmp_path / 'q.db'}",
        model={"sha256": SHA},
        dt=0.1,
        spool_dir=tmp_path / "s",
        queue_segments=5,
    )  # not started: nothing takes from the queue
    t0 = time.perf_counter()
    sink.submit(_results(12))
    assert time.perf_counter() - t0 < 5  # returned at once (generous bound: never a blocking put)
    assert sink.counts.dropped == 7 and "queue full" in sink.last_error


def test_full_disk_while_spooling_is_a_clear_error_and_the_service_keeps_serving(model_path, tmp_path):
    with server_handle(
        model_path,
        sink="postgresql+psycopg://postgres@127.0.0.1:1/none",
        sink_spool=str(tmp_path / "spool"),
        warmup=False,
    ) as srv:
        srv.core.sink.spool._open = lambda _path: open("/dev/full", "ab")  # noqa: SIM115 - ENOSPC on write
        with httpx.Client(base_url=srv.http_url, timeout=30) as client:
            for i in range(5):
                r = client.post("/score", json=[make_segment(f"seg-{i}-{j}", seed=j) for j in range(3)])
                assert r.status_code == 200
            _wait(lambda: srv.core.sink.counts.dropped == 15, 30, "15 results dropped")
            ready = client.get("/v2/health/ready")
            assert ready.status_code == 200
            sink = ready.json()["sink"]
            assert sink["state"] == "dropping" and sink["dropped"] == 15
            assert "last_error" not in sink and "database" not in sink  # paths stay in the log
            last_error = srv.core.sink.status()["last_error"]
            assert "No space left on device" in last_error and "cannot write" in last_error
            assert "refused" in last_error.lower()  # and why it had to spool
            assert client.get("/v2/health/live").status_code == 200
            assert _sink_metrics(srv.http_url)["dropped"] == 15
            assert client.post("/score", json=make_segment("still-serving")).status_code == 200


# ---------------------------------------------------------------------------------------------
# configuration and imports
# ---------------------------------------------------------------------------------------------


def test_bad_sink_settings_are_refused_at_start(tmp_path, model_path):
    from service.config import load_service_config

    with pytest.raises(ConfigError, match="sink: .*unsupported database 'mysql'"):
        load_service_config(overrides={"sink": "mysql://root@localhost/x"}, environ={})
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    res = subprocess.run(
        [
            sys.executable,
            "-m",
            "service",
            "serve",
            "--model",
            str(model_path),
            "--sink",
            f"sqlite:///{tmp_path / 'x.db'}",
            "--sink-spool",
            str(blocker / "spool"),
            *SMALL,
        ],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=120,
        env=dict(os.environ, PYTHONPATH=str(REPO)),
    )
    assert res.returncode == 2 and "sink spool folder" in res.stderr and "Traceback" not in res.stderr


def test_the_service_imports_no_database_library_without_a_sink():
    code = (
        "import sys, service.server, service.http_app, service.core, service.sink, service.cli; "
        "bad = [m for m in sys.modules if m.split('.')[0] in ('sqlalchemy', 'psycopg', 'alembic', 'store')]; "
        "assert not bad, bad"
    )
    subprocess.run([sys.executable, "-c", code], check=True, cwd=REPO)
    # and with one, what the sink loads stays within the service's rules: no torch, training or pandas
    code = (
        "import sys, service.sink, store.writer, store.migrate, store.engine, store.rows, store.pgbinary; "
        "bad = [m for m in sys.modules if m.split('.')[0] in ('torch', 'training', 'pandas')]; "
        "assert not bad, bad"
    )
    subprocess.run([sys.executable, "-c", code], check=True, cwd=REPO)


# ---------------------------------------------------------------------------------------------
# the bar: the database goes away in the middle of a load on a real server
# ---------------------------------------------------------------------------------------------


def test_database_outage_during_load_loses_nothing(model_path, pg_db, tmp_path):
    from service.client import GrpcClient

    url, admin = pg_db
    name = url.rsplit("/", 1)[1]
    server = ServerProcess(
        ["--model", str(model_path), "--sink", url, "--sink-spool", str(tmp_path / "spool"), *SMALL]
    )
    sent: list[str] = []
    statuses: list[int] = []
    phase = {"requests": 0}
    try:
        server.wait_ready(timeout_s=180)

        def load() -> None:
            with httpx.Client(base_url=server.http_url, timeout=60) as client:
                for i in range(60):
                    ids = [f"DR_LOAD/vehicle_tracks_{i:03d}@{10 * j + 1}" for j in range(5)]
                    r = client.post("/score", json=[make_segment(s, seed=j) for j, s in enumerate(ids)])
                    statuses.append(r.status_code)
                    sent.extend(ids)
                    phase["requests"] = i + 1
                    time.sleep(0.02)

        worker = threading.Thread(target=load)
        worker.start()
        _wait(lambda: phase["requests"] >= 15, 120, "the first part of the load")
        admin.execute(f'ALTER DATABASE "{name}" ALLOW_CONNECTIONS false')
        admin.execute("SELECT pg_terminate_backend(pid) FROM pg_stat_activity WHERE datname = %s", (name,))
        _wait(lambda: _sink_metrics(server.http_url).get("spooled", 0) > 0, 120, "results spooled")
        ready = httpx.get(server.http_url + "/v2/health/ready", timeout=10)
        assert ready.status_code == 200 and ready.json()["sink"]["state"] in ("spooling", "replaying")
        assert httpx.get(server.http_url + "/v2/health/live", timeout=10).status_code == 200
        with GrpcClient(server.grpc_target) as grpc_client:  # the other protocol lands too
            grpc_ids = [f"DR_LOAD/grpc@{k}" for k in range(3)]
            for k, sid in enumerate(grpc_ids):
                assert grpc_client.score(make_segment(sid, seed=k))["id"] == sid
        _wait(lambda: phase["requests"] >= 45, 120, "more load while the database is closed")
        admin.execute(f'ALTER DATABASE "{name}" ALLOW_CONNECTIONS true')
        worker.join(180)
        assert not worker.is_alive() and statuses == [200] * 60  # scoring never failed or waited on it

        def drained() -> dict | None:
            m = _sink_metrics(server.http_url)
            done = (
                m.get("queue_depth") == 0
                and m.get("spool_rows") == 0
                and m.get("replayed") == m.get("spooled")
            )
            return m if done and m["written"] + m["replayed"] == len(sent) + len(grpc_ids) else None

        m = _wait(drained, 120, "every result in the database", poll_s=0.2)
        assert m["spooled"] > 0 and m["dropped"] == 0 and m["database_up"] == 1
    finally:
        server.kill()
    engine = create_engine(url)
    with engine.connect() as conn:
        stored = [
            r[0] + "@" + str(r[1])
            for r in conn.execute(sa.text("SELECT recording, start_frame FROM windows"))
        ]
        agents = conn.execute(sa.text("SELECT count(*) FROM agent_risk")).scalar()
    engine.dispose()
    expected = set(sent) | {"DR_LOAD/grpc@0", "DR_LOAD/grpc@1", "DR_LOAD/grpc@2"}
    assert len(stored) == len(set(stored)) == len(expected) and set(stored) == expected
    assert agents == 3 * len(expected)
