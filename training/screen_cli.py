"""`riskscreen screen` (rank windows by predicted risk) and `riskscreen report` (metrics and plots).

onnxruntime, pyarrow and matplotlib are imported inside the command functions so `--help` stays fast.
"""

from __future__ import annotations

import json
from pathlib import Path

import typer

from risk_labels.cli_common import RECORDING_PATHS_HELP, REQUIRE_MAPS_HELP, check_maps, fail, require_inputs
from risk_labels.ray_engine import ENGINE_HELP, RAY_ADDRESS_HELP, RETRIES_HELP, Engine
from store.cli import DB_HELP, FROM_DB_HELP, catalogue_files, check_db

DEFAULT_MODEL = Path(__file__).resolve().parents[1] / "model" / "bundled" / "riskscreen-small.onnx"


def _split_names(split: Path | None, val_fraction: float | None, split_seed: int, files: list[Path]):
    """Recording names to keep (None = all): the `val` list of a split.json, or a recomputed split."""
    from risk_labels.recordings import recording_name
    from training.cache import split_by_recording

    if split is not None:
        try:
            return set(json.loads(split.read_text())["val"])
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise fail(f"--split {split}: not a split.json with a 'val' list ({exc})") from None
    if val_fraction is not None:
        try:
            _, val = split_by_recording([recording_name(f)[0] for f in files], val_fraction, seed=split_seed)
        except ValueError as exc:
            raise fail(f"--val-fraction: {exc}") from None
        return set(val)
    return None


def screen_command(
    paths: list[Path] | None = typer.Argument(None, help=RECORDING_PATHS_HELP + " Or --from-db.",
                                              show_default=False, metavar="PATHS"),
    model: Path = typer.Option(DEFAULT_MODEL, "--model", "-m", help="Exported ONNX model (default: the "
                               "bundled one)."),
    out: Path = typer.Option(Path("out/ranked.parquet"), "--out", "-o", help="Ranked table (Parquet)."),
    cache_dir: Path = typer.Option(Path(".cache/windows"), "--cache-dir", help="Window cache: shards cut "
                                   "with the model's feature config are reused, missing ones are built "
                                   "there (physics labels computed) and kept."),
    maps: Path | None = typer.Option(None, "--maps", help="Folder of <scenario>.osm maps for windows that "
                                     "must be built (default: maps/ beside recorded_trackfiles/)."),
    labels: Path | None = typer.Option(None, "--labels", help="`riskscreen label` table to reuse when "
                                       "building missing shards."),
    aggregation: str = typer.Option("fused", "--aggregation", help="Scenario score: fused (the model's "
                                    "calibrated combiner, as the service; default) or, from the per-agent "
                                    "per-step mode-weighted risk, max | mean | topk-mean (mean of the "
                                    "--top-k largest per-agent peaks)."),
    top_k: int = typer.Option(3, "--top-k", min=1, help="Agents averaged by --aggregation topk-mean."),
    batch_size: int = typer.Option(32, "--batch-size", min=1, help="Most windows per onnxruntime call (a "
                                   "batch also ends where the agent count changes once it is half full)."),
    no_attn_model: Path | None = typer.Option(None, "--no-attn-model", help="The w/o-cross-attention "
                                              "model, scored as one more method."),
    no_conflict_model: Path | None = typer.Option(None, "--no-conflict-model", help="The w/o-conflict-head "
                                                  "model, scored as one more method."),
    split: Path | None = typer.Option(None, "--split", help="split.json of a training run: keep only its "
                                      "validation recordings."),
    val_fraction: float | None = typer.Option(None, "--val-fraction", help="Keep only the validation "
                                              "files of split_by_recording over PATH (as `train` does)."),
    split_seed: int = typer.Option(0, "--split-seed", help="Seed of --val-fraction's split."),
    workers: int = typer.Option(1, "--workers", "-j", min=1, help="Processes building missing shards and "
                                "scoring windows (one onnxruntime session per model per process)."),
    threads: int = typer.Option(1, "--threads", min=1, help="onnxruntime intra-op threads per process."),
    report: Path | None = typer.Option(None, "--report", help="Also write `riskscreen report` into this "
                                       "folder (with the example figure, from --model and --cache-dir)."),
    require_maps: bool = typer.Option(False, "--require-maps", help=REQUIRE_MAPS_HELP),
    db: str | None = typer.Option(None, "--db", envvar="RISKSCREEN_DB", help=DB_HELP, show_default=False),
    from_db: str | None = typer.Option(None, "--from-db", help=FROM_DB_HELP, show_default=False),
    engine: Engine = typer.Option(Engine.local, "--engine", help=ENGINE_HELP),
    ray_address: str | None = typer.Option(None, "--ray-address", help=RAY_ADDRESS_HELP),
    retries: int = typer.Option(3, "--retries", min=0, help=RETRIES_HELP),
    parts: Path | None = typer.Option(None, "--parts", help="With --engine ray: folder of the per-recording "
                                      "partitions and manifest (default: <out stem>_parts beside --out)."),
) -> None:
    """Rank windows by predicted risk (see SCREEN_HELP)."""
    from risk_labels.recordings import find_recording_files, recording_name
    from training.cache import keeps_recording, maps_missing_in_shards, scenarios_without_map
    from training.screen import (
        OnnxScreener,
        ScreenConfig,
        ScreenJob,
        screen_metadata,
        screen_stream,
        window_shards,
    )

    try:
        cfg = ScreenConfig(aggregation=aggregation, top_k_agents=top_k, batch_size=batch_size,
                           threads=threads, workers=workers)
    except ValueError as exc:
        raise fail(str(exc)) from None
    db = check_db(db or from_db)  # fail fast: a wrong URL or a down server before any scoring
    paths = paths or (catalogue_files(from_db) if from_db else [])
    if not paths:
        raise fail("give recording PATHs, or --from-db URL")
    require_inputs(paths, maps=maps, labels=labels)
    extra_paths = {name: p for name, p in (("model_no_attn", no_attn_model),
                                           ("model_no_conflict", no_conflict_model)) if p is not None}
    try:
        scorer = OnnxScreener(model, cfg)
        extra = {name: OnnxScreener(p, cfg) for name, p in extra_paths.items()}
    except (FileNotFoundError, ValueError) as exc:
        raise fail(str(exc)) from None
    for name, other in extra.items():
        if other.feature_cfg.history != scorer.feature_cfg.history:
            raise fail(f"{other.path} ({name}) uses another history length than --model")
    files = sorted({f.resolve() for p in paths for f in find_recording_files(p)})
    if not files:
        raise fail(f"no recording files under {', '.join(map(str, paths))}")
    keep_names = _split_names(split, val_fraction, split_seed, files)

    files = [f for f in files if keeps_recording(keep_names, recording_name(f)[0])]
    if not files:
        raise fail("no recording file under PATH is in the requested split")
    overlap = sorted({recording_name(f)[0] for f in files} & scorer.training_recordings)
    if overlap:
        typer.secho(f"Warning: {len(overlap)} of the {len(files)} screened files were among the model's "
                    f"training recordings (e.g. {overlap[0]}): their scores are not a fair evaluation",
                    err=True, fg="yellow")
    try:
        check_maps(scenarios_without_map(files, maps), require_maps)
    except (FileNotFoundError, ValueError) as exc:
        raise fail(str(exc)) from None
    job = ScreenJob(model=str(model), extra={k: str(v) for k, v in extra_paths.items()}, cfg=cfg,
                    keep=None if keep_names is None else frozenset(keep_names))
    if engine is Engine.ray:
        from risk_labels.ray_engine import echo_summary
        from training.ray_stages import screen_with_ray

        try:
            cols, summary = screen_with_ray(files, cache_dir, scorer, extra, cfg,
                                            parts or out.with_name(f"{out.stem}_parts"), maps_dir=maps,
                                            labels_table=labels, keep_names=keep_names, address=ray_address,
                                            num_cpus=workers, max_retries=retries)
        except (ValueError, ImportError, ConnectionError) as exc:
            raise fail(str(exc)) from None
        echo_summary(summary)
        files = [Path(s.source) for s in summary.statuses if s.status != "failed"]
        batches = iter([(cols, 0)] if cols else [])
        no_map: list[str] = []
    else:
        summary = None
        try:
            shards = window_shards(files, cache_dir, scorer.feature_cfg, maps_dir=maps, labels_table=labels,
                                   workers=workers)
        except (FileNotFoundError, ValueError) as exc:
            raise fail(str(exc)) from None
        no_map = maps_missing_in_shards(s for s, _ in shards)
        batches = screen_stream(shards, job)
    meta = screen_metadata(scorer, extra, cfg, paths, overlap, no_map)
    n, pos, rejected, nan_scores = _stream_to_table(batches, job, out, meta, db, files)
    if rejected:
        typer.secho(f"Warning: {rejected} windows rejected by the feature builder (scored NaN, ranked last "
                    "by the report)", err=True, fg="yellow")
    if nan_scores:
        typer.secho(f"Warning: {nan_scores} windows have a NaN score (non-finite model outputs)", err=True,
                    fg="yellow")
    typer.echo(f"{n} windows from {len(files)} files, {pos} positive ({pos / n:.1%}) -> {out}")
    if report is not None:
        report_command(out, report, model=model, cache_dir=cache_dir)
    if summary is not None:
        from risk_labels.ray_engine import exit_on_failures

        exit_on_failures(summary)


def _stream_to_table(batches, job, out: Path, meta: dict, db: str | None, files: list[Path]
                     ) -> tuple[int, int, int, int]:
    """Hand each (rows, rejected) batch, as it comes (`screen_stream`: one per shard, scored in
    job.cfg.workers processes; Ray: the gathered rows), to the Parquet writer and (with --db) the
    database writer; then rank both.

    Returns (windows, positives, rejected windows, NaN scores); fails with exit 2 and no output
    file when there is no window at all.
    """
    import numpy as np

    from training.screen import EXTRA_MODELS, RANKED_COLUMNS, RankedWriter

    writer = RankedWriter(out, [*RANKED_COLUMNS, *[c for c in EXTRA_MODELS if c in job.extra]])
    sink = None
    if db:
        from store.cli import ScreenSink

        sink = ScreenSink(db, meta, files)
    n = pos = rejected = nan_scores = 0
    try:
        for cols, bad in batches:
            writer.add(cols)
            if sink is not None:
                sink.write(cols)
            n += len(cols["score"])
            pos += int(np.sum(cols["label"]))
            rejected += bad
            nan_scores += int(np.isnan(np.asarray(cols["score"], dtype=float)).sum())
    except BaseException:
        writer.abort()
        raise
    if n == 0:
        writer.abort()
        raise fail("no windows: the recordings are shorter than history + future frames")
    writer.finish(meta)
    if sink is not None:
        sink.close()
    return n, pos, rejected, nan_scores - rejected


def report_command(
    ranked: Path = typer.Argument(..., help="Table written by `riskscreen screen`.", show_default=False,
                                  metavar="RANKED"),
    out: Path = typer.Option(Path("out/report"), "--out", "-o", help="Report folder."),
    model: Path | None = typer.Option(None, "--model", "-m", help="ONNX model, for the example-window "
                                      "figure (with --cache-dir)."),
    cache_dir: Path | None = typer.Option(None, "--cache-dir", help="Window cache holding the ranked "
                                          "windows, for the example-window figure (with --model)."),
) -> None:
    """Report metrics and figures of a ranked table (see REPORT_HELP)."""
    from training.report import ReportError, make_report

    try:
        written, notes = make_report(ranked, out, model=model, cache_dir=cache_dir)
    except (FileNotFoundError, ValueError, ReportError) as exc:
        raise fail(str(exc)) from None
    for note in notes:
        typer.secho(note, err=True, fg="yellow")
    for path in written:
        typer.echo(f"wrote {path}")


SCREEN_HELP = (
    "Rank windows by the model's predicted scenario risk, beside every baseline screener.\n\n"
    "Windows: 10 history + 30 future frames, one every 10 frames. Every screener sees the history "
    "only; the label (a FLUID conflict: box TTC in [0, 2] s and observed PET in [0, 4] s for a vehicle "
    "pair in the future 3 s, parallel sideswipes excluded) comes from the ground truth.\n\n"
    "One row per window, sorted by score: rank, recording, scenario, start_frame, n_agents, score, "
    "conflict_probability, driver, counterpart, peak_t_s, label, min_ttc, pet, conflict_pair, the "
    "model's evidence (model_risk, conflict_head, pred_conflict, pred_inv_ttc), the baselines "
    "(physics_risk, inv_ttc, inv_thw, drac, inv_pet, podar) [, model_no_attn, model_no_conflict]. "
    "Windows are scored in --workers processes and written as they come. Protocol: docs/SCREENING.md."
)
SCREEN_EPILOG = (
    "Example (validation files of a run, report included): riskscreen screen "
    "../shared/data/interaction/recorded_trackfiles --split runs/train/split.json "
    "--out out/screen/val_ranked.parquet --report out/screen/report"
)
REPORT_HELP = (
    "Screening report of a `riskscreen screen` table.\n\n"
    "report.md: window counts, positive rate, and per method AUC, AP, P@100, P@1000 and the share of "
    "windows to review for 80% recall, overall and per scenario. Figures: roc_pr.png, "
    "workload_recall.png, risk_by_scenario.png and, with --model and --cache-dir, examples.png (two "
    "windows with histories, true futures, predicted top trajectories and risk)."
)
REPORT_EPILOG = (
    "Example: riskscreen report out/screen/val_ranked.parquet --out out/screen/report "
    "--model model/bundled/riskscreen-small.onnx --cache-dir .cache/windows"
)


def register(app: typer.Typer) -> None:
    """Add `screen` and `report` to the `riskscreen` app."""
    app.command("screen", help=SCREEN_HELP, epilog=SCREEN_EPILOG)(screen_command)
    app.command("report", help=REPORT_HELP, epilog=REPORT_EPILOG)(report_command)
