"""StoreConfig: the store's tunable constants (defaults here, `RISKSCREEN_DB_<FIELD>` on top)."""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Mapping

ENV_URL = "RISKSCREEN_DB"
"""Environment variable holding the database URL when no --db is given."""

ENV_PREFIX = "RISKSCREEN_DB_"


@dataclasses.dataclass(frozen=True)
class StoreConfig:
    """Knobs of the database writers and readers (units in the comments)."""

    batch_windows: int = 500  # windows (with their agents) per transaction of a WindowWriter
    connect_timeout_s: int = 5  # seconds to wait for a PostgreSQL server before reporting it unreachable
    statement_timeout_s: int = (
        120  # PostgreSQL statement timeout, s: a hung server never blocks a writer for ever
    )
    sqlite_busy_timeout_s: float = 30.0  # s a SQLite writer waits for another one's lock

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            if getattr(self, f.name) <= 0:
                raise ValueError(f"store setting {f.name} must be > 0, got {getattr(self, f.name)}")


def store_config(environ: Mapping[str, str] | None = None, **overrides) -> StoreConfig:
    """Defaults <- `RISKSCREEN_DB_<FIELD>` environment variables <- keyword overrides (None ignored)."""
    environ = os.environ if environ is None else environ
    values = {}
    for f in dataclasses.fields(StoreConfig):
        raw = environ.get(ENV_PREFIX + f.name.upper())
        if raw is not None:
            kind = int if f.type in (int, "int") else float
            try:
                values[f.name] = kind(raw)
            except ValueError:
                raise ValueError(f"{ENV_PREFIX + f.name.upper()}={raw!r}: expected a number") from None
    values.update({k: v for k, v in overrides.items() if v is not None})
    return StoreConfig(**values)
