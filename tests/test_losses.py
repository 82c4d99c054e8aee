"""Joint winner-takes-all loss and displacement metrics, against loop oracles and toy cases."""

from __future__ import annotations

import math

import numpy as np
import torch

from training.losses import LossConfig, endpoint_errors, joint_displacement, winner_modes, wta_loss


def _toy(B=2, N=3, K=4, F=5, seed=0):
    g = torch.Generator().manual_seed(seed)
    tt = torch.randn(B, N, F, 2, generator=g) * 5
    tv = torch.rand(B, N, F, generator=g) > 0.2
    tv[:, 0] = True
    tv[0, 2] = False  # an agent without future
    traj = tt.unsqueeze(2) + torch.randn(B, N, K, F, 2, generator=g) * 2
    return traj, tt, tv


def _endpoint_loop(traj, tt, tv):
    B, N, K, F, _ = traj.shape
    out = np.zeros((B, K))
    for b in range(B):
        for k in range(K):
            for n in range(N):
                idx = [f for f in range(F) if tv[b, n, f]]
                if idx:
                    e = idx[-1]
                    out[b, k] += float(torch.linalg.norm(traj[b, n, k, e] - tt[b, n, e]))
    return out


def test_endpoint_errors_match_loop_oracle() -> None:
    traj, tt, tv = _toy(seed=1)
    np.testing.assert_allclose(endpoint_errors(traj, tt, tv).numpy(), _endpoint_loop(traj, tt, tv), rtol=1e-5)


def test_winner_is_the_joint_best_not_the_per_agent_best() -> None:
    """Agent 0 is best in mode 0, agent 1 in mode 1, but mode 2 has the smallest *sum*."""
    F = 3
    tt = torch.zeros(1, 2, F, 2)
    tv = torch.ones(1, 2, F, dtype=torch.bool)
    traj = torch.zeros(1, 2, 3, F, 2)
    traj[0, 0, 0, -1, 0], traj[0, 1, 0, -1, 0] = 0.0, 10.0  # sum 10
    traj[0, 0, 1, -1, 0], traj[0, 1, 1, -1, 0] = 10.0, 0.0  # sum 10
    traj[0, 0, 2, -1, 0], traj[0, 1, 2, -1, 0] = 3.0, 3.0  # sum 6
    assert winner_modes(traj, tt, tv).tolist() == [2]


def test_wta_selects_exact_mode_and_its_loss_is_zero() -> None:
    B, N, K, F = 3, 4, 6, 8
    traj, tt, tv = _toy(B, N, K, F, seed=2)
    exact = [1, 4, 0]
    for b, k in enumerate(exact):
        traj[b, :, k] = tt[b]
    risk_t = torch.rand(B, N, F)
    risk = torch.randn(B, N, K, F)
    for b, k in enumerate(exact):
        risk[b, :, k] = risk_t[b]
    logits = torch.zeros(B, K)
    targets = {"target_traj": tt, "target_valid": tv, "target_risk": risk_t}
    strict = LossConfig(relaxed_wta=0.0)
    parts = wta_loss({"traj": traj, "risk": risk, "mode_logits": logits}, targets, strict)
    assert parts["winner"].tolist() == exact
    assert float(parts["traj"]) < 1e-9 and float(parts["risk"]) < 1e-9
    assert math.isclose(float(parts["mode"]), math.log(K), rel_tol=1e-5)  # uniform logits
    cfg = LossConfig(lambda_traj=2.0, lambda_risk=3.0, lambda_mode=0.5)
    parts2 = wta_loss({"traj": traj + 1.0, "risk": risk + 0.5, "mode_logits": logits}, targets, cfg)
    expect = 2.0 * float(parts2["traj"]) + 3.0 * float(parts2["risk"]) + 0.5 * float(parts2["mode"])
    assert math.isclose(float(parts2["total"]), expect, rel_tol=1e-6)


def test_huber_loss_matches_loop_and_ignores_invalid_entries() -> None:
    B, N, K, F = 2, 3, 2, 4
    traj, tt, tv = _toy(B, N, K, F, seed=3)
    risk = torch.randn(B, N, K, F)
    rt = torch.rand(B, N, F)
    rv = tv & (torch.rand(B, N, F) > 0.3)
    out = {"traj": traj, "risk": risk, "mode_logits": torch.randn(B, K)}
    tg = {"target_traj": tt, "target_valid": tv, "target_risk": rt, "target_risk_valid": rv}
    parts = wta_loss(out, tg, LossConfig(relaxed_wta=0.0))
    k = parts["winner"]

    def huber(x):
        a = abs(x)
        return 0.5 * x * x if a <= 1.0 else a - 0.5

    lt = sum(
        huber(float(traj[b, n, k[b], f, c] - tt[b, n, f, c]))
        for b in range(B)
        for n in range(N)
        for f in range(F)
        for c in range(2)
        if tv[b, n, f]
    ) / int(tv.sum())
    lr = sum(
        huber(float(risk[b, n, k[b], f] - rt[b, n, f]))
        for b in range(B)
        for n in range(N)
        for f in range(F)
        if rv[b, n, f]
    ) / int(rv.sum())
    assert math.isclose(float(parts["traj"]), lt, rel_tol=1e-5)
    assert math.isclose(float(parts["risk"]), lr, rel_tol=1e-5)
    # changing targets where they are invalid changes nothing
    tg2 = dict(tg)
    tg2["target_traj"] = torch.where(tv.unsqueeze(-1), tt, torch.full_like(tt, 1e4))
    tg2["target_risk"] = torch.where(rv, rt, torch.full_like(rt, -1e4))
    parts2 = wta_loss(out, tg2, LossConfig(relaxed_wta=0.0))
    assert math.isclose(float(parts2["total"]), float(parts["total"]), rel_tol=1e-6)


def test_joint_displacement_matches_loop_oracle() -> None:
    traj, tt, tv = _toy(B=3, N=4, K=5, F=6, seed=4)
    tv[2] = False  # a scene with no valid future -> NaN
    ade, fde, best = joint_displacement(traj, tt, tv)
    B, N, K, F, _ = traj.shape
    for b in range(2):
        ades, fdes = [], []
        for k in range(K):
            errs = [
                float(torch.linalg.norm(traj[b, n, k, f] - tt[b, n, f]))
                for n in range(N)
                for f in range(F)
                if tv[b, n, f]
            ]
            ades.append(np.mean(errs))
            ends = []
            for n in range(N):
                idx = [f for f in range(F) if tv[b, n, f]]
                if idx:
                    ends.append(float(torch.linalg.norm(traj[b, n, k, idx[-1]] - tt[b, n, idx[-1]])))
            fdes.append(np.mean(ends))
        assert math.isclose(float(ade[b]), min(ades), rel_tol=1e-5)
        assert math.isclose(float(fde[b]), min(fdes), rel_tol=1e-5)
        assert int(best[b]) == int(np.argmin(ades))
    assert math.isnan(float(ade[2]))


def test_loss_gradient_only_reaches_the_winner() -> None:
    traj, tt, tv = _toy(B=1, N=3, K=3, F=4, seed=5)
    traj = traj.clone().requires_grad_(True)
    risk = torch.randn(1, 3, 3, 4, requires_grad=True)
    parts = wta_loss(
        {"traj": traj, "risk": risk, "mode_logits": torch.zeros(1, 3)},
        {"target_traj": tt, "target_valid": tv, "target_risk": torch.rand(1, 3, 4)},
        LossConfig(relaxed_wta=0.0),
    )
    (parts["traj"] + parts["risk"]).backward()
    k = int(parts["winner"][0])
    others = [j for j in range(3) if j != k]
    assert traj.grad[:, :, others].abs().max() == 0 and traj.grad[:, :, k].abs().max() > 0
    assert risk.grad[:, :, others].abs().max() == 0


def test_relaxed_wta_shares_eps_of_the_weight_with_the_other_modes() -> None:
    torch.manual_seed(5)
    B, N, K, F_ = 2, 3, 4, 5
    out = {"traj": torch.randn(B, N, K, F_, 2, requires_grad=True), "risk": torch.randn(B, N, K, F_),
           "mode_logits": torch.randn(B, K)}
    tg = {"target_traj": torch.randn(B, N, F_, 2), "target_valid": torch.ones(B, N, F_, dtype=torch.bool),
          "target_risk": torch.randn(B, N, F_), "target_risk_valid": torch.ones(B, N, F_, dtype=torch.bool)}
    eps = 0.2
    parts = wta_loss(out, tg, LossConfig(relaxed_wta=eps))
    k_star = parts["winner"]
    huber = torch.nn.functional.huber_loss(out["traj"], tg["target_traj"].unsqueeze(2), reduction="none")
    per_mode = huber.sum(-1).sum((1, 3))  # [B, K], summed over agents, steps and x/y
    weights = torch.full((B, K), eps / (K - 1))
    weights[torch.arange(B), k_star] = 1 - eps
    torch.testing.assert_close(parts["traj"], (per_mode * weights).sum() / (B * N * F_))
    parts["total"].backward()
    grads = out["traj"].grad.abs().sum((1, 3, 4))  # [B, K]: every mode now gets a gradient
    assert (grads > 0).all()
