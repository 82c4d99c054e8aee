"""Joint winner-takes-all loss and the displacement metrics that share its masking rules.

Joint modes: mode k of a scene is one future for *all* its agents, so the winner is chosen per
scene: k* = argmin_k sum over agents valid in the future of the endpoint error, where an agent's
endpoint is its last valid future step (agents leave the scene). Mode k* is regressed (Huber on
positions and on risk targets over valid future steps); the mode head learns k* by
cross-entropy. With `relaxed_wta` > 0 ("relaxed winner-takes-all", after Rupprecht et al. 2017)
the other K - 1 modes share that fraction of the regression weight: without it a mode that loses
early never gets a gradient again, and a short run can collapse onto one mode. The conflict head
is trained per real agent by binary cross-entropy with the rare positives up-weighted
(`conflict_pos_weight`); it does not depend on the winning mode.
"""

from __future__ import annotations

import dataclasses

import torch
import torch.nn.functional as F
from torch import Tensor


@dataclasses.dataclass(frozen=True)
class LossConfig:
    """Weights of the loss parts and the Huber transition points."""

    lambda_traj: float = 1.0
    lambda_risk: float = 1.0
    lambda_mode: float = 1.0
    lambda_conflict: float = 1.0
    huber_delta_traj: float = 1.0  # m
    huber_delta_risk: float = 1.0  # risk target units (log1p space)
    conflict_pos_weight: float = 10.0  # BCE weight of a conflicting agent (about 1 in 40 agents is one)
    relaxed_wta: float = 0.05  # regression weight shared by the non-winning modes (0 = strict WTA)


def last_valid_index(valid: Tensor) -> Tensor:
    """[..., F] bool -> index of the last True step (0 when none)."""
    steps = torch.arange(valid.shape[-1], device=valid.device)
    return torch.where(valid, steps, torch.zeros_like(steps)).amax(-1)


def endpoint_errors(traj: Tensor, target_traj: Tensor, target_valid: Tensor) -> Tensor:
    """Per scene, per mode: sum over future-valid agents of the endpoint error, [B, K].

    traj [B, N, K, F, 2], target_traj [B, N, F, 2], target_valid [B, N, F].
    """
    idx = last_valid_index(target_valid)  # [B, N]
    has = target_valid.any(-1)  # [B, N]
    B, N, K = traj.shape[:3]
    gather = idx.reshape(B, N, 1, 1, 1).expand(B, N, K, 1, 2)
    pred_end = traj.gather(3, gather).squeeze(3)  # [B, N, K, 2]
    gt_end = target_traj.gather(2, idx.reshape(B, N, 1, 1).expand(B, N, 1, 2)).squeeze(2)  # [B, N, 2]
    err = torch.linalg.vector_norm(pred_end - gt_end.unsqueeze(2), dim=-1)  # [B, N, K]
    return (err * has.unsqueeze(-1).to(err.dtype)).sum(1)


def winner_modes(traj: Tensor, target_traj: Tensor, target_valid: Tensor) -> Tensor:
    """k* per scene, [B] long."""
    return endpoint_errors(traj, target_traj, target_valid).argmin(-1)


def wta_loss(outputs: dict[str, Tensor], targets: dict[str, Tensor], cfg: LossConfig) -> dict[str, Tensor]:
    """Total loss and its parts (`traj`, `risk`, `mode`, `conflict`, `total`), scalars; also `winner` [B]."""
    traj, risk, logits = outputs["traj"], outputs["risk"], outputs["mode_logits"]
    tt, tv, tr = targets["target_traj"], targets["target_valid"], targets["target_risk"]
    with torch.no_grad():
        k_star = winner_modes(traj, tt, tv)
    B, N, K, Fs = risk.shape
    # per-mode weights: 1 - eps for the winner, eps / (K - 1) for each other mode (eps = 0: strict)
    eps = cfg.relaxed_wta if K > 1 else 0.0
    mode_w = torch.full((B, K), eps / max(K - 1, 1), dtype=traj.dtype, device=traj.device)
    mode_w.scatter_(1, k_star.reshape(B, 1), 1.0 - eps)
    w = tv.to(traj.dtype)
    n_valid = w.sum().clamp(min=1.0)
    wr = targets.get("target_risk_valid", tv).to(traj.dtype)  # risk may be unknown where a pose is known
    l_traj_k = F.huber_loss(traj, tt.unsqueeze(2), reduction="none", delta=cfg.huber_delta_traj).sum(-1)
    l_traj = (l_traj_k * w.unsqueeze(2) * mode_w.reshape(B, 1, K, 1)).sum() / n_valid
    l_risk_k = F.huber_loss(risk, tr.unsqueeze(2), reduction="none", delta=cfg.huber_delta_risk)
    l_risk = (l_risk_k * wr.unsqueeze(2) * mode_w.reshape(B, 1, K, 1)).sum() / wr.sum().clamp(min=1.0)
    scene_has = tv.flatten(1).any(-1).to(traj.dtype)  # scenes with no valid future teach nothing
    ce = F.cross_entropy(logits, k_star, reduction="none")
    l_mode = (ce * scene_has).sum() / scene_has.sum().clamp(min=1.0)
    l_conflict = conflict_loss(outputs, targets, cfg)
    total = (cfg.lambda_traj * l_traj + cfg.lambda_risk * l_risk + cfg.lambda_mode * l_mode
             + cfg.lambda_conflict * l_conflict)
    return {"total": total, "traj": l_traj, "risk": l_risk, "mode": l_mode, "conflict": l_conflict,
            "winner": k_star}


def conflict_loss(outputs: dict[str, Tensor], targets: dict[str, Tensor], cfg: LossConfig) -> Tensor:
    """Mean weighted BCE of `conflict_logit` over agents with a known target (0 when none)."""
    logits = outputs.get("conflict_logit")
    target = targets.get("target_conflict")
    if logits is None or target is None:
        return outputs["traj"].new_zeros(())
    known = targets["target_conflict_valid"].to(logits.dtype)
    pos_weight = logits.new_tensor(cfg.conflict_pos_weight)
    bce = F.binary_cross_entropy_with_logits(logits, target.to(logits.dtype), reduction="none",
                                             pos_weight=pos_weight)
    return (bce * known).sum() / known.sum().clamp(min=1.0)


def joint_displacement(
    traj: Tensor, target_traj: Tensor, target_valid: Tensor
) -> tuple[Tensor, Tensor, Tensor]:
    """Per scene minJointADE, minJointFDE [B] and the ADE-best mode [B].

    ADE of mode k = mean over valid (agent, step) entries of the displacement error; FDE of mode k
    = mean over future-valid agents of the error at each agent's last valid step. The min over k
    is taken separately for each (the usual definition). Scenes without a valid future get NaN.
    """
    w = target_valid.unsqueeze(2).to(traj.dtype)  # [B, N, 1, F]
    d = torch.linalg.vector_norm(traj - target_traj.unsqueeze(2), dim=-1)  # [B, N, K, F]
    n = w.sum((1, 3))  # [B, 1]
    ade = (d * w).sum((1, 3)) / n  # [B, K] (NaN where n == 0)
    has = target_valid.any(-1).to(traj.dtype)  # [B, N]
    fde = endpoint_errors(traj, target_traj, target_valid) / has.sum(1, keepdim=True)
    return ade.min(-1).values, fde.min(-1).values, ade.argmin(-1)
