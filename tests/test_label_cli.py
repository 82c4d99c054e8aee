"""`riskscreen label`, `plot-track`, `plot-hist` end to end on the synthetic fixture.

Most tests swap in cheap fake kernels (the CLI's plumbing is under test); one subprocess test runs
the real console script with every real kernel.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow.csv as pacsv
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

import risk_labels.pipeline as pipeline
from risk_labels.pipeline import METRIC_NAMES, Metric, label_recording
from risk_labels.recordings import load_recording
from riskscreen.cli import app

FIXTURE = Path(__file__).parent / "fixtures" / "synthetic_tracks.csv"
N_ROWS = len(FIXTURE.read_text().splitlines()) - 1
runner = CliRunner()


def fake_value(states, cfg):
    """A per-frame value that depends on the frame's other agents (so batching bugs would show)."""
    _, inv, counts = np.unique(states.group, return_inverse=True, return_counts=True)
    return states.x * 0.01 + counts[inv] + cfg.grid.step


def fake_ttc(states, cfg):
    return np.where(states.vx > 5, 2.0 + 0.001 * states.y, np.inf)


FAKE = {name: Metric(name, fake_value, "1") for name in METRIC_NAMES}
FAKE["ttc"] = Metric("ttc", fake_ttc, "s")


@pytest.fixture
def fake_kernels(monkeypatch):
    monkeypatch.setattr(pipeline, "default_registry", lambda: dict(FAKE))


@pytest.fixture
def corpus(tmp_path) -> Path:
    root = tmp_path / "data"
    for scen, stem in (("SCEN_B", "vehicle_tracks_000"), ("SCEN_A", "vehicle_tracks_001")):
        (root / scen).mkdir(parents=True)
        (root / scen / f"{stem}.csv").write_text(FIXTURE.read_text())
    return root


def run(*args: str):
    result = runner.invoke(app, [str(a) for a in args])
    assert "Traceback" not in result.output
    return result


def test_label_writes_parquet_with_expected_rows_and_values(fake_kernels, tmp_path):
    out = tmp_path / "labels.parquet"
    result = run("label", FIXTURE, "--out", out)
    assert result.exit_code == 0, result.output
    table = pq.read_table(out)
    assert table.column_names == ["recording", "track_id", "frame_id", *METRIC_NAMES]
    assert table.num_rows == N_ROWS
    rec = load_recording(FIXTURE)
    expected = label_recording(rec, None, METRIC_NAMES, registry=FAKE)
    a, t = np.nonzero(rec.valid)
    for name in METRIC_NAMES:
        np.testing.assert_array_equal(table.column(name).to_numpy(), expected[name][a, t])
    assert f"{N_ROWS:,} rows" in result.output and "1 files" in result.output


def test_label_parquet_records_version_and_config(fake_kernels, tmp_path):
    from risk_labels.config import RiskLabelConfig, config_hash, load_config
    from risk_labels.pipeline import read_label_metadata
    from riskscreen import __version__

    out = tmp_path / "labels.parquet"
    assert run("label", FIXTURE, "--out", out, "-m", "risk,ttc", "--set", "grid.step=0.3").exit_code == 0
    meta = read_label_metadata(out)
    cfg = load_config(RiskLabelConfig, None, {"grid.step": 0.3})
    assert meta["version"] == __version__ and meta["metrics"] == ["risk", "ttc"]
    assert meta["risk_config_hash"] == config_hash(cfg) != config_hash(RiskLabelConfig())
    assert meta["risk_config"]["grid"]["step"] == 0.3 and meta["units"] == {"risk": "1", "ttc": "s"}


def test_csv_output_matches_parquet_and_keeps_inf(fake_kernels, tmp_path):
    assert run("label", FIXTURE, "--out", tmp_path / "a.parquet").exit_code == 0
    assert run("label", FIXTURE, "--out", tmp_path / "a.csv", "--csv").exit_code == 0
    pt = pq.read_table(tmp_path / "a.parquet")
    ct = pacsv.read_csv(tmp_path / "a.csv")
    assert ct.column_names == pt.column_names
    for name in pt.column_names:
        assert ct.column(name).to_pylist() == pt.column(name).to_pylist()
    assert np.isinf(ct.column("ttc").to_numpy()).any()


def test_metrics_subset_config_overrides_and_workers(fake_kernels, corpus, tmp_path):
    toml = tmp_path / "risk.toml"
    toml.write_text("[grid]\nstep = 0.5\n")
    one = tmp_path / "one.parquet"
    two = tmp_path / "two.parquet"
    assert run("label", corpus, "-o", one, "--metrics", "ttc,risk", "--config", toml).exit_code == 0
    res = run("label", corpus, "-o", two, "--metrics", "risk,ttc", "--set", "grid.step=0.5", "--workers", "2")
    assert res.exit_code == 0, res.output
    t1, t2 = pq.read_table(one), pq.read_table(two)
    assert t1.equals(t2)
    assert t1.column_names == ["recording", "track_id", "frame_id", "risk", "ttc"]
    assert t1.num_rows == 2 * N_ROWS
    assert list(dict.fromkeys(t1.column("recording").to_pylist())) == [
        "SCEN_A/vehicle_tracks_001",
        "SCEN_B/vehicle_tracks_000",
    ]
    rec = load_recording(FIXTURE)
    risk = t1.column("risk").to_numpy()[:N_ROWS]
    a, t = np.nonzero(rec.valid)
    _, inv, counts = np.unique(t, return_inverse=True, return_counts=True)
    np.testing.assert_allclose(risk, rec.x[a, t] * 0.01 + counts[inv] + 0.5)  # grid.step = 0.5 arrived


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["label", "nowhere/at_all.csv"], "no such file or folder"),
        (["label", str(FIXTURE), "--metrics", "risk,speed"], "unknown metric 'speed'"),
        (["label", str(FIXTURE), "--set", "drf.no_such_key=1"], "unknown key drf.no_such_key"),
        (["label", str(FIXTURE), "--set", "grid.step=fast"], "grid.step"),
        (["label", str(FIXTURE), "--config", "missing.toml"], "does not exist"),
        (["plot-track", str(FIXTURE), "--track-id", "999"], "--track-id: track_id 999 is not in"),
        (["plot-track", "nowhere.csv", "--track-id", "1"], "no such file"),
    ],
)
def test_bad_input_exits_2_with_a_clear_message(fake_kernels, tmp_path, args, message):
    result = run(*args, "--out", str(tmp_path / "o.parquet"))
    assert result.exit_code == 2, result.output
    assert message in result.output
    assert not (tmp_path / "o.parquet").exists()


def test_corrupt_rows_stop_the_run_unless_skipped(fake_kernels, tmp_path):
    lines = FIXTURE.read_text().splitlines()
    lines[12] = lines[12].replace(",car,", ",zeppelin,")
    bad = tmp_path / "S" / "vehicle_tracks_009.csv"
    bad.parent.mkdir()
    bad.write_text("\n".join(lines) + "\n")
    out = tmp_path / "o.parquet"
    result = run("label", bad, "-o", out)
    assert result.exit_code == 2
    assert "line 13" in result.output and "agent_type" in result.output and "--skip-bad-rows" in result.output
    assert not out.exists()
    result = run("label", bad, "-o", out, "--skip-bad-rows")
    assert result.exit_code == 0 and "skipped 1 bad rows" in result.output
    assert pq.read_table(out).num_rows == N_ROWS - 1


def test_help_texts_explain_the_commands():
    top = run("--help")
    assert top.exit_code == 0 and "label" in top.output and "plot-track" in top.output
    text = run("label", "--help").output
    for word in (
        "--metrics",
        "--config",
        "--set",
        "--workers",
        "--csv",
        "--skip-bad-rows",
        "recording",
        "track_id",
        "inf",
    ):
        assert word in text


def test_plot_track_and_plot_hist_write_pngs(fake_kernels, tmp_path):
    png = tmp_path / "track.png"
    result = run("plot-track", FIXTURE, "--track-id", "2", "--out", png)
    assert result.exit_code == 0, result.output
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    hist = tmp_path / "hist.png"
    result = run("plot-hist", FIXTURE, "--out", hist)
    assert result.exit_code == 0, result.output
    assert hist.read_bytes()[:4] == b"\x89PNG"
    assert "| 1/TTC (1/s) |" in result.output and "| integrated risk |" in result.output
    # from a labels file instead of recordings: same statistics
    labels = tmp_path / "l.parquet"
    assert run("label", FIXTURE, "-o", labels, "--metrics", "risk,ttc").exit_code == 0
    again = run("plot-hist", labels, "--out", tmp_path / "h2.png")
    assert again.exit_code == 0
    assert again.output.splitlines()[:4] == result.output.splitlines()[:4]


def test_plot_axes_carry_units_and_the_hist_title_names_the_data(fake_kernels, tmp_path, monkeypatch):
    import matplotlib.pyplot as plt

    import risk_labels.plots as plots

    figures = []
    monkeypatch.setattr(plt, "close", figures.append)
    assert run("plot-track", FIXTURE, "--track-id", "2", "--out", tmp_path / "t.png").exit_code == 0
    ylabels = [ax.get_ylabel() for ax in figures[-1].axes]
    assert ylabels == ["speed (m/s)", "integrated risk (m^2)", "PODAR (10 kJ)", "1/TTC (1/s)", "DRAC (m/s^2)"]
    titles = []
    monkeypatch.setattr(plots, "plot_histograms", lambda *a, title="", **k: titles.append(title))
    assert run("plot-hist", FIXTURE, "--out", tmp_path / "h.png").exit_code == 0
    assert titles[-1] == "1/TTC and integrated risk per agent-frame: 1 recording file (fixtures)"
    labels = tmp_path / "l.parquet"
    assert run("label", FIXTURE, "-o", labels, "--metrics", "risk,ttc").exit_code == 0
    assert run("plot-hist", labels, "--out", tmp_path / "h.png", "--title", "mine").exit_code == 0
    assert titles[-1] == "mine"
    assert run("plot-hist", labels, "--out", tmp_path / "h.png").exit_code == 0
    assert titles[-1].endswith(": l.parquet")


def test_console_script_labels_fixture_with_real_kernels(tmp_path):
    script = Path(sys.executable).parent / "riskscreen"
    if not script.exists():
        pytest.skip("console script not installed (pip install -e .)")
    out = tmp_path / "real.parquet"
    proc = subprocess.run(
        [str(script), "label", str(FIXTURE), "--out", str(out)], capture_output=True, text=True, timeout=300
    )
    assert proc.returncode == 0, proc.stderr
    table = pq.read_table(out)
    assert table.num_rows == N_ROWS
    risk = table.column("risk").to_numpy()
    ttc = table.column("ttc").to_numpy()
    assert np.all(risk >= 0) and np.any(risk > 0)
    assert np.all(ttc >= 0) and np.isinf(ttc).any()
    follower = table.column("track_id").to_numpy() == 2
    assert np.isfinite(ttc[follower]).any()  # it closes in on its slower leader
    for name in METRIC_NAMES:
        assert not np.isnan(table.column(name).to_numpy()).any()
