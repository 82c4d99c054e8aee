"""The predictor network: shapes, masking (padding invariance, no NaN), permutation equivariance,
rigid-motion invariance, relative encoding against a loop oracle, the "w/o attn" switch."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from model.network import INPUT_NAMES, ModelConfig, RiskPredictor, preset_config, relative_features
from model.synthetic import synthetic_features

torch.set_num_threads(1)


def _model(seed: int = 0, **kw) -> RiskPredictor:
    torch.manual_seed(seed)
    return RiskPredictor(preset_config("tiny", **kw)).eval()


def _tensors(f: dict[str, np.ndarray]) -> dict[str, torch.Tensor]:
    return {k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in f.items()}


def _run(model: RiskPredictor, f: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    with torch.no_grad():
        return {k: v.numpy() for k, v in model(**_tensors(f)).items()}


def _pad(f: dict[str, np.ndarray], n: int, m: int) -> dict[str, np.ndarray]:
    out = {}
    for k, v in f.items():
        size = m if k.startswith("map_") else n
        pad = [(0, 0)] * v.ndim
        pad[1] = (0, size - v.shape[1])
        out[k] = np.pad(v, pad)
    return out


def test_output_shapes_and_presets() -> None:
    f = synthetic_features(2, 5, 7, n_valid_agents=[3, 5], n_valid_polylines=[7, 2])
    out = _run(_model(), f)
    assert out["traj"].shape == (2, 5, 6, 30, 2)
    assert out["risk"].shape == (2, 5, 6, 30)
    assert out["mode_logits"].shape == (2, 6)
    assert all(np.isfinite(v).all() for v in out.values())
    small, paper = preset_config("small"), preset_config("paper")
    assert (small.hidden, small.num_heads, small.num_modes, small.num_refine) == (64, 4, 6, 1)
    assert (paper.hidden, paper.num_heads, paper.num_modes, paper.num_refine) == (128, 8, 6, 3)
    assert small.dropout == paper.dropout == 0.1
    with pytest.raises(ValueError, match="divisible"):
        ModelConfig(hidden=10, num_heads=4)
    with pytest.raises(ValueError, match="unknown model preset"):
        preset_config("huge")


def test_padding_agents_and_polylines_never_changes_valid_outputs() -> None:
    model = _model(1)
    f = synthetic_features(3, 4, 3, n_valid_agents=[4, 2, 1], n_valid_polylines=[3, 1, 2], seed=3)
    base = _run(model, f)
    padded = _run(model, _pad(f, 9, 11))
    for b, n in enumerate([4, 2, 1]):
        np.testing.assert_allclose(padded["traj"][b, :n], base["traj"][b, :n], atol=1e-5)
        np.testing.assert_allclose(padded["risk"][b, :n], base["risk"][b, :n], atol=1e-5)
    np.testing.assert_allclose(padded["mode_logits"], base["mode_logits"], atol=1e-5)
    # garbage in padded rows (masked) must not leak either
    g = _pad(f, 9, 11)
    rng = np.random.default_rng(0)
    for k in ("agent_hist", "agent_pose", "agent_attr", "map_points", "map_pose", "map_attr"):
        mask = g["map_mask"] if k.startswith("map_") else g["agent_mask"]
        noise = rng.normal(0, 50, g[k].shape).astype(np.float32)
        g[k] = np.where(mask.reshape(mask.shape + (1,) * (g[k].ndim - 2)), g[k], noise)
    garbage = _run(model, g)
    for b, n in enumerate([4, 2, 1]):
        np.testing.assert_allclose(garbage["traj"][b, :n], base["traj"][b, :n], atol=1e-5)
    np.testing.assert_allclose(garbage["mode_logits"], base["mode_logits"], atol=1e-5)


def test_batch_composition_does_not_matter() -> None:
    model = _model(2)
    f = synthetic_features(3, 5, 4, n_valid_agents=[5, 3, 2], n_valid_polylines=[4, 4, 1], seed=5)
    full = _run(model, f)
    one = _run(model, {k: v[1:2] for k, v in f.items()})
    np.testing.assert_allclose(one["traj"][0], full["traj"][1], atol=1e-5)
    np.testing.assert_allclose(one["mode_logits"][0], full["mode_logits"][1], atol=1e-5)


def test_permuting_agents_permutes_outputs() -> None:
    model = _model(3)
    f = synthetic_features(2, 6, 5, n_valid_agents=[6, 4], seed=7)
    perm = np.array([3, 0, 5, 1, 4, 2])
    g = {k: (v[:, perm] if k.startswith("agent_") else v) for k, v in f.items()}
    a, b = _run(model, f), _run(model, g)
    np.testing.assert_allclose(b["traj"], a["traj"][:, perm], atol=1e-5)
    np.testing.assert_allclose(b["risk"], a["risk"][:, perm], atol=1e-5)
    np.testing.assert_allclose(b["mode_logits"], a["mode_logits"], atol=1e-5)


def test_rigid_motion_of_the_scene_frame_changes_nothing() -> None:
    """Only relative poses enter the network, so rotating + translating the scene frame (agent_pose
    and map_pose together; histories and points are in local frames) leaves every output unchanged."""
    model = _model(4)
    f = synthetic_features(2, 5, 6, n_valid_agents=[5, 3], n_valid_polylines=[6, 2], seed=9)
    ang, shift = 0.7, np.array([12.0, -30.0])
    c, s = math.cos(ang), math.sin(ang)
    g = dict(f)
    for k in ("agent_pose", "map_pose"):
        p = f[k].astype(np.float64)
        xy = p[..., :2] @ np.array([[c, s], [-s, c]]) + shift
        g[k] = np.concatenate([xy, p[..., 2:] + ang], -1).astype(np.float32)
    a, b = _run(model, f), _run(model, g)
    for k in a:
        np.testing.assert_allclose(b[k], a[k], atol=2e-4)


def test_fully_masked_scene_is_finite() -> None:
    model = _model(5)
    f = synthetic_features(2, 3, 2, n_valid_agents=[0, 1], n_valid_polylines=[0, 0], seed=11)
    out = _run(model, f)
    assert all(np.isfinite(v).all() for v in out.values())
    # gradients stay finite too (the masked softmax is NaN-free in the backward pass)
    model.train()
    t = _tensors(f)
    o = model(**t)
    (o["traj"].sum() + o["risk"].sum() + o["mode_logits"].sum()).backward()
    assert all(torch.isfinite(p.grad).all() for p in model.parameters() if p.grad is not None)


def _relative_loop(recv: np.ndarray, send: np.ndarray, dt: np.ndarray, scale: float) -> np.ndarray:
    """Obviously-correct oracle with angles (atan2) instead of the graph's cos/sin algebra."""
    out = np.zeros((len(recv), len(send), 6))
    for i, (xr, yr, hr) in enumerate(recv):
        for j, (xs, ys, hs) in enumerate(send):
            dx, dy = xs - xr, ys - yr
            dist = math.hypot(dx, dy)
            az = math.atan2(dy, dx) - hr
            dh = hs - hr
            out[i, j] = [
                max(dist, 1e-3) / scale,
                math.cos(az),
                math.sin(az),
                math.cos(dh),
                math.sin(dh),
                dt[i, j],
            ]
    return out


def test_relative_features_match_loop_oracle() -> None:
    rng = np.random.default_rng(0)
    recv = np.column_stack([rng.normal(0, 20, 5), rng.normal(0, 20, 5), rng.uniform(-4, 4, 5)])
    send = np.column_stack([rng.normal(0, 20, 7), rng.normal(0, 20, 7), rng.uniform(-4, 4, 7)])
    dt = rng.normal(0, 1, (5, 7))

    def pose(p: np.ndarray) -> torch.Tensor:
        return torch.tensor(np.column_stack([p[:, :2], np.cos(p[:, 2]), np.sin(p[:, 2])]))

    fast = relative_features(pose(recv), pose(send), torch.tensor(dt), 50.0).numpy()
    np.testing.assert_allclose(fast, _relative_loop(recv, send, dt, 50.0), atol=1e-9)


def test_without_risk_cross_attention_is_a_different_graph() -> None:
    with_attn = _model(6)
    without = _model(6, use_risk_cross_attention=False)
    assert with_attn.cross_attn is not None and without.cross_attn is None
    assert without.traj_head[0].in_features == with_attn.traj_head[0].in_features // 2
    f = synthetic_features(2, 4, 3, n_valid_agents=[4, 2], seed=13)
    out = _run(without, f)
    assert out["traj"].shape == (2, 4, 6, 30, 2) and all(np.isfinite(v).all() for v in out.values())
    assert set(INPUT_NAMES) == set(f)


def _explicit_rel_attention(layer, recv, send, rel, mask):
    """RelAttention written the obvious way: per-pair key and value terms k_rel(u), v_rel(u)."""
    h, dh = layer.h, layer.dh
    q = layer.q(layer.norm_q(recv)).unflatten(-1, (h, dh)).transpose(-2, -3)  # [*, h, R, dh]
    sn = layer.norm_kv(send)
    k = layer.k(sn).unflatten(-1, (h, dh)).transpose(-2, -3)
    v = layer.v(sn).unflatten(-1, (h, dh)).transpose(-2, -3)
    kr = layer.k_rel(rel).unflatten(-1, (h, dh)).movedim(-2, -4)  # [*, h, R|1, S, dh]
    vr = layer.v_rel(rel).unflatten(-1, (h, dh)).movedim(-2, -4)
    scores = (q @ k.transpose(-1, -2) + (q.unsqueeze(-2) * kr).sum(-1)) / math.sqrt(dh)
    m = mask.unsqueeze(-3)
    w = torch.softmax(torch.where(m, scores, torch.full_like(scores, -1e9)), -1) * m.to(scores.dtype)
    upd = w @ v + (w.unsqueeze(-1) * vr).sum(-2)
    x = recv + layer.out(upd.transpose(-2, -3).flatten(-2))
    return x + layer.ff(layer.ff_norm(x))


@pytest.mark.parametrize("broadcast", ["none", "modes", "receivers"])
def test_folded_relative_attention_equals_explicit_pair_projections(broadcast) -> None:
    from model.network import RelAttention

    torch.manual_seed(3)
    d, c = 16, 8
    layer = RelAttention(d, 2, 0.0, self_attention=False, d_rel=c).eval()
    B, K, R, S = 2, 3, 4, 5
    if broadcast == "none":  # rel per (receiver, sender)
        recv, send = torch.randn(B, R, d), torch.randn(B, S, d)
        rel = torch.randn(B, R, S, c)
        mask = torch.rand(B, R, S) > 0.3
    elif broadcast == "modes":  # rel shared by the K modes: [B, 1, R, S, c] for receivers [B, K, R, d]
        recv, send = torch.randn(B, K, R, d), torch.randn(B, K, S, d)
        rel = torch.randn(B, 1, R, S, c)
        mask = torch.rand(B, K, R, S) > 0.3
    else:  # rel shared by every receiver: [B, N, 1, S, c] (history refinement)
        recv, send = torch.randn(B, K, R, d), torch.randn(B, K, S, d)
        rel = torch.randn(B, K, 1, S, c)
        mask = torch.rand(B, K, R, S) > 0.3
    mask[..., 0, :] = False  # a fully masked row stays finite and gets no update
    with torch.no_grad():
        fast = layer(recv, send, rel, mask)
        slow = _explicit_rel_attention(layer, recv, send, rel, mask)
    torch.testing.assert_close(fast, slow, atol=1e-5, rtol=1e-5)
    assert torch.isfinite(fast).all()


def test_relative_velocity_features_are_the_receivers_view() -> None:
    # receiver at the origin heading +y, sender 10 m ahead of it (at (0, 10)) driving at it (-y, 5 m/s)
    recv = torch.tensor([[0.0, 0.0, 0.0, 1.0]])
    send = torch.tensor([[0.0, 10.0, 1.0, 0.0]])
    feats = relative_features(recv, send, None, 50.0, torch.tensor([[0.0, 0.0]]), torch.tensor([[0.0, -5.0]]),
                              10.0)[0, 0].numpy()
    assert feats.shape == (9,)
    np.testing.assert_allclose(feats[:3], [10 / 50, 1.0, 0.0], atol=1e-6)  # straight ahead
    np.testing.assert_allclose(feats[6:], [-0.5, 0.0, 0.5], atol=1e-6)  # coming at it, closing at 5 m/s


def test_conflict_head_switch() -> None:
    f = synthetic_features(2, 4, 3, n_valid_agents=[4, 2], seed=5)
    out = _run(_model(8), f)
    assert out["conflict_logit"].shape == (2, 4) and np.isfinite(out["conflict_logit"]).all()
    without = _run(_model(8, use_conflict_head=False), f)
    assert "conflict_logit" not in without and without["traj"].shape == out["traj"].shape


def test_preset_for_features_derives_every_shape_field_from_the_feature_config():
    from model.features import AGENT_ATTR_DIM, AGENT_HIST_CHANNELS, MAP_ATTR_DIM, FeatureConfig
    from model.network import SHAPE_FIELDS, preset_for_features

    fcfg = FeatureConfig(history=7, future=12, dt=0.2)
    cfg = preset_for_features("tiny", fcfg, use_conflict_head=False)
    derived = (fcfg.history, fcfg.future, fcfg.dt, AGENT_HIST_CHANNELS, AGENT_ATTR_DIM, MAP_ATTR_DIM)
    assert tuple(getattr(cfg, f) for f in SHAPE_FIELDS) == derived
    assert cfg.use_conflict_head is False and cfg.hidden == preset_config("tiny").hidden
    with pytest.raises(ValueError, match="future_steps come from the FeatureConfig"):
        preset_for_features("tiny", fcfg, future_steps=5)


def _old_decode(m: RiskPredictor, tok, x_agent, agent_hist, agent_mask) -> dict[str, torch.Tensor]:
    """The decoder as first written, from the same module's parameters: per-step queries
    Q_traj_t = q_tok + e_t, keys and values with their biases, out-projection, then the traj head on
    the concat [Q_traj_t; F_c_t]. Slow, obviously correct reference for the folded `_decode`."""
    cfg, ca, rh = m.cfg, m.cross_attn, m.risk_head
    B, N, H = agent_hist.shape[:3]
    q_tok, r_tok = m.to_q_traj(tok), m.to_f_risk(tok)
    f_risk = torch.relu(rh.norm(rh.lin(r_tok.unsqueeze(3) + m.future_embed_risk)))  # [B, N, K, F, d]
    risk = rh.out(f_risk).squeeze(-1)
    q_traj = q_tok.unsqueeze(3) + m.future_embed_traj
    if ca is not None:
        def heads(x):
            return x.unflatten(-1, (ca.h, ca.dh)).transpose(-2, -3)

        keys = f_risk[..., ca.stride - 1 :: ca.stride, :]
        q, k, v = heads(ca.q(q_traj)), heads(ca.k(keys)), heads(ca.v(keys))
        w = torch.softmax(q @ k.transpose(-1, -2) / math.sqrt(ca.dh), dim=-1)
        f_c = ca.out((w @ v).transpose(-2, -3).flatten(-2))
        traj = m.traj_head(torch.cat([q_traj, f_c], dim=-1))
    else:
        traj = m.traj_head(q_traj)
    if cfg.cv_anchor:
        v0 = agent_hist[:, :, H - 1, 2:4]
        tf = torch.arange(1, cfg.future_steps + 1, dtype=v0.dtype) * cfg.hist_dt
        traj = traj + v0.reshape(B, N, 1, 1, 2) * tf.reshape(1, 1, 1, -1, 1)
    am = agent_mask.to(tok.dtype).unsqueeze(-1)
    mode_logits = (m.mode_head(tok).squeeze(-1) * am).sum(1) / am.sum(1).clamp(min=1.0)
    out = {"traj": traj, "risk": risk, "mode_logits": mode_logits}
    if m.conflict_head is not None:
        out["conflict_logit"] = m.conflict_head(torch.cat([x_agent, r_tok.amax(dim=2)], -1)).squeeze(-1)
    return out


@pytest.mark.parametrize("kw", [{}, {"use_risk_cross_attention": False}, {"use_conflict_head": False},
                                {"cv_anchor": False, "risk_key_stride": 4}])
def test_folded_decoder_equals_the_old_formulation(kw) -> None:
    model = _model(9, **kw)
    with torch.no_grad():  # every parameter random, so no term (bias, embedding) can hide
        for p in model.parameters():
            p.normal_(0.0, 0.3)
    f = synthetic_features(3, 6, 5, n_valid_agents=[6, 3, 1], n_valid_polylines=[5, 2, 0], seed=17)
    seen = {}
    decode = model._decode

    def spy(*args):
        seen["args"] = args
        return decode(*args)

    model._decode = spy
    with torch.no_grad():
        new = model(**_tensors(f))
        old = _old_decode(model, *seen["args"])
    assert set(new) == set(old) == {"traj", "risk", "mode_logits"} | (
        set() if kw.get("use_conflict_head") is False else {"conflict_logit"})
    for name in old:
        torch.testing.assert_close(new[name], old[name], atol=1e-5, rtol=0, msg=name)
