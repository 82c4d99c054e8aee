"""`screen --db`, `screen --from-db`, `label --db`, `top`, `db ...` end to end, and the kill test:
a `riskscreen screen --db` process killed (SIGKILL) inside a transaction, then re-run, ends with
every window exactly once (checked against the re-run's own Parquet table).
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import sqlalchemy as sa
from test_screen_cli import _write_recording
from typer.testing import CliRunner

from riskscreen.cli import app
from store.engine import create_engine

REPO = Path(__file__).resolve().parents[1]
runner = CliRunner()

# Runs `riskscreen` with one change: the Nth database transaction of the screen run signals the
# test (a marker file holding its row count) and then hangs with its rows sent but not committed,
# so the SIGKILL lands inside an open transaction.
KILL_INSIDE_TRANSACTION = r"""
import os, sys, time
from pathlib import Path
import store.writer as writer
marker, nth = Path(os.environ["RS_TEST_MARKER"]), int(os.environ["RS_TEST_HANG_AT"])
original, calls = writer.WindowWriter._transaction, [0]
def hang_in_nth(self, rows, agents):
    out = original(self, rows, agents)
    calls[0] += 1
    if calls[0] == nth:
        marker.write_text(str(len(rows)))
        time.sleep(600)
    return out
writer.WindowWriter._transaction = hang_in_nth
from riskscreen.cli import app
app(sys.argv[1:], prog_name="riskscreen")
"""


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    """Two synthetic recordings (34 windows), a tiny model and a window cache already built."""
    from model.export import export_tiny_for_tests

    root = tmp_path_factory.mktemp("storecli")
    first = _write_recording(root / "data" / "DR_TEST_Synthetic")
    shutil.copy(first, first.with_name("vehicle_tracks_001.csv"))
    model = Path(export_tiny_for_tests(root / "tiny.onnx"))
    cache = root / "cache"
    warm = runner.invoke(
        app,
        [
            "screen",
            str(root / "data"),
            "--model",
            str(model),
            "--cache-dir",
            str(cache),
            "--out",
            str(root / "warm.parquet"),
        ],
    )
    assert warm.exit_code == 0, warm.output
    return {"data": root / "data", "model": model, "cache": cache}


def _screen_args(inputs, out: Path, *extra: str) -> list[str]:
    return [
        "screen",
        str(inputs["data"]),
        "--model",
        str(inputs["model"]),
        "--cache-dir",
        str(inputs["cache"]),
        "--out",
        str(out),
        "--batch-size",
        "4",
        *extra,
    ]


def _query(url: str, q: str) -> list[tuple]:
    engine = create_engine(url)
    try:
        with engine.connect() as conn:
            return [tuple(r) for r in conn.execute(sa.text(q))]
    finally:
        engine.dispose()


def test_killed_screen_run_rerun_ends_with_no_duplicates_and_no_gaps(db_url, inputs, tmp_path, monkeypatch):
    import pandas as pd

    marker = tmp_path / "hanging"
    env = dict(
        os.environ,
        PYTHONPATH=str(REPO),
        RISKSCREEN_DB_BATCH_WINDOWS="4",
        RS_TEST_MARKER=str(marker),
        RS_TEST_HANG_AT="3",
        OMP_NUM_THREADS="1",
    )
    with open(tmp_path / "killed.log", "w") as log:
        proc = subprocess.Popen(
            [
                sys.executable,
                "-c",
                KILL_INSIDE_TRANSACTION,
                *_screen_args(inputs, tmp_path / "killed.parquet", "--db", db_url),
            ],
            env=env,
            cwd=REPO,
            stdout=log,
            stderr=subprocess.STDOUT,
        )
        deadline = time.monotonic() + 240
        while not marker.exists():
            assert proc.poll() is None, (tmp_path / "killed.log").read_text()
            assert time.monotonic() < deadline, "the screen run never reached its third transaction"
            time.sleep(0.05)
        proc.send_signal(signal.SIGKILL)
        assert proc.wait(30) == -signal.SIGKILL
    assert marker.read_text() == "4"  # the hanging transaction held 4 windows...
    assert _query(db_url, "SELECT count(*) FROM windows") == [
        (8,)
    ]  # ...and only the 2 committed ones are there
    assert _query(db_url, "SELECT count(*) FROM screen_runs WHERE finished IS NULL") == [(1,)]

    monkeypatch.setenv("RISKSCREEN_DB_BATCH_WINDOWS", "4")
    out = tmp_path / "rerun.parquet"
    rerun = runner.invoke(app, _screen_args(inputs, out, "--db", db_url))
    assert rerun.exit_code == 0, rerun.output
    table = pd.read_parquet(out)
    rows = _query(db_url, "SELECT recording, start_frame, score, rank, run_id FROM windows")
    keys = [(r[0], r[1]) for r in rows]
    assert len(keys) == len(set(keys)) == len(table) == 34  # no duplicates, no gaps
    assert set(keys) == set(zip(table["recording"], table["start_frame"].astype(int), strict=True))
    want = {
        (r, int(f)): (s, int(k))
        for r, f, s, k in zip(
            table["recording"], table["start_frame"], table["score"], table["rank"], strict=True
        )
    }
    for rec, frame, score, rank, _ in rows:
        assert score == pytest.approx(want[(rec, frame)][0], rel=1e-12)
        assert rank == want[(rec, frame)][1]  # the database ranks exactly like the Parquet table
    assert len({r[4] for r in rows}) == 1  # every window now belongs to the re-run
    runs = _query(db_url, "SELECT finished IS NOT NULL, windows FROM screen_runs ORDER BY id")
    assert runs == [(False, None), (True, 34)]


def test_screen_db_then_top_status_and_json(db_url, inputs, tmp_path):
    import pandas as pd

    out = tmp_path / "r.parquet"
    res = runner.invoke(app, _screen_args(inputs, out, "--db", db_url))
    assert res.exit_code == 0, res.output
    assert "34 windows -> database run 1" in res.output
    top = runner.invoke(app, ["top", "--db", db_url, "--k", "3"])
    assert top.exit_code == 0, top.output
    assert "riskiest windows of model" in top.output and "DR_TEST_Synthetic/vehicle_tracks_00" in top.output
    as_json = runner.invoke(app, ["top", "--db", db_url, "--k", "5", "--json"])
    lines = [json.loads(x) for x in as_json.output.splitlines()]
    table = pd.read_parquet(out).head(5)
    assert [x["rank"] for x in lines] == [1, 2, 3, 4, 5]
    assert [(x["recording"], x["start_frame"]) for x in lines] == list(
        zip(table["recording"], table["start_frame"].astype(int), strict=True)
    )
    assert all(x["explanation"] for x in lines)
    status = runner.invoke(app, ["db", "status", "--db", db_url])
    assert status.exit_code == 0 and "windows 34" in status.output and "recordings 2" in status.output
    assert "0001" in status.output


def test_screen_from_db_screens_the_catalogue(inputs, tmp_path):
    url = f"sqlite:///{tmp_path / 'cat.db'}"
    empty = runner.invoke(app, ["screen", "--from-db", url, "--model", str(inputs["model"])])
    assert empty.exit_code == 2 and "catalogue lists no recording files" in empty.output
    added = runner.invoke(app, ["db", "add", str(inputs["data"]), "--db", url])
    assert added.exit_code == 0 and "catalogued 2 recordings" in added.output
    assert _query(url, "SELECT frames, agents FROM recordings") == [(200, 4), (200, 4)]
    res = runner.invoke(
        app,
        [
            "screen",
            "--from-db",
            url,
            "--model",
            str(inputs["model"]),
            "--cache-dir",
            str(inputs["cache"]),
            "--out",
            str(tmp_path / "c.parquet"),
        ],
    )
    assert res.exit_code == 0, res.output
    assert _query(url, "SELECT count(*), count(DISTINCT recording) FROM windows") == [(34, 2)]


def test_label_db_twice_replaces(inputs, tmp_path):
    import pandas as pd

    url = f"sqlite:///{tmp_path / 'labels.db'}"
    one = inputs["data"] / "DR_TEST_Synthetic" / "vehicle_tracks_000.csv"
    for _ in range(2):
        res = runner.invoke(app, ["label", str(one), "--out", str(tmp_path / "l.parquet"), "--db", url])
        assert res.exit_code == 0, res.output
    table = pd.read_parquet(tmp_path / "l.parquet")
    assert _query(
        url, "SELECT count(*), count(DISTINCT recording || '/' || track_id || '/' || frame_id) FROM labels"
    ) == [(len(table), len(table))]
    assert "label rows of 1 files -> database" in res.output


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["top", "--db", "mysql://root@localhost/x"], "unsupported database 'mysql'"),
        (["top", "--db", "postgresql+psycopg://postgres@127.0.0.1:1/test"], "cannot open the database"),
        (["db", "migrate", "--db", "nonsense"], "is not a database URL"),
    ],
)
def test_database_problems_are_one_clear_error_line(args, message):
    res = runner.invoke(app, args)
    assert res.exit_code == 2, res.output
    assert message in res.output and "Traceback" not in res.output


def test_top_without_a_url_names_the_variable(monkeypatch):
    monkeypatch.delenv("RISKSCREEN_DB", raising=False)
    res = runner.invoke(app, ["top"])
    assert res.exit_code == 2 and "RISKSCREEN_DB" in res.output


def test_screen_with_a_bad_url_fails_before_scoring(inputs, tmp_path):
    res = runner.invoke(app, _screen_args(inputs, tmp_path / "never.parquet", "--db", "mysql://x@y/z"))
    assert res.exit_code == 2 and "unsupported database" in res.output
    assert not (tmp_path / "never.parquet").exists()


def test_screen_sink_takes_batches_as_a_streaming_screen_produces_them(db_url, inputs, tmp_path, capsys):
    """The call sequence the streaming screen path uses: ScreenSink(url, meta, files), write(rows
    batch, agents) per scored batch, close(); rows carry the second-stage explanation columns."""
    import numpy as np

    from store.cli import ScreenSink

    meta = {"model": {"path": "m.onnx", "sha256": "9" * 64}, "aggregation": "max"}
    files = sorted((inputs["data"] / "DR_TEST_Synthetic").glob("*.csv"))
    sink = ScreenSink(db_url, meta, files)
    rng = np.random.default_rng(1)
    for b in range(5):
        rows = [
            {
                "recording": "DR_TEST_Synthetic/vehicle_tracks_000",
                "scenario": "DR_TEST_Synthetic",
                "start_frame": 1 + 10 * (4 * b + i),
                "score": float(rng.random()),
                "driver": "2",
                "counterpart": "1",
                "peak_t_s": 1.3,
                "conflict_probability": 0.7,
                "fused_logit": -0.2,
                "label": False,
                "inv_ttc": float("inf"),
            }
            for i in range(4)
        ]
        agents = [
            [
                {"id": "1", "valid": True, "risk": rng.random(30), "conflict_probability": 0.1},
                {"id": "2", "valid": True, "risk": rng.random(30), "conflict_probability": 0.7},
            ]
            for _ in rows
        ]
        sink.write(rows, agents=agents)
    sink.close()
    assert "20 windows -> database run" in capsys.readouterr().out
    got = _query(
        db_url, "SELECT rank, counterpart, peak_t_s, conflict_probability, inv_ttc FROM windows ORDER BY rank"
    )
    assert [r[0] for r in got] == list(range(1, 21))
    assert {r[1:] for r in got} == {("1", 1.3, 0.7, float("inf"))}
    assert _query(db_url, "SELECT count(*) FROM agent_risk") == [(40,)]
    assert _query(db_url, "SELECT count(*) FROM recordings WHERE sha256 IS NOT NULL") == [(2,)]
