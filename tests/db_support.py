"""Databases for the store tests: a SQLite file always, a PostgreSQL database when a server answers.

Each PostgreSQL test gets its own database `rs_test_<hex>` on the server named by
`RISKSCREEN_TEST_PG` (default: the local trust-auth server, postgres@127.0.0.1:5432/test), and
drops it afterwards. Without a server the test skips and says why; `.ci/run` sets
`RISKSCREEN_TEST_PG_REQUIRED=1`, which turns that skip into a failure.

conftest.py imports the fixtures, so every test module can ask for `db_url`, `pg_url`, `pg_db`.
"""

from __future__ import annotations

import contextlib
import os
import uuid
from collections.abc import Iterator

import pytest

ADMIN_URL = os.environ.get("RISKSCREEN_TEST_PG", "postgresql+psycopg://postgres@127.0.0.1:5432/test")
REQUIRED = os.environ.get("RISKSCREEN_TEST_PG_REQUIRED", "") not in ("", "0")


def _admin_conninfo() -> str:
    from sqlalchemy.engine import make_url

    u = make_url(ADMIN_URL)
    parts = {
        "host": u.host or "127.0.0.1",
        "port": u.port or 5432,
        "user": u.username or "postgres",
        "dbname": u.database or "postgres",
    }
    if u.password:
        parts["password"] = u.password
    return " ".join(f"{k}={v}" for k, v in parts.items())


def pg_admin() -> object:
    """An autocommit psycopg connection to the admin database; skips (or fails in CI) without a server."""
    try:
        import psycopg
    except ImportError:
        pytest.skip("psycopg is not installed (pip install 'riskscreen[db]')")
    try:
        return psycopg.connect(_admin_conninfo(), autocommit=True, connect_timeout=3)
    except psycopg.OperationalError as exc:
        reason = f"no PostgreSQL server at {ADMIN_URL} ({str(exc).strip().splitlines()[0]})"
        if REQUIRED:
            pytest.fail(reason + " but RISKSCREEN_TEST_PG_REQUIRED is set")
        pytest.skip(reason)


def db_url_for(name: str) -> str:
    from sqlalchemy.engine import make_url

    return (
        make_url(ADMIN_URL)
        .set(drivername="postgresql+psycopg", database=name)
        .render_as_string(hide_password=False)
    )


def drop_database(admin: object, name: str) -> None:
    admin.execute(f'ALTER DATABASE "{name}" ALLOW_CONNECTIONS true')
    admin.execute("SELECT pg_terminate_backend(pid) FROM pg_stat_activity WHERE datname = %s", (name,))
    admin.execute(f'DROP DATABASE IF EXISTS "{name}"')


@contextlib.contextmanager
def fresh_pg_database() -> Iterator[tuple[str, object]]:
    """(URL, admin connection) of a new, empty database, dropped afterwards."""
    admin = pg_admin()
    name = f"rs_test_{uuid.uuid4().hex[:12]}"
    admin.execute(f'CREATE DATABASE "{name}"')
    try:
        yield db_url_for(name), admin
    finally:
        with contextlib.suppress(Exception):
            drop_database(admin, name)
        admin.close()


@pytest.fixture
def pg_db() -> Iterator[tuple[str, object]]:
    """(URL, admin connection) of a fresh PostgreSQL database."""
    with fresh_pg_database() as pair:
        yield pair


@pytest.fixture
def pg_url(pg_db) -> str:
    return pg_db[0]


@pytest.fixture(params=["sqlite", "postgresql"])
def db_url(request, tmp_path) -> Iterator[str]:
    """Each test twice: on a SQLite file and on a fresh PostgreSQL database."""
    if request.param == "sqlite":
        yield f"sqlite:///{tmp_path / 'riskscreen.db'}"
        return
    with fresh_pg_database() as (url, _):
        yield url
