"""The scenario database: schema and migrations, upserts, ranks, labels, reading, and bad input.

Every test that takes `db_url` runs on a SQLite file and on a fresh PostgreSQL database.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import sqlalchemy as sa

from store import schema as S
from store.engine import create_engine, parse_url, resolve_url
from store.errors import BadURL, SchemaError, SchemaTooNew, Unreachable, WriteError
from store.migrate import current_revision, head_revision, migrate
from store.reader import reading, top_windows
from store.writer import RunInfo, WindowWriter

SHA_A, SHA_B = "a" * 64, "b" * 64


def ranked_batch(n: int, seed: int = 0, recordings: int = 3) -> dict[str, np.ndarray]:
    """Columns shaped like training.screen's ranked table (ties and non-finite values included)."""
    rng = np.random.default_rng(seed)
    score = np.round(rng.random(n), 2)  # rounded: many ties, broken by recording and start frame
    score[::17] = np.nan
    return {
        "rank": np.arange(1, n + 1),
        "recording": np.array([f"DR_X/vehicle_tracks_{i % recordings:03d}" for i in range(n)]),
        "scenario": np.array(["DR_X"] * n),
        "start_frame": 1 + 10 * (np.arange(n) // recordings),
        "n_agents": rng.integers(1, 20, n),
        "score": score,
        "driver": np.array([str(i % 7) for i in range(n)]),
        "label": rng.random(n) < 0.1,
        "min_ttc": np.where(rng.random(n) < 0.5, np.inf, rng.random(n) * 5),
        "pet": rng.random(n) * 4,
        "conflict_pair": np.array(["1|2" if i % 5 == 0 else "" for i in range(n)]),
        "physics_risk": rng.random(n),
        "inv_ttc": np.where(rng.random(n) < 0.05, np.inf, rng.random(n)),
        "inv_thw": rng.random(n),
        "drac": rng.random(n),
        "inv_pet": rng.random(n),
        "podar": rng.random(n),
        "fused_future_column": rng.random(n),
    }


def agents_for(n: int, k: int = 2, seed: int = 0) -> list[list[dict]]:
    rng = np.random.default_rng(seed)
    return [
        [
            {
                "id": str(j),
                "valid": j == 0,
                "risk": rng.random(30),
                "conflict_probability": 0.5,
                "trajectories": rng.random((6, 30, 2)),
                "probabilities": np.full(6, 1 / 6),
            }
            for j in range(k)
        ]
        for _ in range(n)
    ]


def write_run(url: str, batch: dict, sha: str = SHA_A, agents=None, step: int = 7, batch_windows: int = 10):
    from store.config import StoreConfig

    with WindowWriter(url, RunInfo(sha, command="test"), cfg=StoreConfig(batch_windows=batch_windows)) as w:
        n = len(batch["recording"])
        for s in range(0, n, step):
            w.write(
                {c: v[s : s + step] for c, v in batch.items()},
                agents=agents[s : s + step] if agents is not None else None,
            )
    return w.summary


def fetch(url: str, query: str) -> list[tuple]:
    engine = create_engine(url)
    try:
        with engine.connect() as conn:
            return [tuple(r) for r in conn.execute(sa.text(query))]
    finally:
        engine.dispose()


# ---------------------------------------------------------------------------------------------
# schema
# ---------------------------------------------------------------------------------------------


def test_migrations_build_exactly_the_declared_schema(db_url):
    from alembic.autogenerate import compare_metadata
    from alembic.migration import MigrationContext

    assert migrate(db_url) == head_revision() == S.SCHEMA_HEAD
    assert migrate(db_url) == S.SCHEMA_HEAD  # idempotent
    engine = create_engine(db_url)
    with engine.connect() as conn:
        ctx = MigrationContext.configure(conn, opts={"compare_type": True})
        assert compare_metadata(ctx, S.metadata) == []
        assert current_revision(conn) == S.SCHEMA_HEAD
        assert set(S.TABLES) <= set(sa.inspect(conn).get_table_names())
    engine.dispose()


def test_arrays_are_real_arrays_on_postgresql(pg_url):
    migrate(pg_url)
    types = dict(
        fetch(
            pg_url,
            "SELECT column_name, udt_name FROM information_schema.columns WHERE table_name = 'agent_risk'",
        )
    )
    assert types["risk"] == types["trajectories"] == types["probabilities"] == "_float4"  # real[]


# ---------------------------------------------------------------------------------------------
# writing
# ---------------------------------------------------------------------------------------------


def test_rerun_upserts_without_duplicates_and_ranks_like_the_parquet_table(db_url):
    from training.screen import rank_columns

    batch = ranked_batch(95)
    s1 = write_run(db_url, batch)
    assert (s1.windows, s1.transactions) == (95, 10)
    changed = dict(batch, score=np.round(batch["score"][::-1].copy(), 2))
    s2 = write_run(db_url, changed)
    assert s2.run_id != s1.run_id
    rows = fetch(db_url, "SELECT recording, start_frame, score, rank, run_id FROM windows")
    assert len(rows) == 95 and len({(r[0], r[1]) for r in rows}) == 95
    assert {r[4] for r in rows} == {s2.run_id}
    # the second run's scores replaced the first's, and ranks are those of rank_columns
    expect = rank_columns({k: list(v) for k, v in changed.items() if k != "rank"})
    want = {
        (r, int(f)): int(k)
        for r, f, k in zip(expect["recording"], expect["start_frame"], expect["rank"], strict=True)
    }
    got = {(r[0], r[1]): r[3] for r in rows}
    assert got == want
    nan_rows = [r for r in rows if r[2] is None]
    assert len(nan_rows) == int(np.isnan(changed["score"]).sum()) and min(r[3] for r in nan_rows) > 95 - len(
        nan_rows
    )


def test_values_round_trip_with_infinities_nulls_and_extra_columns(db_url):
    batch = ranked_batch(20)
    write_run(db_url, batch)
    rows = fetch(
        db_url,
        "SELECT start_frame, recording, min_ttc, inv_ttc, score, conflict_pair, label, extra, "
        "scenario, counterpart, peak_t_s FROM windows ORDER BY recording, start_frame",
    )
    by_key = {(r[1], r[0]): r for r in rows}
    for i in range(20):
        r = by_key[(batch["recording"][i], int(batch["start_frame"][i]))]
        assert r[2] == batch["min_ttc"][i]  # inf survives on both engines
        assert r[3] == batch["inv_ttc"][i]
        assert (r[4] is None) == bool(np.isnan(batch["score"][i]))
        assert r[5] == (batch["conflict_pair"][i] or None)
        assert bool(r[6]) == bool(batch["label"][i])
        extra = r[7] if isinstance(r[7], dict) else __import__("json").loads(r[7])
        assert extra == {"fused_future_column": pytest.approx(batch["fused_future_column"][i])}
        assert r[8] == "DR_X" and r[9] is None and r[10] is None


def test_agents_are_replaced_not_accumulated(db_url):
    batch = ranked_batch(12)
    write_run(db_url, batch, agents=agents_for(12, k=3))
    write_run(db_url, batch, agents=agents_for(12, k=2, seed=1))
    rows = fetch(db_url, "SELECT window_id, agent_id, valid, peak_risk FROM agent_risk")
    assert len(rows) == 24 and {r[1] for r in rows} == {"0", "1"}
    risk = agents_for(12, k=2, seed=1)
    assert max(r[3] for r in rows) == pytest.approx(max(a["risk"].max() for w in risk for a in w), rel=1e-6)


def test_agent_arrays_keep_their_shape(db_url):
    batch = ranked_batch(3)
    ags = agents_for(3, k=1)
    write_run(db_url, batch, agents=ags)
    engine = create_engine(db_url)
    with engine.connect() as conn:
        got = conn.execute(
            sa.select(
                S.agent_risk.c.trajectories, S.agent_risk.c.risk, S.agent_risk.c.probabilities
            ).order_by(S.agent_risk.c.id)
        ).all()
    engine.dispose()
    for (traj, risk, prob), want in zip(got, ags, strict=True):
        assert np.asarray(traj).shape == (6, 30, 2)
        np.testing.assert_allclose(np.asarray(traj), want[0]["trajectories"], rtol=1e-6)  # real = float32
        np.testing.assert_allclose(np.asarray(risk), want[0]["risk"], rtol=1e-6)
        assert len(prob) == 6


def test_a_failing_transaction_writes_nothing_of_its_windows(db_url):
    from store.config import StoreConfig

    batch = ranked_batch(8)
    bad = agents_for(8, k=1)
    bad[5] = bad[5] + [dict(bad[5][0])]  # the same agent twice in one window: the database refuses
    w = WindowWriter(db_url, RunInfo(SHA_A), cfg=StoreConfig(batch_windows=4))
    w.write({c: v[:4] for c, v in batch.items()}, agents=bad[:4])  # first transaction commits
    with pytest.raises(WriteError, match="agent_risk|UNIQUE|unique"):
        w.write({c: v[4:] for c, v in batch.items()}, agents=bad[4:])
    w.abort()
    assert fetch(db_url, "SELECT count(*) FROM windows") == [(4,)]
    assert fetch(db_url, "SELECT count(*) FROM agent_risk") == [(4,)]
    assert fetch(db_url, "SELECT count(*) FROM screen_runs WHERE finished IS NULL") == [(1,)]


@pytest.mark.parametrize(
    ("batch", "agents", "message"),
    [
        ({"start_frame": [1]}, None, "row 0: column 'recording' is missing"),
        (
            {"recording": ["r"], "start_frame": ["x"]},
            None,
            "row 0: start_frame: expected an integer, got 'x'",
        ),
        ({"recording": ["r"], "start_frame": [1.5]}, None, "start_frame: expected an integer"),
        ({"recording": ["r", "s"], "start_frame": [1]}, None, "column 'start_frame' has 1 values"),
        (
            {"recording": ["r"], "start_frame": [1], "score": ["high"]},
            None,
            "row 0: score: expected a number",
        ),
        ({"recording": ["r"], "start_frame": [1], "label": [3]}, None, "row 0: label: expected true/false"),
        ([{"recording": "r", "start_frame": 1}, 7], None, "row 1: expected a mapping"),
        ({"recording": ["r"], "start_frame": [1]}, [[], []], "agents: 2 lists for 1 rows"),
        ({"recording": ["r"], "start_frame": [1]}, [[{"risk": [1.0]}]], "row 0 agent 0: agent_id is missing"),
        (
            {"recording": ["r"], "start_frame": [1]},
            [[{"id": "a", "trajectories": [1.0]}]],
            "row 0 agent 0: trajectories: expected a 3-dimensional array",
        ),
    ],
)
def test_malformed_rows_are_refused_by_name_before_anything_is_sent(tmp_path, batch, agents, message):
    url = f"sqlite:///{tmp_path / 'x.db'}"
    with WindowWriter(url, RunInfo(SHA_A)) as w, pytest.raises(WriteError) as err:
        w.write(batch, agents=agents)
    assert message in str(err.value)
    assert fetch(url, "SELECT count(*) FROM windows") == [(0,)]


def test_run_info_checks_the_model_hash():
    with pytest.raises(WriteError, match="model_sha256: expected 64 lowercase hex digits"):
        RunInfo("not-a-hash")


# ---------------------------------------------------------------------------------------------
# reading
# ---------------------------------------------------------------------------------------------


def test_top_ranks_live_explains_and_filters(db_url):
    from store.rows import result_rows
    from store.writer import check_rows, start_run, write_windows

    batch = ranked_batch(30)
    batch["scenario"] = np.array(["DR_X", "DR_Y"] * 15)
    batch["driver"] = np.array(["1"] * 30)
    write_run(db_url, batch, agents=agents_for(30, k=2))
    write_run(db_url, ranked_batch(5, seed=3), sha=SHA_B)  # an older-model run written later
    with reading(db_url) as conn:
        sha, rows = top_windows(conn, k=5, model="aaaa")
        assert sha == SHA_A and [r["rank"] for r in rows] == [1, 2, 3, 4, 5]
        scores = [r["score"] for r in rows]
        assert scores == sorted(scores, reverse=True)
        assert rows[0]["driver_peak_risk"] is not None and "agent" in rows[0]["explanation"]
        _, only_y = top_windows(conn, k=100, scenario="DR_Y", model=SHA_A)
        assert len(only_y) == 15 and {r["scenario"] for r in only_y} == {"DR_Y"}
        assert [r["rank"] for r in only_y] == sorted(r["rank"] for r in only_y)
        sha_latest, _ = top_windows(conn, k=1)
        assert sha_latest == SHA_B  # default: the model of the latest run
        with pytest.raises(Exception, match="matches no model"):
            top_windows(conn, k=1, model="ffff")
    # a window added later (as the service sink does) is ranked at query time
    engine = create_engine(db_url)
    with engine.connect() as conn:
        run = start_run(conn, RunInfo(SHA_A))
        row, ags = result_rows(
            {
                "id": "DR_Z/vehicle_tracks_000@41",
                "score": 99.0,
                "agents": [{"id": "7", "valid": True, "risk": [0.1, 5.0, 0.2]}],
            },
            dt=0.1,
        )
        rows_, agents_ = check_rows([row], [ags])
        with conn.begin():
            write_windows(conn, run, SHA_A, rows_, agents_)
    engine.dispose()
    with reading(db_url) as conn:
        _, rows = top_windows(conn, k=1, model=SHA_A)
    assert rows[0]["recording"] == "DR_Z/vehicle_tracks_000" and rows[0]["rank"] == 1
    assert rows[0]["driver"] == "7" and rows[0]["peak_t_s"] == pytest.approx(0.2)
    assert "agent 7 peaks at +0.2 s (risk 5)" in rows[0]["explanation"]


def test_segment_ids_name_their_window():
    from store.rows import parse_segment_id

    assert parse_segment_id("DR_USA_Roundabout_FT/vehicle_tracks_003@1231") == (
        "DR_USA_Roundabout_FT/vehicle_tracks_003",
        1231,
    )
    assert parse_segment_id("seg-1") == ("seg-1", 0)
    assert parse_segment_id("a@b") == ("a@b", 0)


# ---------------------------------------------------------------------------------------------
# labels
# ---------------------------------------------------------------------------------------------


def _labels_table(name: str, n_tracks: int = 3, n_frames: int = 50):
    import pyarrow as pa

    tid, fid = np.meshgrid(np.arange(n_tracks), np.arange(1, n_frames + 1), indexing="ij")
    n = tid.size
    ttc = np.linspace(0, 10, n)
    ttc[::4] = np.inf
    risk = np.linspace(0, 1, n)
    risk[::9] = np.nan
    return pa.table(
        {
            "recording": [name] * n,
            "track_id": tid.ravel(),
            "frame_id": fid.ravel(),
            "risk": risk,
            "podar": risk * 2,
            "ttc": ttc,
            "thw": ttc,
            "drac": risk,
            "pet": ttc,
        }
    )


def test_labels_are_replaced_per_recording_file(db_url, tmp_path):
    from store.labels import LabelWriter

    f = tmp_path / "vehicle_tracks_000.csv"
    f.write_text("track_id,frame_id\n")
    a, b = _labels_table("S/a"), _labels_table("S/b", n_tracks=2)
    with LabelWriter(db_url) as w:
        assert w.write_file(f, [a, b]) == 250
        assert w.write_file(f, [a, b]) == 250  # a re-run: replaced, not doubled
        w.write_file(f, [_labels_table("S/a", n_tracks=1)])  # fewer tracks now: the old ones go
    assert fetch(db_url, "SELECT recording, count(*) FROM labels GROUP BY recording ORDER BY recording") == [
        ("S/a", 50),
        ("S/b", 100),
    ]
    nulls, infs = fetch(
        db_url,
        "SELECT count(*) - count(risk), sum(CASE WHEN ttc > 1e300 THEN 1 ELSE 0 END) "
        "FROM labels WHERE recording = 'S/b'",
    )[0]
    assert nulls == int(np.isnan(b["risk"].to_numpy()).sum()) and infs == 25
    cat = fetch(
        db_url, "SELECT name, scenario, frames, agents, sha256 IS NOT NULL FROM recordings ORDER BY name"
    )
    assert cat == [("S/a", "S", 50, 1, True), ("S/b", "S", 50, 2, True)]


def test_labels_with_an_unknown_metric_are_refused(tmp_path):
    import pyarrow as pa

    from store.labels import LabelWriter

    t = pa.table({"recording": ["r"], "track_id": [1], "frame_id": [1], "jerk": [0.1]})
    with LabelWriter(f"sqlite:///{tmp_path / 'l.db'}") as w, pytest.raises(WriteError, match="metric.*jerk"):
        w.write_file(None, [t])


# ---------------------------------------------------------------------------------------------
# bad input: URLs, servers, schemas
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("url", "message"),
    [
        ("not a url", "is not a database URL"),
        ("mysql://root@127.0.0.1/test", "unsupported database 'mysql'"),
        ("postgresql+psycopg2://u@h/db", "driver 'psycopg2' is not supported"),
        ("postgresql+psycopg://u@h", "no database name"),
        ("sqlite+pysqlcipher:///x.db", "SQLite driver 'pysqlcipher' is not supported"),
    ],
)
def test_wrong_urls_are_refused_with_the_reason(url, message):
    with pytest.raises(BadURL, match=message):
        parse_url(url)


def test_no_url_names_the_environment_variable():
    with pytest.raises(BadURL, match="RISKSCREEN_DB"):
        resolve_url(None, environ={})
    assert resolve_url(None, environ={"RISKSCREEN_DB": "sqlite://"}) == "sqlite://"


def test_passwords_never_appear_in_messages():
    with pytest.raises(BadURL) as err:
        parse_url("oracle://scott:tiger@db/x")
    assert "tiger" not in str(err.value) and "***" in str(err.value)


def test_unreachable_server_is_a_clear_error():
    import socket

    with socket.socket() as s:  # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    url = f"postgresql+psycopg://postgres:secret@127.0.0.1:{port}/test"
    with pytest.raises(Unreachable) as err:
        migrate(url)
    text = str(err.value)
    assert f"127.0.0.1:{port}" in text and "refused" in text.lower() and "secret" not in text
    with pytest.raises(Unreachable):
        WindowWriter(url, RunInfo(SHA_A))


def test_missing_postgresql_database_is_a_clear_error(pg_db):
    url, _ = pg_db
    missing = url.rsplit("/", 1)[0] + "/rs_no_such_database"
    with pytest.raises(Unreachable, match="does not exist"):
        migrate(missing)


def test_a_file_that_is_not_sqlite_is_a_clear_error(tmp_path):
    f = tmp_path / "notes.db"
    f.write_text("these are my notes, not a database\n" * 100)
    with pytest.raises(Unreachable, match="not a database"):
        migrate(f"sqlite:///{f}")
    assert f.read_text().startswith("these are my notes")


def test_schema_from_a_newer_version_is_refused_and_left_alone(db_url):
    migrate(db_url)
    engine = create_engine(db_url)
    with engine.begin() as conn:
        conn.execute(sa.text("UPDATE alembic_version SET version_num = '0099_future'"))
    engine.dispose()
    for action in (
        lambda: migrate(db_url),
        lambda: WindowWriter(db_url, RunInfo(SHA_A)),
        lambda: reading(db_url).__enter__(),
    ):
        with pytest.raises(SchemaTooNew, match="'0099_future'.*newer riskscreen"):
            action()
    assert fetch(db_url, "SELECT version_num FROM alembic_version") == [("0099_future",)]
    assert fetch(db_url, "SELECT count(*) FROM screen_runs") == [(0,)]


def test_a_foreign_database_is_not_taken_over(db_url):
    engine = create_engine(db_url)
    with engine.begin() as conn:
        conn.execute(sa.text("CREATE TABLE windows (id INTEGER PRIMARY KEY, name TEXT)"))
    engine.dispose()
    with pytest.raises(SchemaError, match="already has table.*windows.*not a riskscreen database"):
        migrate(db_url)


def test_reading_an_unmigrated_database_says_what_to_run(tmp_path):
    with pytest.raises(SchemaError, match="riskscreen db migrate"):
        reading(f"sqlite:///{tmp_path / 'empty.db'}").__enter__()


def test_infinite_and_nan_helpers():
    from store.rows import as_float

    assert as_float(np.float32("nan"), "x") is None
    assert math.isinf(as_float(np.inf, "x"))


def test_arrays_with_nan_and_empty_arrays_round_trip(db_url):
    batch = ranked_batch(2)
    ags = [
        [
            {
                "id": "a",
                "risk": [0.5, float("nan"), 2.0],
                "probabilities": [],
                "trajectories": np.zeros((1, 2, 2)),
            }
        ],
        [{"id": "b", "risk": np.arange(4, dtype=np.float32), "trajectories": None}],
    ]
    write_run(db_url, batch, agents=ags)
    engine = create_engine(db_url)
    with engine.connect() as conn:
        got = {r.agent_id: r for r in conn.execute(sa.select(S.agent_risk)).all()}
    engine.dispose()
    assert got["a"].risk == [0.5, None, 2.0] and got["a"].peak_risk == 2.0
    assert got["a"].probabilities == [] and np.asarray(got["a"].trajectories).shape == (1, 2, 2)
    assert (
        got["b"].risk == [0.0, 1.0, 2.0, 3.0]
        and got["b"].trajectories is None
        and got["b"].probabilities is None
    )
