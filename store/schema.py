"""The scenario database schema (SQLAlchemy 2 Core), versioned by the Alembic migrations beside it.

- `recordings`: one row per recording (the catalogue): name (key), scenario, path, sha256,
  frames, agents.
- `screen_runs`: one row per `riskscreen screen` run or `riskscreen serve --sink` process: id,
  model sha256, config, command, started, finished (NULL: running, killed, or a server).
- `windows`: one row per screened window or served segment, key (model_sha256, recording,
  start_frame): run, score, rank, driver, counterpart, peak_t_s, conflict_probability, label,
  min_ttc, pet, conflict_pair and every baseline score.
- `agent_risk`: one row per agent of a window, key (window_id, agent_id): risk sequence, peak,
  conflict probability, top-K trajectories with their probabilities.
- `labels`: one row per (recording, track_id, frame_id) of `riskscreen label --db`: risk,
  podar, ttc, thw, drac, pet.

Arrays are `real[]` on PostgreSQL and JSON lists on SQLite (`store.types.FloatArray`).
`windows.recording` is the recording *name* and not a foreign key: the service sink stores segments
that are in no catalogue. Non-finite scores: NaN is stored as NULL, +inf as infinity.
`windows.rank` is 1 for the riskiest window of its model (see `store.writer.rank_windows`);
`windows.extra` keeps ranked-table columns this schema does not know yet (JSON object).
"""

from __future__ import annotations

import sqlalchemy as sa

from store.types import FloatArray, bigint_pk, name_text

SCHEMA_HEAD = "0001"
"""Alembic revision of the schema defined here (tests check the migrations produce exactly it)."""

metadata = sa.MetaData(
    naming_convention={
        "ix": "ix_%(column_0_label)s",
        "uq": "uq_%(table_name)s_%(column_0_name)s",
        "fk": "fk_%(table_name)s_%(column_0_name)s",
        "pk": "pk_%(table_name)s",
    }
)

recordings = sa.Table(
    "recordings",
    metadata,
    sa.Column("name", name_text(), primary_key=True),  # <scenario>/<file stem> (cases: .../case_<id>)
    sa.Column("scenario", sa.Text, nullable=True),
    sa.Column("path", sa.Text, nullable=True),  # recording file, as given when catalogued
    sa.Column("sha256", sa.String(64), nullable=True),  # of the recording file
    sa.Column("frames", sa.Integer, nullable=True),
    sa.Column("agents", sa.Integer, nullable=True),
    sa.Column("added", sa.DateTime(timezone=True), nullable=False, server_default=sa.func.now()),
)

screen_runs = sa.Table(
    "screen_runs",
    metadata,
    sa.Column("id", bigint_pk(), primary_key=True, autoincrement=True),
    sa.Column("model_sha256", sa.String(64), nullable=False),
    sa.Column("model_path", sa.Text, nullable=True),
    sa.Column("config", sa.JSON(none_as_null=True), nullable=True),  # screen metadata / service settings
    sa.Column("command", sa.Text, nullable=True),
    sa.Column("started", sa.DateTime(timezone=True), nullable=False),
    sa.Column("finished", sa.DateTime(timezone=True), nullable=True),  # NULL: running, killed, or a server
    sa.Column("windows", sa.Integer, nullable=True),  # windows written by the run
)

WINDOW_FLOATS: tuple[str, ...] = (
    "score",
    "peak_t_s",
    "conflict_probability",
    "min_ttc",
    "pet",
    "physics_risk",
    "inv_ttc",
    "inv_thw",
    "drac",
    "inv_pet",
    "podar",
    "model_no_attn",
)
WINDOW_TEXTS: tuple[str, ...] = ("scenario", "driver", "counterpart", "conflict_pair")
WINDOW_INTS: tuple[str, ...] = ("n_agents", "rank")
WINDOW_BOOLS: tuple[str, ...] = ("label",)
WINDOW_KEY: tuple[str, ...] = ("model_sha256", "recording", "start_frame")
WINDOW_VALUES: tuple[str, ...] = (*WINDOW_TEXTS, *WINDOW_INTS, *WINDOW_FLOATS, *WINDOW_BOOLS)
"""Columns a writer fills from a ranked row (besides the key, the run and `extra`)."""

windows = sa.Table(
    "windows",
    metadata,
    sa.Column("id", bigint_pk(), primary_key=True, autoincrement=True),
    sa.Column("run_id", sa.BigInteger, sa.ForeignKey("screen_runs.id", ondelete="CASCADE"), nullable=False),
    sa.Column("model_sha256", sa.String(64), nullable=False),
    sa.Column("recording", name_text(), nullable=False),
    sa.Column("start_frame", sa.Integer, nullable=False),
    sa.Column("scenario", sa.Text),
    sa.Column("driver", sa.Text),  # agent whose predicted risk peaks highest
    sa.Column("counterpart", sa.Text),  # agent the driver conflicts with
    sa.Column("conflict_pair", sa.Text),  # ground-truth pair 'id1|id2' (screen only)
    sa.Column("n_agents", sa.Integer),
    *(sa.Column(c, sa.Double) for c in WINDOW_FLOATS),
    sa.Column("label", sa.Boolean),  # FLUID conflict in the true future (screen only)
    sa.Column("rank", sa.Integer),  # 1 = riskiest window of this model; NULL until ranked
    sa.Column("extra", sa.JSON(none_as_null=True)),  # ranked-table columns this schema has no column for
    sa.Column("scored_at", sa.DateTime(timezone=True), nullable=False, server_default=sa.func.now()),
    sa.UniqueConstraint(*WINDOW_KEY, name="uq_windows_key"),
)
sa.Index("ix_windows_run", windows.c.run_id)  # the key's unique index serves the per-model reads

agent_risk = sa.Table(
    "agent_risk",
    metadata,
    sa.Column("id", bigint_pk(), primary_key=True, autoincrement=True),
    sa.Column("window_id", sa.BigInteger, sa.ForeignKey("windows.id", ondelete="CASCADE"), nullable=False),
    sa.Column("agent_id", sa.Text, nullable=False),
    sa.Column("valid", sa.Boolean, nullable=False),  # real at the last history frame
    sa.Column("peak_risk", sa.Double),  # max over the future of `risk`
    sa.Column("risk", FloatArray(1)),  # (F,) mode-weighted future risk, label units
    sa.Column("conflict_probability", sa.Double),
    sa.Column("trajectories", FloatArray(3)),  # (K, F, 2) top-K futures, input coordinates
    sa.Column("probabilities", FloatArray(1)),  # (K,) their probabilities
    sa.UniqueConstraint("window_id", "agent_id", name="uq_agent_risk_window_agent"),
)

LABEL_METRICS: tuple[str, ...] = ("risk", "podar", "ttc", "thw", "drac", "pet")

labels = sa.Table(
    "labels",
    metadata,
    sa.Column("recording", name_text(), primary_key=True),
    sa.Column("track_id", sa.BigInteger, primary_key=True),
    sa.Column("frame_id", sa.BigInteger, primary_key=True),
    *(sa.Column(m, sa.Double) for m in LABEL_METRICS),
)

TABLES: tuple[str, ...] = ("recordings", "screen_runs", "windows", "agent_risk", "labels")
