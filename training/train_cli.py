"""`riskscreen train`, `evaluate`, `export`, `precision`: the predictor's commands.

torch, onnx and onnxruntime are imported inside the command functions (fast `--help`, and the
service never pulls them in through the CLI registry).
"""

from __future__ import annotations

import shlex
import sys
from pathlib import Path

import typer

from risk_labels.cli_common import fail, load_stage_config


def _load_configs(config: Path | None, overrides: list[str], feature_config: Path | None, **cli):
    """TrainConfig from defaults <- TOML <- --set KEY=VALUE <- explicit flags; FeatureConfig from TOML."""
    from model.features import FeatureConfig
    from training.train import TrainConfig

    cfg = load_stage_config(TrainConfig, config, overrides, **cli)
    return cfg, load_stage_config(FeatureConfig, feature_config)


def _check_cache(cache_dir: Path, fcfg) -> list[str]:
    """Recording names of the cache; refuses a cache built with another feature config."""
    from training.cache import config_hash, read_shard_meta
    from training.dataset import cache_recordings

    try:
        names = cache_recordings(cache_dir)
    except FileNotFoundError as exc:
        raise fail(str(exc)) from None
    want = config_hash(fcfg)
    for p in sorted(cache_dir.glob("*.npz")):
        got = read_shard_meta(p).get("feature_config_hash")
        if got is not None and got != want:
            raise fail(
                f"{p}: built with another feature config (hash {got}, expected {want}); "
                "pass the same --feature-config as build-cache or rebuild the cache"
            )
    return names


def train_command(
    cache_dir: Path = typer.Option(Path(".cache/windows"), "--cache-dir", help="Window cache (build-cache)."),
    out: Path = typer.Option(
        Path("runs/train"), "--out", "-o", help="Run folder: last.pt, best.pt, metrics.csv, split.json."
    ),
    config: Path | None = typer.Option(None, "--config", "-c", help="TOML overriding TrainConfig."),
    overrides: list[str] = typer.Option(
        [], "--set", help="TrainConfig override KEY=VALUE (repeatable), e.g. --set loss.lambda_risk=2.0."
    ),
    feature_config: Path | None = typer.Option(
        None, "--feature-config", help="TOML of FeatureConfig (must match the cache)."
    ),
    preset: str | None = typer.Option(None, "--preset", help="Model preset: small | paper | tiny."),
    epochs: int | None = typer.Option(None, "--epochs", min=1, help="Epochs (paper: 72)."),
    batch_size: int | None = typer.Option(None, "--batch-size", min=1),
    max_windows: int | None = typer.Option(
        None, "--max-windows", min=0, help="Train on a seeded random subset of this many windows."
    ),
    max_minutes: float | None = typer.Option(
        None,
        "--max-minutes",
        min=0.0,
        help="Wall-clock budget of the training steps; the cosine schedule ends with it.",
    ),
    no_risk_attention: bool = typer.Option(
        False, "--no-risk-attention", help="Train the 'w/o attn' ablation (no risk cross-attention)."
    ),
    no_conflict_head: bool = typer.Option(
        False, "--no-conflict-head", help="Train the 'w/o conflict head' ablation (no conflict loss)."
    ),
    holdout_scenario: str | None = typer.Option(
        None, "--holdout-scenario", help="Leave this scenario folder out of training entirely and make "
        "it the test set (evaluation 2: an unseen location), e.g. DR_USA_Roundabout_FT."
    ),
    device: str | None = typer.Option(None, "--device", help="auto | cpu | cuda."),
    num_threads: int | None = typer.Option(None, "--num-threads", min=1, help="torch CPU threads."),
    seed: int | None = typer.Option(None, "--seed"),
    resume: bool = typer.Option(False, "--resume", help="Continue from OUT/last.pt (same config)."),
    export: Path | None = typer.Option(None, "--export", help="Also export best.pt to this ONNX path."),
) -> None:
    """Train the risk-aware predictor on the window cache.

    Recording files are split three ways (training.splits): test (held-out files, or every file of
    --holdout-scenario) is never seen; dev picks the checkpoint (and later fits the fused score);
    the rest trains. OUT/split.json lists all three ("val" = the test files, what `screen --split`
    and `evaluate --split` read).
    """
    from training.cache import recording_file
    from training.dataset import load_windows
    from training.splits import make_split
    from training.train import train

    cfg, fcfg = _load_configs(
        config,
        overrides,
        feature_config,
        preset=preset,
        epochs=epochs,
        batch_size=batch_size,
        max_windows=max_windows,
        max_minutes=max_minutes,
        device=device,
        num_threads=num_threads,
        seed=seed,
        use_risk_cross_attention=False if no_risk_attention else None,
        use_conflict_head=False if no_conflict_head else None,
        holdout_scenario=holdout_scenario,
    )
    names = _check_cache(cache_dir, fcfg)
    try:
        split = make_split(names, cfg.holdout_scenario or None, test_fraction=cfg.val_fraction,
                           dev_fraction=cfg.dev_fraction, seed=cfg.seed)
    except ValueError as exc:
        raise fail(str(exc)) from None
    split.write(out / "split.json")
    typer.echo(f"{len(split.train)} training, {len(split.dev)} dev and {len(split.test)} test recordings"
               + (f" (test = unseen scenario {split.holdout_scenario})" if split.holdout_scenario else ""))
    train_w = load_windows(cache_dir, split.train, cfg.max_windows or None, seed=cfg.seed)
    val_w = load_windows(cache_dir, split.dev, cfg.max_val_windows or None, seed=cfg.seed + 1)
    typer.echo(f"{len(train_w)} training windows, {len(val_w)} dev windows")
    data = (
        f"{cache_dir}: {len(train_w)} training windows from {len(split.train)} recordings; checkpoint "
        f"chosen on {len(val_w)} dev windows from {len(split.dev)} other training-side recordings; "
        f"{len(split.test)} test recordings never seen"
        + (f" (scenario {split.holdout_scenario} left out)" if split.holdout_scenario else "")
    )
    try:
        res = train(
            train_w,
            val_w,
            cfg,
            fcfg,
            out,
            resume=resume,
            training_data=data,
            command=shlex.join(["riskscreen", *sys.argv[1:]]),
            training_recordings=sorted({recording_file(n) for n in split.train + split.dev}),
        )
    except (ValueError, FileNotFoundError) as exc:
        raise fail(str(exc)) from None
    typer.echo(
        f"done: {res.steps} steps, {res.epochs_done} epochs, {res.elapsed_seconds / 60:.1f} min; "
        f"checkpoints in {res.out_dir}"
    )
    if export is not None:
        from model.export import export_checkpoint

        typer.echo(f"exported {export_checkpoint(res.best_checkpoint, export)}")


def evaluate_command(
    cache_dir: Path = typer.Option(Path(".cache/windows"), "--cache-dir", help="Window cache."),
    checkpoint: Path | None = typer.Option(None, "--checkpoint", help="A training checkpoint (.pt)."),
    onnx: Path | None = typer.Option(None, "--onnx", help="An exported model (.onnx)."),
    split: Path | None = typer.Option(
        None,
        "--split",
        help="split.json of a run: evaluate its "
        "validation recordings (default: every recording of the cache).",
    ),
    recordings: list[str] = typer.Option([], "--recording", help="Only these recordings (repeatable)."),
    max_windows: int = typer.Option(0, "--max-windows", min=0, help="Seeded random subset; 0 = all."),
    batch_size: int = typer.Option(32, "--batch-size", min=1),
    out: Path = typer.Option(
        Path("runs/eval/metrics"), "--out", "-o", help="Output prefix: writes PREFIX.csv and PREFIX.md."
    ),
    num_threads: int = typer.Option(2, "--num-threads", min=1),
) -> None:
    """minJointADE/FDE (K modes), risk MAE and Spearman per scenario, against constant velocity."""
    import json

    import torch

    from model.features import FeatureConfig
    from training.dataset import load_windows
    from training.evaluate import evaluate, onnx_predictor, torch_predictor, write_tables

    if (checkpoint is None) == (onnx is None):
        raise fail("give exactly one of --checkpoint or --onnx")
    torch.set_num_threads(num_threads)
    if checkpoint is not None:
        from model.export import load_checkpoint

        try:
            model, ckpt = load_checkpoint(checkpoint)
        except (FileNotFoundError, ValueError) as exc:
            raise fail(str(exc)) from None
        fcfg = FeatureConfig(**ckpt.get("feature_config", {}))
        predict = torch_predictor(model, torch.device("cpu"))
    else:
        from model.export import read_metadata

        if not onnx.is_file():
            raise fail(f"--onnx {onnx}: no such file")
        meta = read_metadata(onnx)
        fcfg = FeatureConfig(**json.loads(meta.get("feature_config", "{}")))
        predict = onnx_predictor(onnx, threads=num_threads)
    names = _check_cache(cache_dir, fcfg)
    if split is not None:
        try:
            names = json.loads(split.read_text())["val"]
        except (OSError, KeyError, ValueError) as exc:
            raise fail(f"--split {split}: {exc}") from None
    if recordings:
        names = list(recordings)
    windows = load_windows(cache_dir, names, max_windows or None)
    if not windows:
        raise fail("no windows to evaluate")
    results = evaluate(predict, windows, fcfg, batch_size)
    csv_path, md_path = write_tables(results, out)
    typer.echo(md_path.read_text())
    typer.echo(f"wrote {csv_path} and {md_path}")


def export_command(
    checkpoint: Path = typer.Argument(..., help="A training checkpoint (.pt), e.g. runs/train/best.pt.",
                                      metavar="CHECKPOINT"),
    out: Path = typer.Option(..., "--out", "-o", help="ONNX file to write (a model card goes next to it)."),
    fit_split: Path | None = typer.Option(
        None, "--fit-split", help="split.json of the run: fit the fused scenario score on its 'dev' "
        "recordings (never the test files) and store it in the model. Without it the model has no "
        "calibrated combiner (its score is a monotone function of the predicted risk only)."
    ),
    cache_dir: Path = typer.Option(Path(".cache/windows"), "--cache-dir",
                                   help="Window cache for --fit-split."),
    fit_max_windows: int = typer.Option(0, "--fit-max-windows", min=0, help="Seeded subset of dev windows "
                                        "for the fit; 0 = all."),
) -> None:
    """Export a checkpoint to ONNX (dynamo exporter, dynamic batch/agent/polyline axes) + model card."""
    import json

    from model.export import export_checkpoint, sha256_file

    try:
        path = export_checkpoint(checkpoint, out)
    except (FileNotFoundError, ValueError) as exc:
        raise fail(str(exc)) from None
    if fit_split is not None:
        from training.fuse import fit_and_store

        try:
            dev = json.loads(fit_split.read_text())["dev"]
        except (OSError, KeyError, ValueError, TypeError) as exc:
            raise fail(f"--fit-split {fit_split}: not a split.json with a 'dev' list ({exc})") from None
        try:
            comb = fit_and_store(path, cache_dir, dev, fit_max_windows or None)
        except (FileNotFoundError, ValueError) as exc:
            raise fail(f"--fit-split: {exc}") from None
        weights = ", ".join(f"{f} {w:+.3f}" for f, w in zip(comb.features, comb.weights, strict=True))
        typer.echo(f"fused score fitted on {comb.fitted_on}: {weights}")
    typer.echo(f"wrote {path} (sha256 {sha256_file(path)}) and its model card")


def precision_command(
    model: Path = typer.Argument(..., help="An exported model (.onnx).", metavar="MODEL"),
    out: Path = typer.Option(..., "--out", "-o", help="ONNX file to write."),
    precision: str = typer.Option("fp16", "--precision", help="fp16 (weights and activations; for a "
                                  "GPU: slower on these CPUs) or int8 (dynamic quantisation of the "
                                  "weights; no faster here). Accuracy and speed: bench/bench_precision.py."),
) -> None:
    """Write a reduced-precision copy of an exported model (float32 inputs and outputs, metadata kept)."""
    from model.precision import PRECISIONS, convert

    if precision not in PRECISIONS:
        raise fail(f"--precision must be one of {', '.join(PRECISIONS)}, not {precision!r}")
    try:
        path = convert(model, out, precision)
    except (FileNotFoundError, ValueError) as exc:
        raise fail(str(exc)) from None
    typer.echo(f"wrote {path} ({precision}, {path.stat().st_size / 1e6:.2f} MB)")


def register(app: typer.Typer) -> None:
    """Add this stage's commands to the `riskscreen` app."""
    app.command("train")(train_command)
    app.command("evaluate")(evaluate_command)
    app.command("export")(export_command)
    app.command("precision")(precision_command)
