"""Reading the scenario database: the riskiest windows with their explanation, the catalogue, runs.

Reads never migrate: a database whose schema is not the current one gets a SchemaError saying
what to run (`riskscreen db migrate`), one from a newer riskscreen SchemaTooNew.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Iterator
from typing import Any

import sqlalchemy as sa

from store import schema as S
from store.config import StoreConfig
from store.engine import connect_checked, create_engine, resolve_url
from store.errors import StoreError
from store.migrate import check_schema
from store.writer import db_errors

TOP_COLUMNS: tuple[str, ...] = (
    "rank",
    "score",
    "recording",
    "scenario",
    "start_frame",
    "driver",
    "counterpart",
    "peak_t_s",
    "conflict_probability",
    "driver_peak_risk",
    "n_agents",
    "label",
    "conflict_pair",
    "min_ttc",
    "physics_risk",
    "inv_ttc",
    "inv_thw",
    "drac",
    "inv_pet",
    "podar",
    "model_no_attn",
)


@contextlib.contextmanager
def reading(url: str | None, cfg: StoreConfig | None = None) -> Iterator[Any]:
    """A checked connection to an up-to-date riskscreen database (closed afterwards)."""
    engine = create_engine(resolve_url(url), cfg)
    try:
        with connect_checked(engine) as conn, db_errors(engine.url, "reading"):
            check_schema(conn)
            yield conn
    finally:
        engine.dispose()


def models(conn: Any) -> list[dict[str, Any]]:
    """Models with windows in the database, the latest screened first."""
    w, r = S.windows, S.screen_runs
    q = (
        sa.select(
            w.c.model_sha256, sa.func.count().label("windows"), sa.func.max(r.c.started).label("latest")
        )
        .join(r, r.c.id == w.c.run_id)
        .group_by(w.c.model_sha256)
        .order_by(sa.desc("latest"))
    )
    return [dict(m._mapping) for m in conn.execute(q)]


def pick_model(conn: Any, model: str | None) -> str:
    """The model sha256 to rank by: the one given (a unique prefix is enough), else the one of the
    latest run that wrote windows."""
    known = models(conn)
    if not known:
        raise StoreError("the database holds no screened windows yet (run `riskscreen screen ... --db URL`)")
    if model is None:
        return known[0]["model_sha256"]
    hits = [m["model_sha256"] for m in known if m["model_sha256"].startswith(model.lower())]
    if len(hits) != 1:
        listing = ", ".join(f"{m['model_sha256'][:12]} ({m['windows']} windows)" for m in known)
        what = "matches no model" if not hits else "matches several models"
        raise StoreError(f"--model {model!r} {what} in the database; models: {listing}")
    return hits[0]


def top_windows(
    conn: Any, k: int = 100, scenario: str | None = None, model: str | None = None
) -> tuple[str, list[dict]]:
    """(model sha256, the `k` riskiest windows of that model), optionally of one scenario.

    `rank` is computed here (row_number over all the model's windows by score descending, NULL
    scores last, ties by recording and start frame), so it is current even for windows written
    after the last `screen` run; `driver_peak_risk` is the driver's peak in `agent_risk` when stored.
    """
    if k < 1:
        raise StoreError(f"--k must be >= 1, got {k}")
    sha = pick_model(conn, model)
    w, a = S.windows, S.agent_risk
    order = (w.c.score.desc().nulls_last(), w.c.recording, w.c.start_frame)
    ranked = (
        sa.select(w, sa.func.row_number().over(order_by=order).label("live_rank"))
        .where(w.c.model_sha256 == sha)
        .subquery()
    )
    q = (
        sa.select(ranked, a.c.peak_risk.label("driver_peak_risk"))
        .select_from(
            ranked.outerjoin(a, sa.and_(a.c.window_id == ranked.c.id, a.c.agent_id == ranked.c.driver))
        )
        .order_by(ranked.c.live_rank)
        .limit(k)
    )
    if scenario is not None:
        q = q.where(ranked.c.scenario == scenario)
    rows = []
    for rec in conn.execute(q):
        m = dict(rec._mapping)
        m["rank"] = m.pop("live_rank")
        rows.append({c: m.get(c) for c in TOP_COLUMNS} | {"explanation": explain(m)})
    return sha, rows


def _fmt(v: float) -> str:
    return "inf" if math.isinf(v) else f"{v:.3g}"


def explain(row: dict[str, Any]) -> str:
    """One line saying why a window ranks where it does (from the stored explanation columns)."""
    parts = []
    if row.get("driver"):
        s = f"agent {row['driver']}"
        if row.get("peak_t_s") is not None:
            s += f" peaks at +{row['peak_t_s']:.1f} s"
        if row.get("counterpart"):
            s += f" against agent {row['counterpart']}"
        if row.get("driver_peak_risk") is not None:
            s += f" (risk {_fmt(row['driver_peak_risk'])})"
        parts.append(s)
    if row.get("conflict_probability") is not None:
        parts.append(f"P(conflict) {row['conflict_probability']:.2f}")
    strong = [(c, row.get(c)) for c in ("inv_ttc", "podar", "drac") if row.get(c)]
    if strong:
        names = {"inv_ttc": "1/TTC", "podar": "PODAR", "drac": "DRAC"}
        parts.append(", ".join(f"{names[c]} {_fmt(v)}" for c, v in strong))
    if row.get("label"):
        pair = row.get("conflict_pair")
        parts.append("true conflict" + (f" {pair}" if pair else ""))
    return "; ".join(parts)


def catalogue(conn: Any, scenario: str | None = None) -> list[dict[str, Any]]:
    """The catalogued recordings (name order), optionally of one scenario."""
    r = S.recordings
    q = sa.select(r).order_by(r.c.name)
    if scenario is not None:
        q = q.where(r.c.scenario == scenario)
    return [dict(x._mapping) for x in conn.execute(q)]


def runs(conn: Any, limit: int = 20) -> list[dict[str, Any]]:
    r = S.screen_runs
    q = sa.select(r).order_by(r.c.id.desc()).limit(limit)
    return [dict(x._mapping) for x in conn.execute(q)]


def counts(conn: Any) -> dict[str, int]:
    return {
        t: int(conn.execute(sa.select(sa.func.count()).select_from(S.metadata.tables[t])).scalar())
        for t in S.TABLES
    }
