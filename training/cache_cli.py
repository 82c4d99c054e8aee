"""`riskscreen build-cache`: cut recordings into training windows with risk targets, cached as npz shards."""

from __future__ import annotations

import time
from pathlib import Path

import typer

from risk_labels.cli_common import (
    RECORDING_PATHS_HELP,
    REQUIRE_MAPS_HELP,
    check_maps,
    fail,
    load_stage_config,
    require_inputs,
)
from risk_labels.ray_engine import ENGINE_HELP, RAY_ADDRESS_HELP, RETRIES_HELP, Engine


def build_cache_command(
    paths: list[Path] = typer.Argument(
        ...,
        metavar="PATHS",
        help=RECORDING_PATHS_HELP,
        show_default=False,
    ),
    cache_dir: Path = typer.Option(
        Path(".cache/windows"),
        "--cache-dir",
        help="Where the shards go (one .npz per recording file; keep it git-ignored).",
    ),
    labels: Path | None = typer.Option(
        None,
        "--labels",
        help="Reuse a `riskscreen label` table (Parquet or CSV "
        "with recording, track_id, frame_id, risk, ...) instead of recomputing "
        "the physics labels.",
    ),
    workers: int = typer.Option(
        1, "--workers", "-j", min=1, help="Worker processes, one file at a time each."
    ),
    maps: Path | None = typer.Option(
        None,
        "--maps",
        help="Folder of <scenario>.osm Lanelet2 maps (default: the "
        "maps/ folder beside recorded_trackfiles/; windows without a map get no "
        "polylines).",
    ),
    config: Path | None = typer.Option(
        None,
        "--config",
        "-c",
        help="TOML overriding RiskLabelConfig (risk labels; only used when --labels is not given).",
    ),
    feature_config: Path | None = typer.Option(
        None,
        "--feature-config",
        help="TOML overriding FeatureConfig (history, future, max_agents, map_radius_m, ...).",
    ),
    force: bool = typer.Option(False, "--force", help="Rebuild shards even when they are up to date."),
    require_maps: bool = typer.Option(False, "--require-maps", help=REQUIRE_MAPS_HELP),
    engine: Engine = typer.Option(Engine.local, "--engine", help=ENGINE_HELP),
    ray_address: str | None = typer.Option(None, "--ray-address", help=RAY_ADDRESS_HELP),
    retries: int = typer.Option(3, "--retries", min=0, help=RETRIES_HELP),
) -> None:
    """Build the window cache that `riskscreen train` reads.

    Windows: 10 history + 30 future frames, one every 10 frames; agents present at the last history
    frame (the max_agents nearest to the scene centre when more); future integrated-risk targets
    from the physics labels. A shard is rebuilt only when its recording, configs, labels table or
    map changed.
    """
    from model.features import FeatureConfig
    from risk_labels.config import RiskLabelConfig
    from training.cache import build_cache, recording_files, scenarios_without_map

    risk_cfg = load_stage_config(RiskLabelConfig, config)
    feat_cfg = load_stage_config(FeatureConfig, feature_config)
    require_inputs(paths, maps=maps, labels=labels)
    if engine is Engine.ray:
        from risk_labels.ray_engine import finish_cli
        from training.ray_stages import build_cache_with_ray

        try:
            summary = build_cache_with_ray(paths, cache_dir, risk_cfg, feat_cfg, labels_parquet=labels,
                                           maps_dir=maps, force=force, address=ray_address,
                                           num_cpus=workers, max_retries=retries)
        except (ValueError, FileNotFoundError, ImportError, ConnectionError) as exc:
            raise fail(str(exc)) from None
        return finish_cli(summary)
    started = time.perf_counter()
    try:
        check_maps(scenarios_without_map(recording_files(paths), maps), require_maps)
        results = build_cache(
            paths,
            cache_dir,
            risk_cfg,
            feat_cfg,
            workers=workers,
            labels_parquet=labels,
            maps_dir=maps,
            force=force,
        )
    except (ValueError, FileNotFoundError) as exc:
        raise fail(str(exc)) from None
    built = [r for r in results if r.rebuilt]
    windows = sum(r.windows for r in results)
    per_file = sum(r.seconds for r in built) / len(built) if built else 0.0
    typer.echo(
        f"{len(results)} files, {windows} windows in {cache_dir} ({len(built)} rebuilt, "
        f"{len(results) - len(built)} up to date); {time.perf_counter() - started:.1f} s total, "
        f"{per_file:.2f} s per rebuilt file"
    )


def register(app: typer.Typer) -> None:
    """Add this stage's commands to the `riskscreen` app."""
    app.command("build-cache")(build_cache_command)
