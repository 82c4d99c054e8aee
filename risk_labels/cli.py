"""`riskscreen label`, `plot-track` and `plot-hist`: the risk-label stage's commands."""

from __future__ import annotations

import time
from pathlib import Path

import typer

from risk_labels.cli_common import RECORDING_PATHS_HELP, fail, load_stage_config
from risk_labels.ray_engine import ENGINE_HELP, RAY_ADDRESS_HELP, RETRIES_HELP, Engine

METRICS_HELP = (
    "Comma-separated metrics: risk (integrated DRF x dynamic cost), podar, ttc (s), thw (s), "
    "drac (2D DRAC, m/s^2), pet (predicted PET, s)."
)
CONFIG_HELP = "TOML file overriding RiskLabelConfig defaults (sections drf, cost, grid, podar, ssm)."
SET_HELP = "Override one config value, e.g. --set grid.step=0.2 --set podar.horizon_s=3 (repeatable)."


def _config(config: Path | None, overrides: list[str] | None):
    from risk_labels.config import RiskLabelConfig

    return load_stage_config(RiskLabelConfig, config, overrides)


def _metrics(text: str) -> tuple[str, ...]:
    from risk_labels.pipeline import parse_metrics, require_kernels

    try:
        names = parse_metrics(text)
    except ValueError as exc:
        raise fail(f"--metrics: {exc}") from None
    try:
        require_kernels(names)
    except ImportError as exc:
        raise fail(str(exc)) from None
    return names


def _files(paths: list[Path]):
    from risk_labels.pipeline import collect_files

    try:
        return collect_files(paths)
    except (FileNotFoundError, ValueError) as exc:
        raise fail(str(exc)) from None


def label(
    paths: list[Path] = typer.Argument(
        ...,
        metavar="PATHS",
        help=RECORDING_PATHS_HELP,
        show_default=False,
    ),
    out: Path = typer.Option(
        Path("labels.parquet"), "--out", "-o", help="Output file (Parquet unless --csv)."
    ),
    metrics: str = typer.Option("risk,podar,ttc,thw,drac,pet", "--metrics", "-m", help=METRICS_HELP),
    config: Path | None = typer.Option(None, "--config", "-c", help=CONFIG_HELP),
    overrides: list[str] | None = typer.Option(None, "--set", help=SET_HELP),
    workers: int = typer.Option(
        1,
        "--workers",
        "-j",
        min=1,
        help="Worker processes, one file at a time each. The output is identical for any value.",
    ),
    csv: bool = typer.Option(False, "--csv", help="Write CSV instead of Parquet."),
    skip_bad_rows: bool = typer.Option(
        False,
        "--skip-bad-rows",
        help="Drop malformed rows (counted in the summary) instead of stopping at the first one.",
    ),
    db: str | None = typer.Option(None, "--db", envvar="RISKSCREEN_DB", show_default=False, help="Also write "
                                  "the labels to this database as each file is done (sqlite:///PATH or "
                                  "postgresql+psycopg://USER@HOST/DB); a re-run replaces them."),
    engine: Engine = typer.Option(Engine.local, "--engine", help=ENGINE_HELP),
    ray_address: str | None = typer.Option(None, "--ray-address", help=RAY_ADDRESS_HELP),
    retries: int = typer.Option(3, "--retries", min=0, help=RETRIES_HELP),
) -> None:
    """Label every agent at every frame with physics risk and surrogate safety measures."""
    from risk_labels.pipeline import label_files
    from risk_labels.progress import progress as progress_bar
    from risk_labels.recordings import RecordingError

    cfg = _config(config, overrides)
    names = _metrics(metrics)
    files = _files(paths)
    if engine is Engine.ray:
        from risk_labels import ray_engine

        if csv:
            raise fail("--csv: --engine ray writes partitioned Parquet only")
        try:
            summary = ray_engine.label_with_ray(files, out, cfg, names, skip_bad_rows=skip_bad_rows,
                                                address=ray_address, num_cpus=workers, max_retries=retries)
        except (ValueError, ImportError, ConnectionError) as exc:
            raise fail(str(exc)) from None
        return ray_engine.finish_cli(summary)
    started = time.perf_counter()
    bar = progress_bar(total=len(files), unit="files", desc="labelling")
    done = {"rows": 0}
    sink = None
    if db:
        from store.cli import LabelSink

        sink = LabelSink(db)  # opened before labelling: a bad URL or a down server fails at once

    def progress(result) -> None:
        if sink is not None:
            sink(result)
        done["rows"] += result.agent_frames
        bar.update(1)
        bar.set_postfix_str(f"{done['rows']:,} agent-frames")

    try:
        summary = label_files(
            files, out, cfg, names, workers=workers, csv=csv, skip_bad_rows=skip_bad_rows, progress=progress
        )
    except RecordingError as exc:
        bar.close()
        raise fail(str(exc)) from None
    bar.close()
    elapsed = time.perf_counter() - started
    rate = summary.rows / elapsed if elapsed > 0 else float("inf")
    size_mb = out.stat().st_size / 1e6
    typer.echo(
        f"labelled {summary.files} files ({summary.recordings} recordings), {summary.rows:,} rows "
        f"[{', '.join(names)}] in {elapsed:.1f} s ({rate:,.0f} agent-frames/s, {workers} workers) "
        f"-> {out} ({size_mb:.1f} MB)"
    )
    if summary.skipped_rows:
        typer.secho(f"skipped {summary.skipped_rows} bad rows (--skip-bad-rows)", fg="yellow")
    if sink is not None:
        typer.echo(sink.close())


def plot_track(
    recording: Path = typer.Argument(..., help="One recording file (csv / csv.gz).", show_default=False,
                                     metavar="RECORDING"),
    track_id: int = typer.Option(..., "--track-id", "-t", help="track_id of the agent to draw."),
    out: Path = typer.Option(Path("track.png"), "--out", "-o", help="PNG to write."),
    first_frame: int | None = typer.Option(None, "--first-frame", help="Start the plot at this frame_id."),
    last_frame: int | None = typer.Option(None, "--last-frame", help="End the plot at this frame_id."),
    title: str | None = typer.Option(None, "--title", help="Figure title (default: recording and track)."),
    config: Path | None = typer.Option(None, "--config", "-c", help=CONFIG_HELP),
    overrides: list[str] | None = typer.Option(None, "--set", help=SET_HELP),
) -> None:
    """Draw one agent's speed, integrated risk, PODAR, 1/TTC and DRAC over its track (PNG)."""
    from risk_labels.pipeline import label_recording
    from risk_labels.plots import plot_track as draw
    from risk_labels.plots import track_frames
    from risk_labels.recordings import RecordingError, find_recording_files, load_recording

    cfg = _config(config, overrides)
    if recording.is_dir():
        found = find_recording_files(recording)
        hint = f", e.g. {found[0]}" if found else " (this one holds no .csv / .csv.gz recordings)"
        raise fail(f"{recording} is a folder: plot-track draws one recording file; pass a file{hint}")
    if not recording.is_file():
        raise fail(f"{recording}: no such file")
    try:
        rec = load_recording(recording)
    except RecordingError as exc:
        raise fail(str(exc)) from None
    try:
        _, frames = track_frames(rec, track_id, first_frame, last_frame)
    except ValueError as exc:
        raise fail(f"--track-id: {exc}") from None
    labels = label_recording(rec, cfg, ("risk", "podar", "ttc", "drac"), frames=frames)
    draw(rec, labels, track_id, out, title, first_frame, last_frame)
    typer.echo(f"wrote {out}")


def _hist_values(paths: list[Path], cfg, workers: int):
    """(1/TTC, risk, what the data is) over the agent-frames of label Parquet files or of
    recordings labelled now."""
    import numpy as np
    import pyarrow.parquet as pq

    from risk_labels.pipeline import label_files
    from risk_labels.plots import inverse_ttc
    from risk_labels.recordings import RecordingError

    parquet = [p for p in paths if p.suffix == ".parquet"]
    recordings = [p for p in paths if p.suffix != ".parquet"]
    ttc, risk = [], []
    for p in parquet:
        if not p.is_file():
            raise fail(f"{p}: no such file")
        try:
            table = pq.read_table(p, columns=["ttc", "risk"])
        except Exception as exc:  # pyarrow raises several types for a bad file
            raise fail(f"{p}: cannot read labels with columns ttc and risk ({exc})") from None
        ttc.append(table.column("ttc").to_numpy())
        risk.append(table.column("risk").to_numpy())
    if recordings:
        import tempfile

        files = _files(recordings)
        with tempfile.TemporaryDirectory() as tmp:
            out = Path(tmp) / "labels.parquet"
            try:
                label_files(files, out, cfg, ("risk", "ttc"), workers=workers)
            except RecordingError as exc:
                raise fail(str(exc)) from None
            table = pq.read_table(out)
            ttc.append(table.column("ttc").to_numpy())
            risk.append(table.column("risk").to_numpy())
    sources = [p.name for p in parquet]
    if recordings:
        scenarios = sorted({f.parent.name for f in files})
        sources.append(f"{len(files)} recording file{'s' if len(files) != 1 else ''} "
                       f"({', '.join(scenarios[:3])}{', ...' if len(scenarios) > 3 else ''})")
    return inverse_ttc(np.concatenate(ttc)), np.concatenate(risk), "; ".join(sources)


def plot_hist(
    paths: list[Path] = typer.Argument(
        ...,
        metavar="PATHS",
        help="Recording files/folders to label, or label .parquet files written by `riskscreen label`.",
        show_default=False,
    ),
    out: Path = typer.Option(Path("hist.png"), "--out", "-o", help="PNG to write."),
    config: Path | None = typer.Option(None, "--config", "-c", help=CONFIG_HELP),
    overrides: list[str] | None = typer.Option(None, "--set", help=SET_HELP),
    workers: int = typer.Option(
        1, "--workers", "-j", min=1, help="Worker processes when labelling recordings."
    ),
    title: str = typer.Option("", "--title", help="Figure title (default: what is plotted, and from what)."),
) -> None:
    """Histograms of 1/TTC and integrated risk over many agent-frames, and their statistics."""
    from risk_labels.plots import STATS_HEADER, distribution_stats, plot_histograms

    cfg = _config(config, overrides)
    inv_ttc, risk, sources = _hist_values(paths, cfg, workers)
    typer.echo(STATS_HEADER)
    typer.echo(distribution_stats(inv_ttc).row("1/TTC (1/s)"))
    typer.echo(distribution_stats(risk).row("integrated risk"))
    note = (
        f"{inv_ttc.size:,} agent-frames. TTC beyond the {cfg.ssm.ttc_horizon_s:g} s horizon "
        "(ssm.ttc_horizon_s) counts as no collision course: 1/TTC = 0."
    )
    from risk_labels.plots import DEFAULT_HIST_TITLE

    title = title or f"{DEFAULT_HIST_TITLE}: {sources}"
    plot_histograms(inv_ttc, risk, out, title=title, note=note)
    typer.echo(f"wrote {out}")


LABEL_HELP = (
    "Label every agent at every frame with physics risk and surrogate safety measures.\n\n"
    "One output row per (recording, track_id, frame_id), where recording is "
    '"<scenario folder>/<file stem>", e.g. DR_USA_Roundabout_FT/vehicle_tracks_003 '
    '(case files: ".../case_<id>"). Rows are sorted by recording, track_id, frame_id, whatever --workers.\n\n'
    "Columns: risk (integrated DRF x dynamic cost, >= 0), podar (negative when every other agent moves "
    "away), ttc, thw and pet in seconds with inf for none, drac in m/s^2 (2D DRAC, 0 off a collision "
    "course).\n\n"
    "Malformed rows stop the run with the file, line and column (exit code 2) unless --skip-bad-rows.\n\n"
    "--engine ray: --out is a folder, one Parquet file per recording file (scenario=<scenario>/<stem>"
    ".parquet) plus _manifest.json; a bad file fails alone (listed, exit code 2), a re-run skips the "
    "finished files. docs/SCALE.md."
)
HIST_HELP = (
    "Histograms of 1/TTC and integrated risk over many agent-frames, and their statistics.\n\n"
    "Prints a Markdown table (mean, variance, median, share of zeros) and draws both histograms with "
    "log-scale counts: 1/TTC is sparse (median 0), integrated risk is continuous. PATHs are recordings "
    "(labelled now, risk and ttc only) or .parquet files written by `riskscreen label`."
)
LABEL_EPILOG = (
    "Example: riskscreen label ../shared/data/interaction/recorded_trackfiles --out out/labels.parquet "
    "--workers 2 --set grid.step=0.25"
)


def register(app: typer.Typer) -> None:
    """Add this stage's commands to the `riskscreen` app."""
    app.command("label", help=LABEL_HELP, epilog=LABEL_EPILOG)(label)
    app.command("plot-track")(plot_track)
    app.command("plot-hist", help=HIST_HELP)(plot_hist)
