"""compose.yaml without a container engine: its structure, then its commands run outside containers.

No Docker engine runs on these machines (and `docker compose` is not installed), so the file is
checked as data (services, healthcheck, dependencies, volumes, URLs pointing at the `db` service),
and the screening job's and the service's own commands and environment are run here, with the
container paths and the `db` host mapped to a synthetic recording and a local test database; then
the README's psql query of the top windows is run against what they wrote.
"""

from __future__ import annotations

import re
import shlex
import shutil
import subprocess
import time
from pathlib import Path

import httpx
import pytest
import sqlalchemy as sa
import yaml
from service_support import ServerProcess, make_segment
from test_screen_cli import _write_recording
from typer.testing import CliRunner

from store.engine import create_engine

REPO = Path(__file__).resolve().parents[1]
COMPOSE = yaml.safe_load((REPO / "compose.yaml").read_text())
SERVICES = COMPOSE["services"]


def _env(service: str) -> dict[str, str]:
    env = SERVICES[service].get("environment", {})
    return dict(env) if isinstance(env, dict) else dict(e.split("=", 1) for e in env)


def _expand(text: str, values: dict[str, str] | None = None) -> str:
    """Compose's ${VAR:-default} interpolation, with `values` standing in for the environment."""
    values = values or {}
    return re.sub(r"\$\{(\w+):-([^}]*)\}", lambda m: values.get(m.group(1), m.group(2)), text)


def test_compose_defines_the_database_the_service_and_the_job():
    assert set(SERVICES) == {"db", "riskscreen", "screen"}
    db = SERVICES["db"]
    assert db["image"].split(":")[0] == "postgres"  # the official image
    volumes = COMPOSE["volumes"]
    mounts = [v.split(":") for v in db["volumes"]]
    assert ["pgdata", "/var/lib/postgresql/data"] in mounts and "pgdata" in volumes
    health = " ".join(db["healthcheck"]["test"])
    db_env = _env("db")
    assert "pg_isready" in health and db_env["POSTGRES_USER"] in health and db_env["POSTGRES_DB"] in health
    for name in ("riskscreen", "screen"):
        assert SERVICES[name]["depends_on"]["db"]["condition"] == "service_healthy"
        assert (REPO / SERVICES[name]["build"]["context"] / SERVICES[name]["build"]["dockerfile"]).is_file()
        for vol in SERVICES[name].get("volumes", []):
            source = vol.split(":")[0]
            assert source.startswith(("${", ".", "/")) or source in volumes, vol
    assert SERVICES["screen"]["restart"] == "no"  # one-shot
    assert SERVICES["screen"]["command"][0] == "screen"
    # both point at the db service with its user, password and database
    user, password, name = (
        db_env["POSTGRES_USER"],
        _expand(db_env["POSTGRES_PASSWORD"]),
        db_env["POSTGRES_DB"],
    )
    want = f"postgresql+psycopg://{user}:{password}@db:5432/{name}"
    assert _expand(_env("riskscreen")["RISKSCREEN_SINK"]) == want
    assert _expand(_env("screen")["RISKSCREEN_DB"]) == want


def test_compose_environment_names_real_settings():
    from service.config import env_var, knob_names

    service_vars = {env_var(k) for k in knob_names()}
    assert set(_env("riskscreen")) <= service_vars  # RISKSCREEN_SINK, RISKSCREEN_SINK_SPOOL
    spool = _env("riskscreen")["RISKSCREEN_SINK_SPOOL"]
    assert any(v.split(":")[1] == spool for v in SERVICES["riskscreen"]["volumes"])  # spool survives restarts
    import inspect

    from training.screen_cli import screen_command

    db_param = inspect.signature(screen_command).parameters["db"].default
    assert "RISKSCREEN_DB" in (db_param.envvar if isinstance(db_param.envvar, list) else [db_param.envvar])


def _readme_psql_query() -> str:
    for line in (REPO / "README.md").read_text().splitlines():
        if line.startswith("docker compose exec db psql"):
            return shlex.split(line)[-1]
    raise AssertionError("README has no `docker compose exec db psql ... -c QUERY` line")


def test_the_same_commands_outside_containers(pg_url, tmp_path):
    from riskscreen.cli import app

    root = tmp_path / "data"
    _write_recording(root / "recorded_trackfiles" / "DR_TEST_Synthetic")
    mapped = {"/data": str(root), "/out": str(tmp_path / "out")}

    def local(arg: str) -> str:
        for inside, outside in mapped.items():
            if arg == inside or arg.startswith(inside + "/"):
                return outside + arg[len(inside) :]
        return arg

    # the one-shot screening job: its command and RISKSCREEN_DB, pointed at the test database
    job = [local(a) for a in SERVICES["screen"]["command"]]
    result = CliRunner().invoke(app, job, env={"RISKSCREEN_DB": pg_url})
    assert result.exit_code == 0, result.output
    assert "17 windows -> database run" in result.output
    assert (tmp_path / "out" / "ranked.parquet").is_file()

    # the service: its command and environment; loopback and free ports instead of 0.0.0.0:8000
    args = list(SERVICES["riskscreen"]["command"])
    for flag, value in (("--host", "127.0.0.1"), ("--http-port", "0"), ("--grpc-port", "0")):
        args[args.index(flag) + 1] = value
    env = {"RISKSCREEN_SINK": pg_url, "RISKSCREEN_SINK_SPOOL": str(tmp_path / "spool")}
    server = ServerProcess([*args, "--no-warmup", "--providers", "CPUExecutionProvider"], env=env)
    try:
        server.wait_ready(timeout_s=240)
        seg = make_segment("DR_TEST_Synthetic/served@7")
        assert httpx.post(server.http_url + "/score", json=seg, timeout=60).status_code == 200
        engine = create_engine(pg_url)
        deadline = time.monotonic() + 60
        with engine.connect() as conn:
            q = sa.text("SELECT count(*) FROM windows WHERE recording = 'DR_TEST_Synthetic/served'")
            while conn.execute(q).scalar() != 1:
                assert time.monotonic() < deadline, "the service's sink did not write the result"
                time.sleep(0.2)
                conn.rollback()
        engine.dispose()
    finally:
        server.kill()

    # the README's psql query of the top windows
    if shutil.which("psql") is None:
        pytest.skip("psql is not installed")
    plain = pg_url.replace("postgresql+psycopg://", "postgresql://")
    out = subprocess.run(
        ["psql", plain, "-v", "ON_ERROR_STOP=1", "-c", _readme_psql_query()],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 0, out.stderr
    lines = [ln for ln in out.stdout.splitlines() if "|" in ln]
    assert lines[0].split("|")[0].strip() == "rank" and lines[1].split("|")[0].strip() == "1"
    assert "(17 rows)" in out.stdout  # the served segment is unranked until the next screen run
