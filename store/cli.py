"""`riskscreen top`, `riskscreen db ...`, and the small hooks `screen --db` / `label --db` call.

Every command takes `--db URL` (or `RISKSCREEN_DB`); a database problem is one red `Error: ...`
line and exit code 2, never a traceback. sqlalchemy, rich and the stages are imported inside the
functions so `riskscreen --help` stays fast.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import typer

from risk_labels.cli_common import fail
from store.config import ENV_URL

DB_HELP = (
    f"Database URL: sqlite:///PATH (embedded, created if missing) or postgresql+psycopg://USER@HOST/DB "
    f"(default: ${ENV_URL})."
)
FROM_DB_HELP = (
    "Screen the recordings catalogued in this database (`riskscreen db add`, `label --db`) and "
    "write the results there (unless --db names another)."
)

db_app = typer.Typer(help="The scenario database: schema, recording catalogue, runs.", no_args_is_help=True)


def _db_option() -> Any:
    return typer.Option(None, "--db", envvar=ENV_URL, help=DB_HELP, show_default=False)


# ----------------------------------------------------------------------------------------------
# hooks for the stage commands
# ----------------------------------------------------------------------------------------------


def check_db(url: str | None) -> str | None:
    """Open the database once before a long job (schema created or upgraded): a wrong URL, a
    server that is down or a newer schema stops the command before any work (exit 2)."""
    if not url:
        return None
    from store.errors import StoreError
    from store.migrate import migrate

    try:
        migrate(url)
    except StoreError as exc:
        raise fail(str(exc)) from None
    return url


class ScreenSink:
    """`riskscreen screen --db` as the rows are produced: one run, `write(batch, agents=None)` per
    batch of ranked rows (columns mapping or list of row dicts), `close()` at the end (ranks the
    model's windows, prints a summary). Any database problem is one error line and exit 2."""

    def __init__(self, url: str, meta: dict[str, Any], files: list[Path]) -> None:
        from risk_labels.recordings import recording_name
        from store.errors import StoreError
        from store.screen import open_screen_writer

        self._error = StoreError
        try:
            self.writer = open_screen_writer(url, meta, [(recording_name(f)[0], f) for f in files])
        except StoreError as exc:
            raise fail(str(exc)) from None

    def write(self, batch: Any, agents: Any = None) -> None:
        try:
            self.writer.write(batch, agents=agents)
        except self._error as exc:
            self.writer.abort()
            raise fail(str(exc)) from None

    def close(self) -> None:
        try:
            s = self.writer.close()
        except self._error as exc:
            raise fail(str(exc)) from None
        typer.echo(
            f"{s.windows} windows -> database run {s.run_id} "
            f"({s.transactions} transactions, {s.seconds:.2f} s)"
        )


def screen_to_db(url: str, ranked: dict[str, Any], meta: dict[str, Any], files: list[Path]) -> None:
    """`riskscreen screen --db` with a finished ranked table: ScreenSink fed in slices."""
    from store.config import store_config

    sink = ScreenSink(url, meta, files)
    step = store_config().batch_windows
    n = len(ranked["score"]) if "score" in ranked else 0
    for start in range(0, n, step):
        sink.write({c: v[start : start + step] for c, v in ranked.items()})
    sink.close()


def catalogue_files(url: str) -> list[Path]:
    """`riskscreen screen --from-db`: the catalogued recording files (errors -> exit 2)."""
    from store.errors import StoreError
    from store.reader import catalogue, reading

    try:
        with reading(url) as conn:
            recs = catalogue(conn)
    except StoreError as exc:
        raise fail(str(exc)) from None
    missing = [r["name"] for r in recs if not r["path"]]
    files = [Path(r["path"]) for r in recs if r["path"]]
    gone = [str(f) for f in files if not f.exists()]
    if gone:
        raise fail(
            f"--from-db: {len(gone)} catalogued recording file(s) are not on this machine, e.g. {gone[0]}"
        )
    if not files:
        raise fail(
            "--from-db: the catalogue lists no recording files (add them: riskscreen db add PATH --db URL)"
        )
    if missing:
        typer.secho(
            f"Note: {len(missing)} catalogued recordings have no file path and are skipped",
            err=True,
            fg="yellow",
        )
    return files


class LabelSink:
    """`riskscreen label --db`: each labelled file's tables into the database as it finishes."""

    def __init__(self, url: str) -> None:
        from store.errors import StoreError
        from store.labels import LabelWriter

        try:
            self.writer = LabelWriter(url)
        except StoreError as exc:
            raise fail(str(exc)) from None

    def __call__(self, result: Any) -> None:
        from store.errors import StoreError

        try:
            self.writer.write_file(result.path, result.tables)
        except StoreError as exc:
            self.writer.close()
            raise fail(str(exc)) from None

    def close(self) -> str:
        self.writer.close()
        return f"{self.writer.rows:,} label rows of {self.writer.files} files -> database"


# ----------------------------------------------------------------------------------------------
# commands
# ----------------------------------------------------------------------------------------------


def top_command(
    db: str | None = _db_option(),
    k: int = typer.Option(100, "--k", "-k", min=1, help="How many windows."),
    scenario: str | None = typer.Option(
        None, "--scenario", help="Only windows of this scenario (folder name)."
    ),
    model: str | None = typer.Option(
        None,
        "--model",
        help="sha256 (or a unique prefix) of the model to rank by; default: the model of the latest run.",
    ),
    as_json: bool = typer.Option(False, "--json", help="JSON lines instead of a table."),
) -> None:
    """The riskiest windows in the database, with the explanation of each score."""
    from store.errors import StoreError
    from store.reader import reading, top_windows

    try:
        with reading(db) as conn:
            sha, rows = top_windows(conn, k, scenario=scenario, model=model)
    except StoreError as exc:
        raise fail(str(exc)) from None
    if as_json:
        for r in rows:
            typer.echo(json.dumps({"model_sha256": sha, **r}, default=str))
        return
    _print_top(sha, rows, scenario)


def _num(v: Any, digits: int = 3) -> str:
    if v is None:
        return ""
    if isinstance(v, float):
        return "inf" if v == float("inf") else f"{v:.{digits}g}"
    return str(v)


def _print_top(sha: str, rows: list[dict[str, Any]], scenario: str | None) -> None:
    from rich.console import Console
    from rich.table import Table

    title = f"riskiest windows of model {sha[:12]}" + (f" in {scenario}" if scenario else "")
    table = Table(title=title, title_justify="left")
    for col, just in (
        ("rank", "right"),
        ("score", "right"),
        ("recording", "left"),
        ("frame", "right"),
        ("driver", "left"),
        ("counterpart", "left"),
        ("peak s", "right"),
        ("label", "center"),
        ("why", "left"),
    ):
        table.add_column(col, justify=just, overflow="fold")
    for r in rows:
        table.add_row(
            str(r["rank"]),
            _num(r["score"], 4),
            r["recording"],
            str(r["start_frame"]),
            r["driver"] or "",
            r["counterpart"] or "",
            _num(r["peak_t_s"], 2),
            "" if r["label"] is None else ("yes" if r["label"] else "no"),
            r["explanation"],
        )
    Console(width=max(160, Console().width)).print(table)
    if not rows:
        typer.echo("no windows" + (f" in scenario {scenario}" if scenario else ""))


@db_app.command("migrate")
def migrate_command(db: str | None = _db_option()) -> None:
    """Create the schema, or upgrade it to this riskscreen's version (writers do this themselves)."""
    from store.errors import StoreError
    from store.migrate import migrate

    try:
        rev = migrate(db)
    except StoreError as exc:
        raise fail(str(exc)) from None
    typer.echo(f"schema at revision {rev}")


@db_app.command("add")
def add_command(
    paths: list[Path] = typer.Argument(
        ..., help="Recording files or folders to catalogue.", show_default=False
    ),
    db: str | None = _db_option(),
) -> None:
    """Catalogue recordings (name, scenario, path, sha256, frames, agents) for `screen --from-db`."""
    from risk_labels.recordings import RecordingError, find_recording_files, load_recordings, recording_name
    from store.errors import StoreError
    from store.labels import file_sha256
    from store.writer import upsert_recordings

    files = []
    for p in paths:
        if not p.exists():
            raise fail(f"{p}: no such file or folder")
        files.extend(find_recording_files(p))
    if not files:
        raise fail(f"no recording files under {', '.join(map(str, paths))}")
    rows = []
    for f in sorted({f.resolve() for f in files}):
        try:
            recs = load_recordings(f)
        except (RecordingError, OSError, ValueError) as exc:
            raise fail(str(exc)) from None
        name, scenario = recording_name(f)
        rows.append(
            {
                "name": name,
                "scenario": scenario,
                "path": str(f),
                "sha256": file_sha256(f),
                "frames": int(sum(len(r.frame_ids) for r in recs)),
                "agents": int(sum(len(r.track_ids) for r in recs)),
            }
        )
    try:
        _with_writer_conn(db, lambda conn: upsert_recordings(conn, rows))
    except StoreError as exc:
        raise fail(str(exc)) from None
    typer.echo(f"catalogued {len(rows)} recordings")


def _with_writer_conn(db: str | None, fn: Any) -> Any:
    from store.engine import connect_checked, create_engine, resolve_url
    from store.migrate import migrate_engine
    from store.writer import db_errors

    engine = create_engine(resolve_url(db))
    try:
        migrate_engine(engine)
        with connect_checked(engine) as conn, db_errors(engine.url, "writing"), conn.begin():
            return fn(conn)
    finally:
        engine.dispose()


@db_app.command("rank")
def rank_command(
    db: str | None = _db_option(),
    model: str | None = typer.Option(
        None, "--model", help="Model sha256 or unique prefix (default: latest)."
    ),
) -> None:
    """Recompute `windows.rank` of a model (after service writes, or a partial run)."""
    from store.errors import StoreError
    from store.reader import pick_model
    from store.writer import rank_windows

    def go(conn: Any) -> tuple[str, int]:
        sha = pick_model(conn, model)
        return sha, rank_windows(conn, sha)

    try:
        sha, n = _with_writer_conn(db, go)
    except StoreError as exc:
        raise fail(str(exc)) from None
    typer.echo(f"model {sha[:12]}: {n} ranks updated")


@db_app.command("status")
def status_command(db: str | None = _db_option()) -> None:
    """Schema revision, row counts, models and the latest runs."""
    from store.engine import safe_url
    from store.errors import StoreError
    from store.migrate import current_revision
    from store.reader import counts, models, reading, runs

    try:
        with reading(db) as conn:
            rev, n, ms, rs = current_revision(conn), counts(conn), models(conn), runs(conn, 10)
            where = safe_url(conn.engine.url)
    except StoreError as exc:
        raise fail(str(exc)) from None
    typer.echo(f"{where}: schema revision {rev}")
    typer.echo("rows: " + ", ".join(f"{t} {c:,}" for t, c in n.items()))
    for m in ms:
        typer.echo(f"model {m['model_sha256'][:12]}: {m['windows']:,} windows, latest run {m['latest']}")
    for r in rs:
        state = f"finished {r['finished']}" if r["finished"] else "not finished"
        typer.echo(
            f"run {r['id']}: {r['command'] or ''} | started {r['started']} | {state} | "
            f"{r['windows'] if r['windows'] is not None else '?'} windows"
        )


TOP_HELP = (
    "Print the riskiest windows in the scenario database with the explanation of each score: the "
    "driver agent, the agent it conflicts with, the time of the peak, the conflict probability, "
    "the strongest baseline measures and the true label when screened from recordings."
)
TOP_EPILOG = "Example: riskscreen top --db sqlite:///out/riskscreen.db --k 20 --scenario DR_USA_Roundabout_FT"


def register(app: typer.Typer) -> None:
    """Add `top` and the `db` group to the `riskscreen` app."""
    app.command("top", help=TOP_HELP, epilog=TOP_EPILOG)(top_command)
    app.add_typer(db_app, name="db")
