"""Initial schema: recordings, screen_runs, windows, agent_risk, labels.

Revision ID: 0001
Revises:
Create Date: 2026-12-16
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

from store.types import FloatArray, bigint_pk, name_text

revision = "0001"
down_revision = None
branch_labels = None
depends_on = None

FLOATS = (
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


def upgrade() -> None:
    now = sa.func.now()
    op.create_table(
        "recordings",
        sa.Column("name", name_text(), nullable=False),
        sa.Column("scenario", sa.Text, nullable=True),
        sa.Column("path", sa.Text, nullable=True),
        sa.Column("sha256", sa.String(64), nullable=True),
        sa.Column("frames", sa.Integer, nullable=True),
        sa.Column("agents", sa.Integer, nullable=True),
        sa.Column("added", sa.DateTime(timezone=True), nullable=False, server_default=now),
        sa.PrimaryKeyConstraint("name", name="pk_recordings"),
    )
    op.create_table(
        "screen_runs",
        sa.Column("id", bigint_pk(), nullable=False, autoincrement=True),
        sa.Column("model_sha256", sa.String(64), nullable=False),
        sa.Column("model_path", sa.Text, nullable=True),
        sa.Column("config", sa.JSON, nullable=True),
        sa.Column("command", sa.Text, nullable=True),
        sa.Column("started", sa.DateTime(timezone=True), nullable=False),
        sa.Column("finished", sa.DateTime(timezone=True), nullable=True),
        sa.Column("windows", sa.Integer, nullable=True),
        sa.PrimaryKeyConstraint("id", name="pk_screen_runs"),
    )
    op.create_table(
        "windows",
        sa.Column("id", bigint_pk(), nullable=False, autoincrement=True),
        sa.Column("run_id", sa.BigInteger, nullable=False),
        sa.Column("model_sha256", sa.String(64), nullable=False),
        sa.Column("recording", name_text(), nullable=False),
        sa.Column("start_frame", sa.Integer, nullable=False),
        sa.Column("scenario", sa.Text),
        sa.Column("driver", sa.Text),
        sa.Column("counterpart", sa.Text),
        sa.Column("conflict_pair", sa.Text),
        sa.Column("n_agents", sa.Integer),
        *(sa.Column(c, sa.Double) for c in FLOATS),
        sa.Column("label", sa.Boolean),
        sa.Column("rank", sa.Integer),
        sa.Column("extra", sa.JSON),
        sa.Column("scored_at", sa.DateTime(timezone=True), nullable=False, server_default=now),
        sa.PrimaryKeyConstraint("id", name="pk_windows"),
        sa.ForeignKeyConstraint(["run_id"], ["screen_runs.id"], name="fk_windows_run_id", ondelete="CASCADE"),
        sa.UniqueConstraint("model_sha256", "recording", "start_frame", name="uq_windows_key"),
    )
    op.create_index("ix_windows_run", "windows", ["run_id"])
    op.create_table(
        "agent_risk",
        sa.Column("id", bigint_pk(), nullable=False, autoincrement=True),
        sa.Column("window_id", sa.BigInteger, nullable=False),
        sa.Column("agent_id", sa.Text, nullable=False),
        sa.Column("valid", sa.Boolean, nullable=False),
        sa.Column("peak_risk", sa.Double),
        sa.Column("risk", FloatArray(1)),
        sa.Column("conflict_probability", sa.Double),
        sa.Column("trajectories", FloatArray(3)),
        sa.Column("probabilities", FloatArray(1)),
        sa.PrimaryKeyConstraint("id", name="pk_agent_risk"),
        sa.ForeignKeyConstraint(
            ["window_id"], ["windows.id"], name="fk_agent_risk_window_id", ondelete="CASCADE"
        ),
        sa.UniqueConstraint("window_id", "agent_id", name="uq_agent_risk_window_agent"),
    )
    op.create_table(
        "labels",
        sa.Column("recording", name_text(), nullable=False),
        sa.Column("track_id", sa.BigInteger, nullable=False),
        sa.Column("frame_id", sa.BigInteger, nullable=False),
        *(sa.Column(m, sa.Double) for m in ("risk", "podar", "ttc", "thw", "drac", "pet")),
        sa.PrimaryKeyConstraint("recording", "track_id", "frame_id", name="pk_labels"),
    )


def downgrade() -> None:
    for table in ("labels", "agent_risk", "windows", "screen_runs", "recordings"):
        op.drop_table(table)
