"""Benchmark the scenario database writer against Parquet; prints figures, asserts nothing.

    python bench/bench_store.py [--windows 38500] [--runs 5] [--screen-files 2] [--pg URL]

1. Writing alone, on the same rows: a ranked table of --windows rows of the ranked-table shape,
   *synthesized* (names of the real recording files when ../shared/data is there, realistic score
   distributions with ties, inf and NaN), because scoring all 38,500 real windows with the model
   takes far longer than writing them. Timed per run: Parquet (`training.screen.write_ranked`,
   what `screen --out` does) vs the database (`store.screen.write_ranked`, what `screen --db` does:
   transactions of StoreConfig.batch_windows, COPY + upsert on PostgreSQL, then the rank UPDATE),
   into a fresh PostgreSQL database and a SQLite file; also a re-run over existing rows (upserts).
2. `screen` end to end (--screen-files N > 0): the real pipeline on N real recording files with
   the bundled model, windows scored then written, Parquet only vs Parquet + PostgreSQL (what
   `riskscreen screen --db` adds). Cache shards are built first, untimed.

Medians of --runs, ratios from the same run (speed ratio = Parquet time / database time).
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
import uuid
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

DATA = Path(os.environ.get("RISKSCREEN_DATA", REPO.parent / "shared" / "data" / "interaction"))
ADMIN = os.environ.get("RISKSCREEN_TEST_PG", "postgresql+psycopg://postgres@127.0.0.1:5432/test")


def recording_names(n_files: int = 144) -> list[str]:
    files = sorted((DATA / "recorded_trackfiles").glob("*/*.csv*"))
    if files:
        return [f"{f.parent.name}/{f.name.split('.')[0]}" for f in files]
    return [f"DR_SYNTH_{i % 5}/vehicle_tracks_{i:03d}" for i in range(n_files)]


def synthetic_ranked(n: int, seed: int = 0) -> dict[str, np.ndarray]:
    """Rows of the ranked table's shape and value ranges (ties, inf, NaN), ranked like screen does."""
    from training.screen import rank_columns

    rng = np.random.default_rng(seed)
    names = recording_names()
    per = -(-n // len(names))
    rec = np.repeat(np.array(names), per)[:n]
    frame = np.tile(1 + 10 * np.arange(per), len(names))[:n]
    ttc = np.where(rng.random(n) < 0.6, np.inf, rng.exponential(4.0, n))
    cols = {
        "recording": rec.tolist(),
        "scenario": [r.split("/")[0] for r in rec],
        "start_frame": frame.tolist(),
        "n_agents": rng.integers(1, 33, n).tolist(),
        "score": np.round(rng.lognormal(-2, 1.2, n), 4).tolist(),
        "driver": [str(x) for x in rng.integers(1, 300, n)],
        "label": (rng.random(n) < 0.05).tolist(),
        "min_ttc": ttc.tolist(),
        "pet": rng.exponential(3.0, n).tolist(),
        "conflict_pair": [
            f"{a}|{a + 1}" if p else ""
            for a, p in zip(rng.integers(1, 300, n), rng.random(n) < 0.3, strict=True)
        ],
        "physics_risk": rng.lognormal(0, 1, n).tolist(),
        "inv_ttc": np.where(np.isinf(ttc), 0.0, 1 / np.maximum(ttc, 1e-3)).tolist(),
        "inv_thw": rng.exponential(0.5, n).tolist(),
        "drac": rng.exponential(0.3, n).tolist(),
        "inv_pet": rng.exponential(0.4, n).tolist(),
        "podar": rng.lognormal(-1, 1, n).tolist(),
    }
    return rank_columns(cols)


def meta_for(sha: str) -> dict:
    return {"methods": ["score"], "aggregation": "max", "model": {"path": "bench.onnx", "sha256": sha}}


class PgDatabase:
    """A fresh database on the local server for the bench, dropped at the end."""

    def __init__(self, admin_url: str) -> None:
        import psycopg
        from sqlalchemy.engine import make_url

        u = make_url(admin_url)
        self.name = f"rs_bench_{uuid.uuid4().hex[:10]}"
        self.admin = psycopg.connect(
            host=u.host or "127.0.0.1",
            port=u.port or 5432,
            user=u.username or "postgres",
            password=u.password,
            dbname=u.database or "postgres",
            autocommit=True,
        )
        self.admin.execute(f'CREATE DATABASE "{self.name}"')
        self.url = u.set(drivername="postgresql+psycopg", database=self.name).render_as_string(
            hide_password=False
        )

    def truncate(self) -> None:
        import psycopg

        with psycopg.connect(self.url.replace("postgresql+psycopg", "postgresql"), autocommit=True) as c:
            c.execute("TRUNCATE windows, agent_risk, screen_runs, recordings")

    def drop(self) -> None:
        self.admin.execute(
            "SELECT pg_terminate_backend(pid) FROM pg_stat_activity WHERE datname = %s", (self.name,)
        )
        self.admin.execute(f'DROP DATABASE IF EXISTS "{self.name}"')
        self.admin.close()


def timed(fn) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def bench_writes(n: int, runs: int, pg: PgDatabase | None, workdir: Path) -> None:
    from store.migrate import migrate
    from store.screen import write_ranked as db_write
    from training.screen import write_ranked as parquet_write

    ranked = synthetic_ranked(n)
    sha = "e" * 64
    sqlite_url = f"sqlite:///{workdir / 'bench.db'}"
    targets = {"sqlite": sqlite_url}
    if pg is not None:
        targets["postgresql"] = pg.url
    for url in targets.values():
        migrate(url)  # schema creation is not part of a screen run's cost
    warm = {c: v[:100] for c, v in ranked.items()}  # imports and first connections, untimed
    parquet_write(warm, workdir / "warm.parquet", meta_for("0" * 64))
    for url in targets.values():
        db_write(url, warm, meta_for("0" * 64))
    times: dict[str, list[float]] = {
        "parquet": [],
        **{k: [] for k in targets},
        **{k + " re-run": [] for k in targets},
    }
    for _ in range(runs):
        out = workdir / "ranked.parquet"
        times["parquet"].append(timed(lambda out=out: parquet_write(ranked, out, meta_for(sha))))
        for name, url in targets.items():
            if name == "postgresql":
                pg.truncate()
            else:
                Path(url.removeprefix("sqlite:///")).unlink(missing_ok=True)
                migrate(url)
            times[name].append(timed(lambda url=url: db_write(url, ranked, meta_for(sha))))
            times[name + " re-run"].append(timed(lambda url=url: db_write(url, ranked, meta_for(sha))))
    p = statistics.median(times["parquet"])
    print(f"\n1. writing {n:,} ranked rows (synthesized, ranked-table shape), median of {runs} runs")
    print(f"   {'target':<22} {'median s':>9} {'windows/s':>11} {'speed vs Parquet':>17}")
    for name, ts in times.items():
        m = statistics.median(ts)
        print(f"   {name:<22} {m:9.3f} {n / m:11,.0f} {p / m:16.2f}x")


def bench_screen(n_files: int, runs: int, pg: PgDatabase, workdir: Path) -> None:
    from model.features import FeatureConfig  # noqa: F401 - the screener reads its own from the model
    from store.screen import write_ranked as db_write
    from training.screen import (
        OnnxScreener,
        ScreenConfig,
        iter_shard_windows,
        rank_columns,
        screen_metadata,
        screen_windows,
        window_shards,
        write_ranked,
    )

    files = sorted((DATA / "recorded_trackfiles").glob("*/*.csv*"))[:: max(1, 144 // max(n_files, 1))][
        :n_files
    ]
    if not files:
        print("\n2. screen end to end: skipped (no ../shared/data)")
        return
    model = REPO / "model" / "bundled" / "riskscreen-small.onnx"
    cfg = ScreenConfig()
    scorer = OnnxScreener(model, cfg)
    shards = window_shards(files, REPO / ".cache" / "windows", scorer.feature_cfg, progress=False)
    total = sum(k for _, k in shards)
    meta = screen_metadata(scorer, {}, cfg, files)

    def screen(with_db: bool) -> None:
        cols = screen_windows(iter_shard_windows(shards), scorer, None, cfg)
        ranked = rank_columns(cols)
        write_ranked(ranked, workdir / "e2e.parquet", meta)
        if with_db:
            db_write(pg.url, ranked, meta, [])

    plain, with_db = [], []
    for _ in range(runs):
        plain.append(timed(lambda: screen(False)))
        pg.truncate()
        with_db.append(timed(lambda: screen(True)))
    a, b = statistics.median(plain), statistics.median(with_db)
    print(
        f"\n2. screen end to end, {len(files)} real files ({total:,} windows, bundled model), "
        f"median of {runs}"
    )
    print(f"   Parquet only          {a:8.2f} s  {total / a:8.1f} windows/s")
    print(f"   Parquet + PostgreSQL  {b:8.2f} s  {total / b:8.1f} windows/s")
    print(f"   speed with --db / without: {a / b:.3f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--windows", type=int, default=38_500)
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument(
        "--screen-files", type=int, default=0, help="real files for the end-to-end part (0: skip)"
    )
    ap.add_argument("--screen-runs", type=int, default=3)
    ap.add_argument(
        "--pg", default=ADMIN, help="admin URL of the PostgreSQL server (a bench database is made)"
    )
    args = ap.parse_args()
    try:
        pg = PgDatabase(args.pg)
    except Exception as exc:  # noqa: BLE001 - the bench still reports SQLite vs Parquet
        print(f"PostgreSQL not available at {args.pg}: {exc}")
        pg = None
    try:
        with tempfile.TemporaryDirectory() as tmp:
            bench_writes(args.windows, args.runs, pg, Path(tmp))
            if args.screen_files and pg is not None:
                bench_screen(args.screen_files, args.screen_runs, pg, Path(tmp))
    finally:
        if pg is not None:
            pg.drop()


if __name__ == "__main__":
    main()
