"""Training loop: AdamW, warm-up + cosine decay, gradient clipping, per-epoch validation,
checkpoint + resume, metrics CSV, optional wall-clock / window budgets.

Budgeted runs (`max_minutes`) stay well-formed: the learning-rate schedule runs on *progress*
p = max(step / planned_steps, elapsed / budget), so the cosine reaches its floor when either the
planned epochs or the time budget ends, and the last (partial) epoch is still validated and
checkpointed. Progress and the step counter are stored in the checkpoint, so `--resume`
continues the same schedule.
"""

from __future__ import annotations

import csv
import dataclasses
import math
import random
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from model.features import FeatureConfig, feature_config_dict
from model.network import INPUT_NAMES, ModelConfig, RiskPredictor, preset_config
from training.dataset import make_loader, to_device
from training.evaluate import evaluate_batches
from training.losses import LossConfig, wta_loss
from training.windows import Window

METRICS_FIELDS = (
    "epoch",
    "step",
    "train_loss",
    "train_traj",
    "train_risk",
    "train_mode",
    "train_conflict",
    "val_loss",
    "val_minJointADE",
    "val_minJointFDE",
    "val_risk_mae",
    "val_risk_spearman",
    "val_conflict_auc",
    "val_conflict_ap",
    "lr",
    "epoch_seconds",
    "elapsed_seconds",
    "skipped_batches",
)


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """`riskscreen train` settings (paper defaults where the paper gives them)."""

    preset: str = "small"  # model preset (model.network.PRESETS)
    use_risk_cross_attention: bool = True  # False trains the paper's "w/o attn" ablation
    use_conflict_head: bool = True  # False trains the "w/o conflict head" ablation
    lr: float = 4e-4  # AdamW peak learning rate
    weight_decay: float = 1e-4
    batch_size: int = 16
    epochs: int = 8  # the paper trains 72; a CPU run uses fewer (and/or max_minutes)
    warmup_fraction: float = 0.05  # of training progress spent on a linear warm-up
    min_lr_ratio: float = 0.01  # cosine floor as a fraction of lr
    grad_clip: float = 5.0  # max global gradient norm
    seed: int = 0
    num_threads: int = 1  # torch CPU threads (1: on a shared 2-core machine 2 threads ran 3x slower)
    device: str = "auto"  # auto | cpu | cuda
    val_fraction: float = 0.15  # recording files held out as the test set (per scenario; training.splits)
    dev_fraction: float = 0.15  # of the rest: files that pick the checkpoint and fit the fused score
    holdout_scenario: str = ""  # a scenario folder left out entirely (evaluation 2); "" = none
    max_windows: int = 0  # training windows (seeded random subset); 0 = all
    max_val_windows: int = 2000  # dev windows validated per epoch (seeded random subset); 0 = all
    max_minutes: float = 0.0  # wall-clock budget for training; 0 = none
    agent_bucket: int = 8  # agent axis padded to multiples of this
    polyline_bucket: int = 16  # polyline axis padded to multiples of this
    log_every: int = 20  # steps between progress-bar loss updates
    loss: LossConfig = dataclasses.field(default_factory=LossConfig)


def model_config_for(cfg: TrainConfig, fcfg: FeatureConfig) -> ModelConfig:
    """The preset sized to the feature config (H, F, dt; attribute widths come from model.features)."""
    return preset_config(
        cfg.preset,
        history_steps=fcfg.history,
        future_steps=fcfg.future,
        hist_dt=fcfg.dt,
        use_risk_cross_attention=cfg.use_risk_cross_attention,
        use_conflict_head=cfg.use_conflict_head,
    )


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


def pick_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise ValueError("device=cuda but CUDA is not available")
    if name not in ("cpu", "cuda"):
        raise ValueError(f"device must be auto, cpu or cuda, got {name!r}")
    return torch.device(name)


def lr_factor(progress: float, warmup: float, floor: float) -> float:
    """Linear warm-up to 1 over `warmup` progress, then cosine decay to `floor` at progress 1."""
    p = min(max(progress, 0.0), 1.0)
    if warmup > 0 and p < warmup:
        return max(p / warmup, 1e-3)
    q = (p - warmup) / max(1.0 - warmup, 1e-9)
    return floor + (1.0 - floor) * 0.5 * (1.0 + math.cos(math.pi * q))


@dataclasses.dataclass
class TrainResult:
    out_dir: Path
    last_checkpoint: Path
    best_checkpoint: Path
    steps: int
    epochs_done: int
    metrics: dict[str, float]
    elapsed_seconds: float


def _write_metrics_row(path: Path, row: dict[str, Any]) -> None:
    new = not path.exists()
    with path.open("a", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=METRICS_FIELDS)
        if new:
            w.writeheader()
        w.writerow({k: row.get(k, "") for k in METRICS_FIELDS})


def train(
    train_windows: list[Window],
    val_windows: list[Window],
    cfg: TrainConfig,
    feature_cfg: FeatureConfig,
    out_dir: str | Path,
    *,
    resume: bool = False,
    training_data: str = "",
    command: str = "",
    progress: bool = True,
    max_steps: int | None = None,
    training_recordings: list[str] | None = None,
) -> TrainResult:
    """Train and validate; checkpoints `last.pt` (every epoch) and `best.pt` (lowest val FDE)
    plus `metrics.csv` under `out_dir`. `max_steps` caps optimiser steps (tests)."""
    from tqdm import tqdm

    if not train_windows:
        raise ValueError("no training windows (is the cache empty, or every file held out?)")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(max(1, cfg.num_threads))
    seed_everything(cfg.seed)
    device = pick_device(cfg.device)
    mcfg = model_config_for(cfg, feature_cfg)
    model = RiskPredictor(mcfg).to(device)
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    steps_per_epoch = math.ceil(len(train_windows) / cfg.batch_size)
    planned = max(1, steps_per_epoch * cfg.epochs)
    if max_steps is not None:
        planned = min(planned, max_steps)
    budget_s = cfg.max_minutes * 60.0
    step, start_epoch, elapsed, best_fde = 0, 0, 0.0, math.inf
    last_path, best_path = out / "last.pt", out / "best.pt"
    last_metrics: dict[str, float] = {}
    if resume:
        if not last_path.is_file():
            raise FileNotFoundError(f"--resume: no checkpoint {last_path}")
        ckpt = torch.load(last_path, map_location=device, weights_only=False)
        if ckpt["model_config"] != dataclasses.asdict(mcfg):
            raise ValueError(f"--resume: {last_path} was trained with a different model config")
        model.load_state_dict(ckpt["model_state"])
        opt.load_state_dict(ckpt["optimizer"])
        step, start_epoch = int(ckpt["step"]), int(ckpt["epoch"])
        elapsed, best_fde = float(ckpt["elapsed_seconds"]), float(ckpt.get("best_fde", math.inf))
        last_metrics = dict(ckpt.get("metrics", {}))
        torch.set_rng_state(ckpt["torch_rng"].cpu())

    def progress_now() -> float:
        p = step / planned
        if budget_s > 0:
            p = max(p, elapsed / budget_s)
        return p

    def checkpoint(path: Path, epoch: int, metrics: dict[str, float]) -> None:
        torch.save(
            {
                "model_state": model.state_dict(),
                "model_config": dataclasses.asdict(mcfg),
                "preset": cfg.preset,
                "feature_config": feature_config_dict(feature_cfg),
                "train_config": dataclasses.asdict(cfg),
                "optimizer": opt.state_dict(),
                "step": step,
                "epoch": epoch,
                "elapsed_seconds": elapsed,
                "best_fde": best_fde,
                "metrics": metrics,
                "training_data": training_data,
                "training_recordings": list(training_recordings or []),
                "command": command,
                "torch_rng": torch.get_rng_state(),
            },
            path,
        )

    def out_of_budget() -> bool:
        return (budget_s > 0 and elapsed >= budget_s) or step >= planned

    lr = cfg.lr * lr_factor(progress_now(), cfg.warmup_fraction, cfg.min_lr_ratio)
    epochs_done = start_epoch
    for epoch in range(start_epoch, cfg.epochs):
        if out_of_budget():
            break
        model.train()
        t0 = time.perf_counter()
        loader = make_loader(
            train_windows,
            feature_cfg,
            cfg.batch_size,
            shuffle=True,
            seed=cfg.seed * 1000 + epoch,
            agent_bucket=cfg.agent_bucket,
            polyline_bucket=cfg.polyline_bucket,
        )
        sums = {"total": 0.0, "traj": 0.0, "risk": 0.0, "mode": 0.0, "conflict": 0.0}
        n_batches = skipped = 0
        bar = tqdm(
            loader, desc=f"epoch {epoch + 1}/{cfg.epochs}", unit="batch", disable=not progress, leave=False
        )
        t_last = time.perf_counter()
        for batch in bar:
            lr = cfg.lr * lr_factor(progress_now(), cfg.warmup_fraction, cfg.min_lr_ratio)
            for g in opt.param_groups:
                g["lr"] = lr
            batch = to_device(batch, device)
            outputs = model(**{k: batch[k] for k in INPUT_NAMES})
            parts = wta_loss(outputs, batch, cfg.loss)
            if not torch.isfinite(parts["total"]):  # never let one bad batch poison the weights
                skipped += 1
                tqdm.write(f"step {step}: non-finite loss, batch of {batch['recording'][:3]}... skipped")
                continue
            opt.zero_grad(set_to_none=True)
            parts["total"].backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
            opt.step()
            step += 1
            n_batches += 1
            for k in sums:
                sums[k] += float(parts[k].detach())
            now = time.perf_counter()
            elapsed += now - t_last
            t_last = now
            if step % cfg.log_every == 0:
                bar.set_postfix(loss=f"{sums['total'] / n_batches:.3f}", lr=f"{lr:.2e}")
            if out_of_budget():
                break
        bar.close()
        val = (
            evaluate_batches(
                model,
                val_windows,
                feature_cfg,
                cfg.batch_size,
                device,
                cfg.loss,
                agent_bucket=cfg.agent_bucket,
                polyline_bucket=cfg.polyline_bucket,
                progress=progress,
            )
            if val_windows
            else {}
        )
        overall = val.get("overall", {})
        metrics = {
            "val_minJointADE": overall.get("minJointADE", math.nan),
            "val_minJointFDE": overall.get("minJointFDE", math.nan),
            "val_risk_mae": overall.get("risk_mae", math.nan),
            "val_risk_spearman": overall.get("risk_spearman", math.nan),
            "val_conflict_auc": overall.get("conflict_auc", math.nan),
            "val_conflict_ap": overall.get("conflict_ap", math.nan),
            "val_loss": overall.get("loss", math.nan),
        }
        row = {
            "epoch": epoch + 1,
            "step": step,
            "lr": lr,
            "epoch_seconds": round(time.perf_counter() - t0, 2),
            "elapsed_seconds": round(elapsed, 2),
            "skipped_batches": skipped,
            **{f"train_{k if k != 'total' else 'loss'}": v / max(n_batches, 1) for k, v in sums.items()},
            **metrics,
        }
        _write_metrics_row(out / "metrics.csv", row)
        last_metrics = {k: float(v) for k, v in row.items() if isinstance(v, int | float)}
        fde = metrics["val_minJointFDE"]
        if not val_windows or (math.isfinite(fde) and fde < best_fde) or not best_path.exists():
            best_fde = fde if math.isfinite(fde) else best_fde
            checkpoint(best_path, epoch + 1, last_metrics)
        checkpoint(last_path, epoch + 1, last_metrics)
        epochs_done = epoch + 1
        if progress:
            tqdm.write(
                f"epoch {epoch + 1}: train loss {row['train_loss']:.4f}, val minJointADE "
                f"{metrics['val_minJointADE']:.3f} m, minJointFDE {metrics['val_minJointFDE']:.3f} m, "
                f"risk MAE {metrics['val_risk_mae']:.4f}, conflict AUC {metrics['val_conflict_auc']:.3f} "
                f"AP {metrics['val_conflict_ap']:.3f}, {row['epoch_seconds']:.0f} s"
            )
    return TrainResult(out, last_path, best_path, step, epochs_done, last_metrics, elapsed)
