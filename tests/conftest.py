"""Shared fixtures: where the real INTERACTION data lives, skipping cleanly when it is absent."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from db_support import db_url, pg_db, pg_url  # noqa: F401 - database fixtures for every test module

REPO = Path(__file__).resolve().parents[1]
DATA_ROOT = Path(os.environ.get("RISKSCREEN_DATA", REPO.parent / "shared" / "data" / "interaction"))
TRACKS = DATA_ROOT / "recorded_trackfiles"
MAPS = DATA_ROOT / "maps"
CASES = DATA_ROOT / "cases"


@pytest.fixture(scope="session")
def data_root() -> Path:
    if not TRACKS.is_dir():
        pytest.skip(f"real INTERACTION data not found at {DATA_ROOT} (set RISKSCREEN_DATA)")
    return DATA_ROOT


@pytest.fixture(scope="session")
def gl_recording_path(data_root: Path) -> Path:
    return data_root / "recorded_trackfiles" / "DR_USA_Intersection_GL" / "vehicle_tracks_000.csv.gz"
