"""Per-agent-frame labels (`riskscreen label --db`) in bulk, one transaction per recording file.

A file's recordings are replaced whole: their rows are deleted and the new ones inserted in the
same transaction (COPY on PostgreSQL, executemany on SQLite), so a re-run, or a run killed and
started again, ends with each (recording, track_id, frame_id) exactly once. The catalogue row of
each recording (path, sha256, frames, agents) is written in that transaction too.

Input: the pyarrow tables `risk_labels.pipeline.label_file` makes (`recording, track_id,
frame_id, <metrics>`); metrics outside `store.schema.LABEL_METRICS` are refused by name.
"""

from __future__ import annotations

import contextlib
import hashlib
import io
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import sqlalchemy as sa

from store import schema as S
from store.config import StoreConfig, store_config
from store.engine import connect_checked, create_engine, resolve_url
from store.errors import WriteError
from store.migrate import migrate_engine
from store.rows import scenario_of
from store.writer import db_errors, driver_errors, upsert_recordings

KEY = ("recording", "track_id", "frame_id")


def file_sha256(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _check_columns(table: Any) -> list[str]:
    names = list(table.column_names)
    missing = [c for c in KEY if c not in names]
    if missing:
        raise WriteError(f"labels table: column(s) {', '.join(missing)} missing")
    unknown = [c for c in names if c not in KEY and c not in S.LABEL_METRICS]
    if unknown:
        raise WriteError(
            f"labels: metric(s) {', '.join(unknown)} have no column in the database "
            f"(it stores {', '.join(S.LABEL_METRICS)})"
        )
    return names


def _nan_to_null(table: Any) -> Any:
    import pyarrow as pa
    import pyarrow.compute as pc

    cols = []
    for name in table.column_names:
        col = table[name]
        if pa.types.is_floating(col.type):
            col = pc.if_else(pc.is_nan(col), pa.scalar(None, col.type), col)
        cols.append(col)
    return pa.table(cols, names=table.column_names)


def _pg_copy_csv(conn: Any, table: Any) -> None:
    """COPY a pyarrow table as CSV (vectorised encoding; NULL = empty field, inf = 'inf')."""
    import pyarrow.csv as pacsv

    buf = io.BytesIO()
    pacsv.write_csv(table, buf, pacsv.WriteOptions(include_header=False, quoting_style="needed"))
    statement = f"COPY labels ({', '.join(table.column_names)}) FROM STDIN (FORMAT csv)"
    raw = conn.connection.driver_connection
    with driver_errors(statement), raw.cursor() as cur, cur.copy(statement) as cp:
        cp.write(buf.getvalue())


class LabelWriter:
    """`write_file(path, tables)`: one labelled recording file, replaced atomically."""

    def __init__(self, url: str | None, *, cfg: StoreConfig | None = None, engine: Any = None) -> None:
        self.cfg = cfg or store_config()
        self.engine = engine if engine is not None else create_engine(resolve_url(url), self.cfg)
        self._own_engine = engine is None
        try:
            migrate_engine(self.engine)
            self.conn = connect_checked(self.engine)
        except BaseException:
            self.close()
            raise
        self.rows = 0
        self.files = 0

    def write_file(
        self,
        path: str | Path | None,
        tables: Sequence[Any],
        recordings: Sequence[Mapping[str, Any]] | None = None,
    ) -> int:
        """Replace the labels of the recordings in `tables` (one per recording of the file at
        `path`); returns the rows written. `recordings` overrides the catalogue rows."""
        import pyarrow.compute as pc

        tables = [t for t in tables if t.num_rows]
        names: list[str] = []
        infos: list[dict[str, Any]] = []
        sha = file_sha256(path) if path is not None and Path(path).is_file() else None
        for t in tables:
            _check_columns(t)
            for name in pc.unique(t["recording"]).to_pylist():
                part = t.filter(pc.equal(t["recording"], name))
                names.append(name)
                infos.append(
                    {
                        "name": name,
                        "scenario": scenario_of(name),
                        "path": str(path) if path else None,
                        "sha256": sha,
                        "frames": int(pc.count_distinct(part["frame_id"]).as_py()),
                        "agents": int(pc.count_distinct(part["track_id"]).as_py()),
                    }
                )
        if recordings is not None:
            infos = [dict(r) for r in recordings]
        n = 0
        with db_errors(self.engine.url, f"writing the labels of {path}"), self.conn.begin():
            upsert_recordings(self.conn, infos)
            if names:
                self.conn.execute(sa.delete(S.labels).where(S.labels.c.recording.in_(names)))
            for t in tables:
                cols = [c for c in t.column_names if c in KEY or c in S.LABEL_METRICS]
                t = _nan_to_null(t.select(cols))
                if self.conn.dialect.name == "postgresql":
                    _pg_copy_csv(self.conn, t)
                else:
                    self.conn.execute(sa.insert(S.labels), t.to_pylist())
                n += t.num_rows
        self.rows += n
        self.files += 1
        return n

    def close(self) -> None:
        conn = getattr(self, "conn", None)
        if conn is not None:
            with contextlib.suppress(Exception):
                conn.close()
        if self._own_engine:
            self.engine.dispose()

    def __enter__(self) -> LabelWriter:
        return self

    def __exit__(self, *_: Any) -> None:
        self.close()
