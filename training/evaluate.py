"""Evaluation: minJointADE / minJointFDE (K modes), risk MAE (label units) and Spearman
correlation, per scenario and overall, for the network (torch checkpoint or ONNX file) and a
constant-velocity baseline in the same table.

Definitions (per scene, then averaged over scenes; agents = those with a valid future):
- minJointADE = min over joint modes k of the mean displacement over valid (agent, step) entries;
- minJointFDE = min over k of the mean over agents of the error at each agent's last valid step;
- risk: the network's mode-probability-weighted risk (what the service reports), in label units,
  against the integrated risk of the true future, over entries whose risk label is known; MAE and
  Spearman's rank correlation over all those entries pooled;
- conflict: the conflict head's probability per real agent against "in a conflicting pair of the
  future" (FLUID rule), AUC and AP pooled over agents (NaN without both classes).
Baseline "constant velocity": one mode, every agent keeps its last observed velocity (in its own
frame); its risk is the persistence forecast (the label at the last history frame held for the
whole future), as a CV world has no other risk model of its own.
"""

from __future__ import annotations

import csv
import math
from collections import defaultdict
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from model.features import FeatureConfig, target_to_risk
from model.network import INPUT_NAMES
from training.dataset import make_loader, to_device
from training.losses import LossConfig, joint_displacement, wta_loss
from training.windows import Window

PREDICTORS = ("model", "constant_velocity")
COLUMNS = ("scenario", "predictor", "windows", "minJointADE", "minJointFDE", "risk_mae", "risk_spearman",
           "conflict_auc", "conflict_ap")


def constant_velocity(batch: dict[str, Any], future_steps: int, dt: float) -> torch.Tensor:
    """[B, N, 1, F, 2] positions in each agent's frame: last observed velocity times time."""
    v = batch["agent_hist"][:, :, -1, 2:4]  # in the agent frame (x axis = heading)
    t = torch.arange(1, future_steps + 1, dtype=v.dtype) * dt
    return (v.unsqueeze(2) * t.reshape(1, 1, -1, 1)).unsqueeze(2)


def average_ranks(a: np.ndarray) -> np.ndarray:
    """1-based ranks of `a`, tied values sharing the mean of their ranks."""
    a = np.asarray(a, dtype=np.float64)
    order = np.argsort(a, kind="stable")
    s = a[order]
    starts = np.flatnonzero(np.r_[True, s[1:] != s[:-1]])
    ends = np.r_[starts[1:], s.size]
    ranks = np.empty(a.size)
    ranks[order] = np.repeat((starts + ends + 1) / 2.0, ends - starts)
    return ranks


def spearman(a: np.ndarray, b: np.ndarray) -> float:
    """Spearman's rank correlation (Pearson of average ranks); NaN when fewer than 2 or constant.

    numpy only: scipy is not a dependency of the train extra."""
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    if len(a) < 2 or np.all(a == a[0]) or np.all(b == b[0]):
        return math.nan
    return float(np.corrcoef(average_ranks(a), average_ranks(b))[0, 1])


class _Acc:
    """Per-group accumulators of scene metrics and pooled risk pairs."""

    def __init__(self) -> None:
        self.ade: list[float] = []
        self.fde: list[float] = []
        self.windows = 0
        self.pred: list[np.ndarray] = []
        self.true: list[np.ndarray] = []
        self.loss: list[float] = []
        self.conflict_p: list[np.ndarray] = []
        self.conflict_y: list[np.ndarray] = []

    def _conflict(self) -> tuple[float, float]:
        from training.screening_metrics import average_precision, roc_auc

        y = np.concatenate(self.conflict_y) if self.conflict_y else np.zeros(0, bool)
        p = np.concatenate(self.conflict_p) if self.conflict_p else np.zeros(0)
        if y.all() or not y.any():
            return math.nan, math.nan
        return roc_auc(y, p), average_precision(y, p)

    def summary(self) -> dict[str, float]:
        p = np.concatenate(self.pred) if self.pred else np.zeros(0)
        t = np.concatenate(self.true) if self.true else np.zeros(0)
        auc, ap = self._conflict()
        return {
            "windows": self.windows,
            "minJointADE": float(np.mean(self.ade)) if self.ade else math.nan,
            "minJointFDE": float(np.mean(self.fde)) if self.fde else math.nan,
            "risk_mae": float(np.mean(np.abs(p - t))) if len(p) else math.nan,
            "risk_spearman": spearman(p, t),
            "conflict_auc": auc,
            "conflict_ap": ap,
            **({"loss": float(np.mean(self.loss))} if self.loss else {}),
        }


Predict = Callable[[dict[str, Any]], dict[str, torch.Tensor]]


def torch_predictor(model: torch.nn.Module, device: torch.device) -> Predict:
    def run(batch: dict[str, Any]) -> dict[str, torch.Tensor]:
        with torch.no_grad():
            b = to_device(batch, device)
            return {k: v.float().cpu() for k, v in model(**{n: b[n] for n in INPUT_NAMES}).items()}

    return run


def onnx_predictor(path: str | Path, threads: int = 2) -> Predict:
    from model.export import onnx_session, run_onnx

    session = onnx_session(path, threads=threads)

    def run(batch: dict[str, Any]) -> dict[str, torch.Tensor]:
        out = run_onnx(session, {n: batch[n].numpy() for n in INPUT_NAMES})
        return {k: torch.from_numpy(v) for k, v in out.items()}

    return run


def evaluate(
    predict: Predict,
    windows: Sequence[Window],
    feature_cfg: FeatureConfig,
    batch_size: int = 16,
    loss_cfg: LossConfig | None = None,
    agent_bucket: int = 8,
    polyline_bucket: int = 16,
    progress: bool = True,
) -> dict[str, dict[str, dict[str, float]]]:
    """{predictor: {"overall" | scenario: metrics}}; the model's groups also carry `loss`."""
    from risk_labels.progress import progress as progress_bar

    acc: dict[str, dict[str, _Acc]] = {p: defaultdict(_Acc) for p in PREDICTORS}
    loader = make_loader(
        windows,
        feature_cfg,
        batch_size,
        shuffle=False,
        agent_bucket=agent_bucket,
        polyline_bucket=polyline_bucket,
    )
    for batch in progress_bar(loader, desc="evaluate", unit="batch", disable=not progress, leave=False):
        out = predict(batch)
        tt, tv = batch["target_traj"], batch["target_valid"]
        rv = batch["target_risk_valid"].numpy()
        true_risk = target_to_risk(batch["target_risk"].numpy(), feature_cfg)
        probs = torch.softmax(out["mode_logits"].double(), -1).numpy()
        pred_risk = np.einsum("bk,bnkf->bnf", probs, target_to_risk(out["risk"].numpy(), feature_cfg))
        losses = wta_loss(out, batch, loss_cfg) if loss_cfg is not None else None
        cv = constant_velocity(batch, feature_cfg.future, feature_cfg.dt)
        hist = batch["hist_risk"].numpy()
        cv_risk = np.repeat(hist[..., None], feature_cfg.future, -1)
        known = batch["target_conflict_valid"].numpy()
        conflict_y = batch["target_conflict"].numpy() > 0.5
        conflict_p = (1.0 / (1.0 + np.exp(-out["conflict_logit"].double().numpy()))
                      if "conflict_logit" in out else None)
        per = {
            "model": (joint_displacement(out["traj"], tt, tv), pred_risk, rv),
            "constant_velocity": (joint_displacement(cv, tt, tv), cv_risk, rv & np.isfinite(cv_risk)),
        }
        for name, ((ade, fde, _), risk_p, mask) in per.items():
            for i, scen in enumerate(batch["scenario"]):
                for group in ("overall", scen):
                    a = acc[name][group]
                    a.windows += 1
                    if math.isfinite(float(ade[i])):
                        a.ade.append(float(ade[i]))
                        a.fde.append(float(fde[i]))
                    a.pred.append(risk_p[i][mask[i]])
                    a.true.append(true_risk[i][mask[i]])
                    if name == "model" and losses is not None:
                        a.loss.append(float(losses["total"]))
                    if name == "model" and conflict_p is not None:
                        a.conflict_p.append(conflict_p[i][known[i]])
                        a.conflict_y.append(conflict_y[i][known[i]])
    return {
        p: {g: a.summary() for g, a in sorted(groups.items(), key=lambda kv: kv[0] != "overall")}
        for p, groups in acc.items()
    }


def evaluate_batches(
    model,
    windows,
    feature_cfg,
    batch_size,
    device,
    loss_cfg,
    agent_bucket=8,
    polyline_bucket=16,
    progress=True,
) -> dict[str, dict[str, float]]:
    """Validation inside training: the model's groups only (eval mode, then back to train)."""
    was_training = model.training
    model.eval()
    try:
        res = evaluate(
            torch_predictor(model, device),
            windows,
            feature_cfg,
            batch_size,
            loss_cfg,
            agent_bucket,
            polyline_bucket,
            progress,
        )
    finally:
        model.train(was_training)
    return res["model"]


def table_rows(results: dict[str, dict[str, dict[str, float]]]) -> list[dict[str, Any]]:
    rows = []
    groups = list(results["model"])
    for g in groups:
        for p in PREDICTORS:
            m = results[p][g]
            rows.append({"scenario": g, "predictor": p, **{c: m[c] for c in COLUMNS[2:]}})
    return rows


def write_tables(
    results: dict[str, dict[str, dict[str, float]]], out_prefix: str | Path
) -> tuple[Path, Path]:
    """`<prefix>.csv` and `<prefix>.md` with one row per (scenario, predictor)."""
    rows = table_rows(results)
    prefix = Path(out_prefix)
    prefix.parent.mkdir(parents=True, exist_ok=True)
    csv_path, md_path = prefix.with_suffix(".csv"), prefix.with_suffix(".md")
    with csv_path.open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=COLUMNS)
        w.writeheader()
        w.writerows(rows)
    md_path.write_text(markdown_table(rows))
    return csv_path, md_path


def markdown_table(rows: list[dict[str, Any]]) -> str:
    def fmt(v: Any) -> str:
        return f"{v:.4f}" if isinstance(v, float) else str(v)

    lines = ["| " + " | ".join(COLUMNS) + " |", "|" + "---|" * len(COLUMNS)]
    lines += ["| " + " | ".join(fmt(r[c]) for c in COLUMNS) + " |" for r in rows]
    return "\n".join(lines) + "\n"
