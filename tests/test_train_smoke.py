"""Training: a tiny model overfits a tiny batch; `riskscreen train` on a synthetic cache writes
checkpoints and metrics, `--resume` continues the step counter; `riskscreen evaluate` reports the
model next to constant velocity."""

from __future__ import annotations

import csv
import dataclasses
from pathlib import Path

import pytest
import torch
from synthetic_windows import synthetic_windows
from typer.testing import CliRunner

from model.features import FeatureConfig
from model.network import INPUT_NAMES, RiskPredictor
from riskscreen.cli import app
from training.cache import config_hash, write_shard
from training.dataset import bucket, collate_windows
from training.losses import LossConfig, wta_loss
from training.train import TrainConfig, lr_factor, model_config_for

torch.set_num_threads(1)


def test_tiny_model_overfits_a_tiny_batch() -> None:
    fcfg = FeatureConfig()
    batch = collate_windows(synthetic_windows(4, fcfg, seed=3), fcfg, agent_bucket=1, polyline_bucket=1)
    torch.manual_seed(0)
    # no CV anchor: the synthetic agents drive at constant velocity, the anchor alone would fit them
    cfg = dataclasses.replace(
        model_config_for(TrainConfig(preset="tiny"), fcfg), dropout=0.0, cv_anchor=False
    )
    model = RiskPredictor(cfg)
    opt = torch.optim.Adam(model.parameters(), lr=1e-2)
    losses = []
    for _ in range(400):  # seeded; falls 10x in ~150 steps
        # strict winner-takes-all: the relaxed default keeps 5 % of the losing modes' error, a floor
        parts = wta_loss(model(**{k: batch[k] for k in INPUT_NAMES}), batch, LossConfig(relaxed_wta=0.0))
        opt.zero_grad()
        parts["total"].backward()
        opt.step()
        losses.append(float(parts["total"].detach()))
        if losses[-1] * 10 <= losses[0]:
            break
    assert losses[-1] * 10 <= losses[0], (losses[0], min(losses))


def test_bucket_and_schedule() -> None:
    assert [bucket(n, 8) for n in (0, 1, 8, 9, 17)] == [8, 8, 8, 16, 24]
    assert bucket(30, 8, cap=32) == 32 and bucket(33, 8, cap=32) == 33 and bucket(3, 16, cap=10) == 10
    assert lr_factor(0.0, 0.1, 0.01) < lr_factor(0.05, 0.1, 0.01) < lr_factor(0.1, 0.1, 0.01) == 1.0
    assert lr_factor(1.0, 0.1, 0.01) == pytest.approx(0.01)
    vals = [lr_factor(p / 10, 0.1, 0.01) for p in range(1, 11)]
    assert all(a >= b for a, b in zip(vals, vals[1:], strict=False))


@pytest.fixture()
def synthetic_cache(tmp_path: Path) -> Path:
    fcfg = FeatureConfig()
    cache = tmp_path / "cache"
    wins = synthetic_windows(24, fcfg, seed=1)
    for rec in sorted({w.recording for w in wins}):
        mine = [w for w in wins if w.recording == rec]
        meta = {"recordings": [rec], "feature_config_hash": config_hash(fcfg), "version": 1}
        write_shard(cache / (rec.replace("/", "__") + ".npz"), mine, meta, fcfg)
    return cache


def _steps(run: Path) -> list[int]:
    with (run / "metrics.csv").open() as fh:
        return [int(r["step"]) for r in csv.DictReader(fh)]


def test_train_checkpoint_resume_evaluate(synthetic_cache: Path, tmp_path: Path) -> None:
    runner = CliRunner()
    run = tmp_path / "run"
    base = [
        "train",
        "--cache-dir",
        str(synthetic_cache),
        "--out",
        str(run),
        "--preset",
        "tiny",
        "--batch-size",
        "4",
        "--num-threads",
        "1",
        "--set",
        "val_fraction=0.5",
        "--set",
        "log_every=1",
    ]
    res = runner.invoke(app, [*base, "--epochs", "1"])
    assert res.exit_code == 0, res.output
    assert (run / "last.pt").is_file() and (run / "best.pt").is_file() and (run / "split.json").is_file()
    first = torch.load(run / "last.pt", weights_only=False)
    assert first["epoch"] == 1 and first["step"] == 3  # 12 training windows (2 of 4 files) / batch 4
    res = runner.invoke(app, [*base, "--epochs", "2", "--resume"])
    assert res.exit_code == 0, res.output
    second = torch.load(run / "last.pt", weights_only=False)
    assert second["epoch"] == 2 and second["step"] == 6
    assert _steps(run) == [3, 6]
    assert not torch.equal(first["model_state"]["mode_queries"], second["model_state"]["mode_queries"])
    prefix = tmp_path / "eval" / "m"
    res = runner.invoke(
        app,
        [
            "evaluate",
            "--cache-dir",
            str(synthetic_cache),
            "--checkpoint",
            str(run / "best.pt"),
            "--split",
            str(run / "split.json"),
            "--out",
            str(prefix),
            "--num-threads",
            "1",
        ],
    )
    assert res.exit_code == 0, res.output
    rows = list(csv.DictReader(prefix.with_suffix(".csv").open()))
    assert {(r["scenario"], r["predictor"]) for r in rows} >= {
        ("overall", "model"),
        ("overall", "constant_velocity"),
    }
    cv = next(r for r in rows if r["scenario"] == "overall" and r["predictor"] == "constant_velocity")
    # the synthetic agents drive at constant velocity: the baseline is (almost) exact
    assert float(cv["minJointADE"]) < 1e-3 and int(cv["windows"]) == 12


def test_train_cli_errors(tmp_path: Path, synthetic_cache: Path) -> None:
    runner = CliRunner()
    res = runner.invoke(app, ["train", "--cache-dir", str(tmp_path / "empty"), "--out", str(tmp_path / "r")])
    assert res.exit_code == 2 and "no cache shards" in res.output
    res = runner.invoke(app, ["train", "--cache-dir", str(synthetic_cache), "--set", "nonsense=1"])
    assert res.exit_code == 2 and "unknown key nonsense" in res.output
    res = runner.invoke(
        app,
        [
            "train",
            "--cache-dir",
            str(synthetic_cache),
            "--out",
            str(tmp_path / "r2"),
            "--resume",
            "--preset",
            "tiny",
        ],
    )
    assert res.exit_code == 2 and "no checkpoint" in res.output


@pytest.mark.data
def test_real_windows_through_dataset_model_and_loss(data_root: Path, tmp_path: Path) -> None:
    """A real (small) recording file: cache -> batches -> tiny model -> finite loss; bucket padding
    of real features leaves the valid outputs unchanged."""
    from training.cache import build_cache
    from training.dataset import load_windows

    src = data_root / "recorded_trackfiles" / "DR_USA_Intersection_EP0" / "vehicle_tracks_007.csv.gz"
    if not src.is_file():
        pytest.skip(f"{src} not present")
    build_cache([src], tmp_path / "cache", progress=False)
    wins = load_windows(tmp_path / "cache", max_windows=8, seed=0)
    assert len(wins) == 8
    fcfg = FeatureConfig()
    tight = collate_windows(wins, fcfg, agent_bucket=1, polyline_bucket=1)
    padded = collate_windows(wins, fcfg, agent_bucket=16, polyline_bucket=32)
    assert (
        padded["agent_mask"].shape[1] % 16 == 0 and padded["map_mask"].shape[1] >= tight["map_mask"].shape[1]
    )
    torch.manual_seed(0)
    model = RiskPredictor(model_config_for(TrainConfig(preset="tiny"), fcfg)).eval()
    with torch.no_grad():
        a = model(**{k: tight[k] for k in INPUT_NAMES})
        b = model(**{k: padded[k] for k in INPUT_NAMES})
    n = tight["agent_mask"].shape[1]
    mask = tight["agent_mask"]
    torch.testing.assert_close(b["traj"][:, :n][mask], a["traj"][mask], atol=1e-4, rtol=0)
    torch.testing.assert_close(b["mode_logits"], a["mode_logits"], atol=1e-4, rtol=0)
    parts = wta_loss(a, tight, LossConfig())
    assert all(torch.isfinite(parts[k]) for k in ("total", "traj", "risk", "mode"))
    assert bool(tight["target_valid"].any()) and bool(tight["target_risk_valid"].any())


def test_load_windows_filters_and_subsamples(synthetic_cache: Path) -> None:
    from training.cache import iter_windows
    from training.dataset import load_windows

    every = load_windows(synthetic_cache)
    assert [w.segment.id for w in every] == [w.segment.id for w in iter_windows(synthetic_cache)]
    some = load_windows(synthetic_cache, max_windows=7, seed=5)
    assert len(some) == 7 and [w.segment.id for w in some] == [
        w.segment.id for w in load_windows(synthetic_cache, max_windows=7, seed=5)
    ]
    assert {w.segment.id for w in some} <= {w.segment.id for w in every}
    one = load_windows(synthetic_cache, ["SCEN_B/vehicle_tracks_001"], max_windows=100)
    assert len(one) == 6 and {w.recording for w in one} == {"SCEN_B/vehicle_tracks_001"}
