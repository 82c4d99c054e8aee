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
from model.network import INPUT_NAMES, ModelConfig, RiskPredictor, preset_for_features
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
    return preset_for_features(
        cfg.preset,
        fcfg,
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


class _Run:
    """One training run's state (model, optimiser, step, time budget, best dev FDE) and its steps:
    restore, train one epoch, validate, checkpoint."""

    def __init__(self, cfg: TrainConfig, feature_cfg: FeatureConfig, out: Path, n_train: int,
                 max_steps: int | None, info: dict[str, Any]) -> None:
        self.cfg, self.feature_cfg, self.out, self.info = cfg, feature_cfg, out, info
        torch.set_num_threads(max(1, cfg.num_threads))
        seed_everything(cfg.seed)
        self.device = pick_device(cfg.device)
        self.mcfg = model_config_for(cfg, feature_cfg)
        self.model = RiskPredictor(self.mcfg).to(self.device)
        self.opt = torch.optim.AdamW(self.model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
        self.planned = max(1, math.ceil(n_train / cfg.batch_size) * cfg.epochs)
        if max_steps is not None:
            self.planned = min(self.planned, max_steps)
        self.budget_s = cfg.max_minutes * 60.0
        self.step, self.start_epoch, self.elapsed, self.best_fde = 0, 0, 0.0, math.inf
        self.last_path, self.best_path = out / "last.pt", out / "best.pt"
        self.last_metrics: dict[str, float] = {}
        self.lr = cfg.lr * lr_factor(self.progress(), cfg.warmup_fraction, cfg.min_lr_ratio)

    def restore(self) -> None:
        """`--resume`: continue the schedule, step counter and RNG of OUT/last.pt."""
        from model.checkpoint import read_checkpoint

        if not self.last_path.is_file():
            raise FileNotFoundError(f"--resume: no checkpoint {self.last_path}")
        ckpt = read_checkpoint(self.last_path, map_location=str(self.device), need_resume=True)
        if ckpt["model_config"] != dataclasses.asdict(self.mcfg):
            raise ValueError(f"--resume: {self.last_path} was trained with a different model config")
        self.model.load_state_dict(ckpt["model_state"])
        self.opt.load_state_dict(ckpt["optimizer"])
        self.step, self.start_epoch = int(ckpt["step"]), int(ckpt["epoch"])
        self.elapsed, self.best_fde = float(ckpt["elapsed_seconds"]), float(ckpt.get("best_fde", math.inf))
        self.last_metrics = dict(ckpt.get("metrics", {}))
        torch.set_rng_state(ckpt["torch_rng"].cpu())

    def progress(self) -> float:
        """Schedule progress: the larger of steps / planned and elapsed / budget."""
        p = self.step / self.planned
        if self.budget_s > 0:
            p = max(p, self.elapsed / self.budget_s)
        return p

    def out_of_budget(self) -> bool:
        return (self.budget_s > 0 and self.elapsed >= self.budget_s) or self.step >= self.planned

    def save(self, path: Path, epoch: int) -> None:
        from model.checkpoint import make_checkpoint

        torch.save(make_checkpoint(
            model_state=self.model.state_dict(), model_config=dataclasses.asdict(self.mcfg),
            preset=self.cfg.preset, feature_config=feature_config_dict(self.feature_cfg),
            train_config=dataclasses.asdict(self.cfg), optimizer=self.opt.state_dict(), step=self.step,
            epoch=epoch, elapsed_seconds=self.elapsed, best_fde=self.best_fde, metrics=self.last_metrics,
            torch_rng=torch.get_rng_state(), **self.info,
        ), path)

    def train_epoch(self, windows: list[Window], epoch: int, progress: bool) -> tuple[dict[str, float], int]:
        """One pass over the shuffled training windows: (summed loss parts, batches), skipped count."""
        from tqdm import tqdm

        cfg = self.cfg
        self.model.train()
        loader = make_loader(windows, self.feature_cfg, cfg.batch_size, shuffle=True,
                             seed=cfg.seed * 1000 + epoch, agent_bucket=cfg.agent_bucket,
                             polyline_bucket=cfg.polyline_bucket)
        sums = {"total": 0.0, "traj": 0.0, "risk": 0.0, "mode": 0.0, "conflict": 0.0, "batches": 0}
        skipped = 0
        bar = tqdm(loader, desc=f"epoch {epoch + 1}/{cfg.epochs}", unit="batch", disable=not progress,
                   leave=False)
        t_last = time.perf_counter()
        for batch in bar:
            self.lr = cfg.lr * lr_factor(self.progress(), cfg.warmup_fraction, cfg.min_lr_ratio)
            for g in self.opt.param_groups:
                g["lr"] = self.lr
            batch = to_device(batch, self.device)
            parts = wta_loss(self.model(**{k: batch[k] for k in INPUT_NAMES}), batch, cfg.loss)
            if not torch.isfinite(parts["total"]):  # never let one bad batch poison the weights
                skipped += 1
                tqdm.write(f"step {self.step}: non-finite loss, batch of {batch['recording'][:3]}... skipped")
                continue
            self.opt.zero_grad(set_to_none=True)
            parts["total"].backward()
            torch.nn.utils.clip_grad_norm_(self.model.parameters(), cfg.grad_clip)
            self.opt.step()
            self.step += 1
            sums["batches"] += 1
            for k in ("total", "traj", "risk", "mode", "conflict"):
                sums[k] += float(parts[k].detach())
            now = time.perf_counter()
            self.elapsed += now - t_last
            t_last = now
            if self.step % cfg.log_every == 0:
                bar.set_postfix(loss=f"{sums['total'] / sums['batches']:.3f}", lr=f"{self.lr:.2e}")
            if self.out_of_budget():
                break
        bar.close()
        return sums, skipped

    def validate(self, windows: list[Window], progress: bool) -> dict[str, float]:
        """Dev metrics of the current weights (NaN without dev windows)."""
        cfg = self.cfg
        val = (evaluate_batches(self.model, windows, self.feature_cfg, cfg.batch_size, self.device, cfg.loss,
                                agent_bucket=cfg.agent_bucket, polyline_bucket=cfg.polyline_bucket,
                                progress=progress) if windows else {})
        overall = val.get("overall", {})
        names = {"val_minJointADE": "minJointADE", "val_minJointFDE": "minJointFDE",
                 "val_risk_mae": "risk_mae", "val_risk_spearman": "risk_spearman",
                 "val_conflict_auc": "conflict_auc", "val_conflict_ap": "conflict_ap", "val_loss": "loss"}
        return {k: overall.get(v, math.nan) for k, v in names.items()}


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
    """Train and validate; checkpoints `last.pt` (every epoch) and `best.pt` (lowest dev FDE)
    plus `metrics.csv` under `out_dir`. `val_windows` are the dev windows (training.splits).
    `max_steps` caps optimiser steps (tests)."""
    from tqdm import tqdm

    if not train_windows:
        raise ValueError("no training windows (is the cache empty, or every file held out?)")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    info = {"training_data": training_data, "training_recordings": list(training_recordings or []),
            "command": command}
    run = _Run(cfg, feature_cfg, out, len(train_windows), max_steps, info)
    if resume:
        run.restore()
    epochs_done = run.start_epoch
    for epoch in range(run.start_epoch, cfg.epochs):
        if run.out_of_budget():
            break
        t0 = time.perf_counter()
        sums, skipped = run.train_epoch(train_windows, epoch, progress)
        metrics = run.validate(val_windows, progress)
        n_batches = max(sums.pop("batches"), 1)
        row = {
            "epoch": epoch + 1, "step": run.step, "lr": run.lr,
            "epoch_seconds": round(time.perf_counter() - t0, 2), "elapsed_seconds": round(run.elapsed, 2),
            "skipped_batches": skipped,
            **{f"train_{k if k != 'total' else 'loss'}": v / n_batches for k, v in sums.items()},
            **metrics,
        }
        _write_metrics_row(out / "metrics.csv", row)
        run.last_metrics = {k: float(v) for k, v in row.items() if isinstance(v, int | float)}
        fde = metrics["val_minJointFDE"]
        if not val_windows or (math.isfinite(fde) and fde < run.best_fde) or not run.best_path.exists():
            run.best_fde = fde if math.isfinite(fde) else run.best_fde
            run.save(run.best_path, epoch + 1)
        run.save(run.last_path, epoch + 1)
        epochs_done = epoch + 1
        if progress:
            tqdm.write(
                f"epoch {epoch + 1}: train loss {row['train_loss']:.4f}, dev minJointADE "
                f"{metrics['val_minJointADE']:.3f} m, minJointFDE {metrics['val_minJointFDE']:.3f} m, "
                f"risk MAE {metrics['val_risk_mae']:.4f}, conflict AUC {metrics['val_conflict_auc']:.3f} "
                f"AP {metrics['val_conflict_ap']:.3f}, {row['epoch_seconds']:.0f} s"
            )
    return TrainResult(out, run.last_path, run.best_path, run.step, epochs_done, run.last_metrics,
                       run.elapsed)
