"""Validation in production code raises real errors: `assert` statements vanish under `python -O`."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PRODUCTION = ("risk_labels", "model", "training", "service", "store", "riskscreen")


def test_production_code_has_no_assert_statements():
    found = []
    for package in PRODUCTION:
        for path in sorted((REPO / package).rglob("*.py")):
            if "_generated" in path.parts:
                continue
            tree = ast.parse(path.read_text(), filename=str(path))
            rel = path.relative_to(REPO)
            found += [f"{rel}:{n.lineno}" for n in ast.walk(tree) if isinstance(n, ast.Assert)]
    assert not found, found


def test_server_handle_before_start_raises_a_clear_error():
    from service.config import ServiceConfig
    from service.server import ServerHandle

    handle = ServerHandle(ServiceConfig())
    for use in (lambda: handle.http_url, lambda: handle.grpc_target, lambda: handle.core,
                lambda: handle.call(lambda: None)):
        with pytest.raises(RuntimeError, match="not running"):
            use()
