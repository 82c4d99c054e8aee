"""Errors of the store: each names what was wrong (the URL, the server, the schema) and what to do."""

from __future__ import annotations


class StoreError(Exception):
    """Base class: any database problem riskscreen reports instead of a traceback."""


class BadURL(StoreError, ValueError):
    """The database URL cannot be used (syntax, unsupported backend or driver, missing)."""


class Unreachable(StoreError, ConnectionError):
    """The server (or SQLite file) cannot be opened: refused, unknown host, no such database, ..."""


class SchemaError(StoreError):
    """The database's schema is not one this riskscreen can use."""


class SchemaTooNew(SchemaError):
    """The database was migrated by a newer riskscreen (a revision this version does not know)."""


class WriteError(StoreError):
    """Rows given to a writer are malformed (a missing or mistyped column, named in the message)."""
