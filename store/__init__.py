"""The scenario database: screened windows, per-agent risk, labels and the recording catalogue.

SQLAlchemy 2 Core over SQLite (embedded default, `sqlite:///out/riskscreen.db`) or PostgreSQL
(`postgresql+psycopg://...`), versioned by Alembic (`store/alembic/`). This package imports
nothing else of riskscreen, and nothing heavy at import time: stages import it inside their
commands, the service only with `--sink`.

- `store.migrate.migrate(url)`: create / upgrade the schema.
- `store.writer.WindowWriter(url, RunInfo(...))`: streaming upserts of ranked rows.
- `store.labels.LabelWriter(url)`: per-agent-frame labels in bulk.
- `store.reader.top_windows(url, k, scenario=None)`: the riskiest windows with their explanation.
- `store.screen.open_screen_writer(url, meta, files)`: what `riskscreen screen --db` calls.
"""

from store.config import ENV_URL, StoreConfig
from store.errors import BadURL, SchemaError, SchemaTooNew, StoreError, Unreachable, WriteError

__all__ = [
    "ENV_URL",
    "BadURL",
    "SchemaError",
    "SchemaTooNew",
    "StoreConfig",
    "StoreError",
    "Unreachable",
    "WriteError",
    "migrate",
]


def migrate(url: str | None = None) -> str:
    """Create or upgrade the schema of `url` (or RISKSCREEN_DB) to this version's head; the revision."""
    from store.migrate import migrate as _migrate

    return _migrate(url)
