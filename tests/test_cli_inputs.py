"""Bad or incomplete inputs to the long commands: clear one-line errors (exit 2), no tracebacks,
and missing maps warned about once per scenario and recorded in the outputs' metadata."""

from __future__ import annotations

from pathlib import Path

import pytest
from typer.testing import CliRunner

from riskscreen.cli import app

FIXTURE = Path(__file__).parent / "fixtures" / "synthetic_tracks.csv"
runner = CliRunner()


def run(*args):
    result = runner.invoke(app, [str(a) for a in args])
    assert "Traceback" not in result.output
    assert result.exception is None or isinstance(result.exception, SystemExit), result.exception
    return result


def corrupt_gzip(folder: Path) -> Path:
    """The fixture gzipped with its deflate stream damaged 300 bytes in (zlib.error mid-file)."""
    import gzip

    folder.mkdir(parents=True, exist_ok=True)
    path = folder / "vehicle_tracks_000.csv.gz"
    path.write_bytes(gzip.compress(FIXTURE.read_bytes()))
    data = bytearray(path.read_bytes())
    for k in range(300, 308):
        data[k] ^= 0xFF
    path.write_bytes(bytes(data))
    return path


@pytest.fixture
def bad_gzip(tmp_path) -> Path:
    return corrupt_gzip(tmp_path / "recorded_trackfiles" / "SCEN_A")


def assert_names_the_corrupt_file(result, path: Path):
    assert result.exit_code == 2, result.output
    assert "Error:" in result.output and str(path) in result.output
    assert "corrupt or truncated gzip" in result.output


def test_label_corrupt_gzip(bad_gzip, tmp_path):
    for workers in ("1", "2"):  # through the process pool too
        result = run("label", bad_gzip.parent, "--out", tmp_path / "l.parquet", "-m", "ttc", "-j", workers)
        assert_names_the_corrupt_file(result, bad_gzip)
    assert not (tmp_path / "l.parquet").exists()


def test_plot_track_corrupt_gzip(bad_gzip, tmp_path):
    result = run("plot-track", bad_gzip, "-t", "1", "--out", tmp_path / "t.png")
    assert_names_the_corrupt_file(result, bad_gzip)


def test_build_cache_corrupt_gzip(bad_gzip, tmp_path):
    for workers in ("1", "2"):
        result = run("build-cache", bad_gzip.parent, "--cache-dir", tmp_path / "cache", "-j", workers)
        assert_names_the_corrupt_file(result, bad_gzip)


def test_screen_corrupt_gzip(bad_gzip, tmp_path):
    out = tmp_path / "r.parquet"
    result = run("screen", bad_gzip.parent, "--cache-dir", tmp_path / "cache", "--out", out)
    assert_names_the_corrupt_file(result, bad_gzip)


def test_build_cache_without_recordings_exits_2(tmp_path):
    (tmp_path / "empty").mkdir()
    result = run("build-cache", tmp_path / "empty", "--cache-dir", tmp_path / "cache")
    assert result.exit_code == 2 and "no .csv or .csv.gz recordings" in result.output


def test_plot_track_on_a_folder_says_so(tmp_path):
    folder = tmp_path / "SCEN_A"
    folder.mkdir()
    result = run("plot-track", folder, "-t", "1")
    assert result.exit_code == 2 and "is a folder" in result.output and "holds no" in result.output
    (folder / "vehicle_tracks_000.csv").write_text(FIXTURE.read_text())
    result = run("plot-track", folder, "-t", "1")
    assert result.exit_code == 2 and f"e.g. {folder / 'vehicle_tracks_000.csv'}" in result.output


def test_same_scenario_and_stem_under_two_roots_is_refused(tmp_path):
    for root in ("a", "b"):
        (tmp_path / root / "SCEN_A").mkdir(parents=True)
        (tmp_path / root / "SCEN_A" / "vehicle_tracks_000.csv").write_text(FIXTURE.read_text())
    result = run("build-cache", tmp_path / "a", tmp_path / "b", "--cache-dir", tmp_path / "cache")
    assert result.exit_code == 2 and "SCEN_A__vehicle_tracks_000.npz" in result.output
    assert str(tmp_path / "a") in result.output and str(tmp_path / "b") in result.output
    assert not (tmp_path / "cache" / "SCEN_A__vehicle_tracks_000.npz").exists()


TOY_OSM = (
    '<?xml version="1.0"?><osm><node id="1" lat="0.00002" lon="0"/><node id="2" lat="0.00002" lon="0.0001"/>'
    '<node id="3" lat="-0.00002" lon="0.0001"/><node id="4" lat="-0.00002" lon="0"/>'
    '<way id="10"><nd ref="1"/><nd ref="2"/><tag k="type" v="line_thin"/></way>'
    '<way id="11"><nd ref="4"/><nd ref="3"/><tag k="type" v="line_thin"/></way>'
    '<relation id="20"><member type="way" ref="10" role="left"/><member type="way" ref="11" role="right"/>'
    '<tag k="type" v="lanelet"/></relation></osm>'
)


@pytest.fixture
def half_mapped(tmp_path) -> Path:
    """INTERACTION layout: SCEN_A (two files) has no map, SCEN_B has one."""
    root = tmp_path / "interaction"
    for scen, stems in (("SCEN_A", ("000", "001")), ("SCEN_B", ("000",))):
        folder = root / "recorded_trackfiles" / scen
        folder.mkdir(parents=True)
        for stem in stems:
            (folder / f"vehicle_tracks_{stem}.csv").write_text(FIXTURE.read_text())
    (root / "maps").mkdir()
    (root / "maps" / "SCEN_B.osm").write_text(TOY_OSM)
    return root / "recorded_trackfiles"


def test_build_cache_warns_once_per_scenario_without_a_map(half_mapped, tmp_path):
    from training.cache import read_shard_meta

    cache = tmp_path / "cache"
    result = run("build-cache", half_mapped, "--cache-dir", cache)
    assert result.exit_code == 0, result.output
    assert result.output.count("Warning: no map for scenario") == 1
    assert "no map for scenario SCEN_A: its 2 files" in result.output
    metas = {p.name: read_shard_meta(p) for p in sorted(cache.glob("*.npz"))}
    assert [m["map_missing"] for m in metas.values()] == [True, True, False]
    assert metas["SCEN_A__vehicle_tracks_000.npz"]["map"] is None
    assert metas["SCEN_B__vehicle_tracks_000.npz"]["map"]["path"].endswith("SCEN_B.osm")


def test_require_maps_makes_a_missing_map_an_error(half_mapped, tmp_path):
    result = run("build-cache", half_mapped, "--cache-dir", tmp_path / "cache", "--require-maps")
    assert result.exit_code == 2
    assert "--require-maps: no <scenario>.osm map for SCEN_A (2 files)" in result.output
    assert not (tmp_path / "cache").exists() or not list((tmp_path / "cache").glob("*.npz"))
    result = run("screen", half_mapped, "--cache-dir", tmp_path / "c2", "--out", tmp_path / "r.parquet",
                 "--require-maps")
    assert result.exit_code == 2 and "SCEN_A" in result.output


def test_screen_records_missing_maps_in_the_ranked_table(half_mapped, tmp_path):
    from training.screen import read_ranked

    out = tmp_path / "ranked.parquet"
    result = run("screen", half_mapped, "--cache-dir", tmp_path / "cache", "--out", out)
    assert result.exit_code == 0, result.output
    assert result.output.count("Warning: no map for scenario") == 1
    table, meta = read_ranked(out)
    assert meta["maps_missing"] == ["SCEN_A"]
    assert set(table["scenario"]) == {"SCEN_A", "SCEN_B"}


def test_version_and_short_help():
    from riskscreen import __version__

    result = run("--version")
    assert result.exit_code == 0 and result.output.strip() == f"riskscreen {__version__}"
    assert run("-h").exit_code == 0 and "Commands" in run("-h").output
    assert run("build-cache", "-h").exit_code == 0


@pytest.mark.parametrize(("command", "usage"), [
    ("label", "riskscreen label [OPTIONS] PATHS..."),
    ("plot-hist", "riskscreen plot-hist [OPTIONS] PATHS..."),
    ("build-cache", "riskscreen build-cache [OPTIONS] PATHS..."),
    ("screen", "riskscreen screen [OPTIONS] [PATHS]..."),  # optional: --from-db lists them
    ("plot-track", "riskscreen plot-track [OPTIONS] RECORDING"),
    ("report", "riskscreen report [OPTIONS] RANKED"),
    ("export", "riskscreen export [OPTIONS] CHECKPOINT"),
    ("precision", "riskscreen precision [OPTIONS] MODEL"),
])
def test_usage_lines_name_the_arguments_plainly(command, usage):
    out = " ".join(run(command, "--help").output.split())
    assert usage in out and "{" not in out.split("Usage:")[1].split("\n")[0]


def test_serve_help_shows_the_defaults():
    out = " ".join(runner.invoke(app, ["serve", "--help"]).output.replace("│", " ").split())
    for text in ("(default: 8000; env RISKSCREEN_HTTP_PORT)", "(default: 50051;", "(default: 64;",
                 "(default: 8,12,16,24,32;", "(default: true; env RISKSCREEN_WARMUP)",
                 "(default: 127.0.0.1;"):
        assert text in out, text
