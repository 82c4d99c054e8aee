"""Column types shared by the schema and its migrations (keep them stable: migrations import them)."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import sqlalchemy as sa
from sqlalchemy.dialects import postgresql
from sqlalchemy.types import TypeDecorator


def _finite_or_none(value: Any) -> Any:
    if isinstance(value, list):
        return [_finite_or_none(v) for v in value]
    v = float(value)
    return v if math.isfinite(v) else None


class FloatArray(TypeDecorator):
    """A float array of fixed rank: `real[]` (1-D) / `real[][]` ... on PostgreSQL, JSON lists on SQLite.

    Binds numpy arrays or nested lists; non-finite values are stored as NULL elements (JSON has no
    NaN); reads back nested Python lists of floats.
    """

    impl = sa.JSON(none_as_null=True)
    cache_ok = True

    def __init__(self, dimensions: int = 1) -> None:
        super().__init__()
        self.dimensions = dimensions

    def load_dialect_impl(self, dialect: Any) -> Any:
        if dialect.name == "postgresql":
            return dialect.type_descriptor(postgresql.ARRAY(sa.REAL, dimensions=self.dimensions))
        return dialect.type_descriptor(sa.JSON(none_as_null=True))

    def process_bind_param(self, value: Any, dialect: Any) -> Any:
        if value is None:
            return None
        a = np.asarray(value, dtype=np.float64)
        return a.tolist() if np.isfinite(a).all() else _finite_or_none(a.tolist())


def pg_array_literal(value: Any) -> str | None:
    """PostgreSQL array input text of a float array (what COPY reads into real[]); NaN -> NULL."""
    if value is None:
        return None
    text = str(np.asarray(value, dtype=np.float64).tolist())
    return text.replace("[", "{").replace("]", "}").replace("nan", "NULL")


def bigint_pk() -> Any:
    """64-bit key on PostgreSQL, INTEGER on SQLite (which only auto-increments an INTEGER PRIMARY KEY)."""
    return sa.BigInteger().with_variant(sa.Integer(), "sqlite")


def name_text() -> Any:
    """Text compared by code point on both engines (PostgreSQL's "C" collation = SQLite's BINARY), so
    ties in a rank are broken in the same order as the ranked Parquet table."""
    return sa.Text().with_variant(postgresql.TEXT(collation="C"), "postgresql")
