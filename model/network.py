"""Risk-aware multi-agent trajectory predictor (design section 4; after the seed paper, HPNet, QCNet).

Dense padded tensors with boolean masks only, so the whole graph exports to ONNX. Inputs are the
feature arrays of `model.features.build_features` (names fixed in docs/ARCHITECTURE.md); outputs are
`traj [B, N, K, F, 2]` (each agent's own frame), `risk [B, N, K, F]` (risk target space),
`mode_logits [B, K]` (joint modes shared by all agents of a scene) and, unless the conflict head is
switched off, `conflict_logit [B, N]` (per agent: logit of being in a conflicting pair within the
future horizon).

Data flow (d = hidden, per scene):
1. Agent embedding per history step MLP([agent_hist; agent_attr]); map embedding per polyline:
   point MLP, max-pooled over points, plus MLP(map_attr).
2. Temporal attention: every history step attends to the observed steps of the same agent, keys and
   values carry the relative encoding of (sender step vs receiver step). The agent token is the
   last step (always observed for a real agent).
3. Agent-map attention, then agent-agent attention, both with relative encodings from the poses;
   agent pairs also encode the relative velocity and the closing speed.
4. K learnable mode queries are added to the agent token -> one token per (agent, mode).
5. `num_refine` cascaded refinement layers, each: agent-agent attention within the same mode
   (joint futures), historical-prediction attention (each agent-mode token attends to its own
   agent's encoded history steps, relative encoding of each step vs the current pose) and mode
   attention (the K tokens of one agent attend to each other).
6. Decoder: Q_traj = Linear(h), F_risk = Linear(h), each plus a learned embedding per future step
   -> F tokens per agent-mode. The risk head's hidden layer gives the risk features F_risk_t and
   risk_t = Linear(F_risk_t). Asymmetric cross-attention: the trajectory query of future step t
   attends to the risk features of every `risk_key_stride`-th future step of the *same* agent and
   mode (risk never attends to trajectory) -> F_c_t; traj_t = MLP([Q_traj_t; F_c_t]).
   With `use_risk_cross_attention=False` ("w/o attn") there is no cross-attention and the
   trajectory head sees Q_traj_t alone (input width d instead of 2d). With `cv_anchor` the head's
   output is a residual added to the constant-velocity extrapolation of the last observed
   velocity (an untrained model starts at the CV baseline; short CPU runs need that prior).
   Computed without most per-(agent, mode, step) tensors, same parameters and numbers: the traj
   head's first Linear [W_q | W_c] is applied as W_q q_tok per agent-mode + W_q e_t + b per step
   (no concat), W_c is folded into the cross-attention's out-projection, and the attention query
   is never built per step (`RiskCrossAttention`): about a third less decoder work.
7. Joint mode head: MLP over the mode tokens, mean over real agents -> one logit per mode.
8. Conflict head (beside the risk head): MLP([agent token; max over modes of its risk token]).

Relative encoding of a (receiver, sender) pair, from poses (x, y, cos h, sin h) and times:
(distance, cos and sin of the sender's azimuth in the receiver's frame, cos and sin of the heading
difference, time difference). Angles are carried as (cos, sin) so no atan2 is needed in the graph.
Cost: the pairwise tensors (agent-agent, agent-map, history steps) are the memory-bound part, so
each pair carries `rel_hidden` channels and the attention folds the pair projections into the
query and the pooled weights instead of materialising per-head pair tensors (`RelAttention`).
"""

from __future__ import annotations

import dataclasses
import math

import torch
from torch import Tensor, nn

from model.features import (  # noqa: F401 (numpy-only; OUTPUT_NAMES re-exported)
    AGENT_ATTR_DIM,
    AGENT_HIST_CHANNELS,
    FEATURE_NAMES,
    MAP_ATTR_DIM,
    OUTPUT_NAMES,
)

INPUT_NAMES = FEATURE_NAMES
"""Keyword arguments of `RiskPredictor.forward` = the feature builder's arrays, in this order."""

_NEG = -1.0e9  # finite "minus infinity" for masked scores: exp underflows to exactly 0 in float32


@dataclasses.dataclass(frozen=True)
class ModelConfig:
    """Network hyper-parameters. Widths in channels; times in seconds; distances in metres."""

    hidden: int = 64  # token width d
    num_heads: int = 4  # attention heads (hidden must divide by it)
    num_modes: int = 6  # K joint modes
    num_refine: int = 1  # cascaded refinement layers
    dropout: float = 0.1
    history_steps: int = 10  # H
    future_steps: int = 30  # F
    hist_dt: float = 0.1  # s between history steps (time differences of the relative encoding)
    agent_hist_dim: int = AGENT_HIST_CHANNELS  # per-step agent features (x, y, vx, vy, cos dh, sin dh)
    agent_attr_dim: int = AGENT_ATTR_DIM  # length, width + one-hot agent type
    map_attr_dim: int = MAP_ATTR_DIM  # one-hot polyline type
    distance_scale: float = 50.0  # m, divides distances in the relative encoding
    speed_scale: float = 10.0  # m/s, divides relative velocities in the agent-agent encoding
    rel_hidden: int = 32  # width of the pairwise relative-encoding features (the memory-bound part)
    risk_key_stride: int = 3  # the decoder's cross-attention keys: every this many future steps
    use_risk_cross_attention: bool = True  # False = the paper's "w/o attn" ablation
    use_conflict_head: bool = True  # False = "w/o conflict head" (no conflict_logit output)
    cv_anchor: bool = True  # trajectory head predicts a residual over constant-velocity extrapolation

    def __post_init__(self) -> None:
        if self.hidden % self.num_heads:
            raise ValueError(f"hidden={self.hidden} must be divisible by num_heads={self.num_heads}")
        for name in ("hidden", "num_heads", "num_modes", "history_steps", "future_steps", "rel_hidden",
                     "risk_key_stride"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.risk_key_stride > self.future_steps:
            raise ValueError(f"risk_key_stride={self.risk_key_stride} > future_steps={self.future_steps}")
        if self.num_refine < 0:
            raise ValueError(f"num_refine must be >= 0, got {self.num_refine}")


PRESETS: dict[str, dict] = {
    # trains on 2 CPU cores in minutes per epoch on a few thousand windows
    "small": dict(hidden=64, num_heads=4, num_modes=6, num_refine=1, rel_hidden=32),
    # the paper's size
    "paper": dict(hidden=128, num_heads=8, num_modes=6, num_refine=3, rel_hidden=64),
    # untrained models for fast tests of other stages (service)
    "tiny": dict(hidden=16, num_heads=2, num_modes=6, num_refine=1, rel_hidden=8),
}


def preset_config(name: str, **overrides) -> ModelConfig:
    """The named preset (`small`, `paper`, `tiny`) with keyword overrides."""
    if name not in PRESETS:
        raise ValueError(f"unknown model preset {name!r} (known: {', '.join(PRESETS)})")
    return ModelConfig(**{**PRESETS[name], **overrides})


# ModelConfig fields that are input shapes: derived from the FeatureConfig and model.features
SHAPE_FIELDS = ("history_steps", "future_steps", "hist_dt", "agent_hist_dim", "agent_attr_dim",
                "map_attr_dim")


def preset_for_features(name: str, fcfg, **overrides) -> ModelConfig:
    """The named preset with its shape fields taken from `fcfg` (a model.features.FeatureConfig:
    H, F, dt) and the feature widths of model.features; shape fields cannot be overridden."""
    bad = sorted(set(overrides) & set(SHAPE_FIELDS))
    if bad:
        raise ValueError(f"{', '.join(bad)} come from the FeatureConfig, not from overrides")
    return preset_config(name, history_steps=fcfg.history, future_steps=fcfg.future, hist_dt=fcfg.dt,
                         agent_hist_dim=AGENT_HIST_CHANNELS, agent_attr_dim=AGENT_ATTR_DIM,
                         map_attr_dim=MAP_ATTR_DIM, **overrides)


# ------------------------------------------------------------------------------------------------
# building blocks
# ------------------------------------------------------------------------------------------------


def mlp(d_in: int, d_hidden: int, d_out: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Linear(d_in, d_hidden), nn.LayerNorm(d_hidden), nn.ReLU(), nn.Linear(d_hidden, d_out)
    )


def pose_from_xyh(pose: Tensor) -> Tensor:
    """(x, y, heading) -> (x, y, cos, sin)."""
    return torch.cat([pose[..., :2], torch.cos(pose[..., 2:3]), torch.sin(pose[..., 2:3])], dim=-1)


def relative_features(recv: Tensor, send: Tensor, dt: Tensor | None, distance_scale: float,
                      recv_vel: Tensor | None = None, send_vel: Tensor | None = None,
                      speed_scale: float = 10.0) -> Tensor:
    """Pairwise relative encoding inputs, [..., R, S, 6] (or 9 with velocities).

    recv [..., R, 4] and send [..., S, 4] are poses (x, y, cos h, sin h) in one common frame;
    dt [..., R, S] or None is the sender's time minus the receiver's (s). With velocities
    ([..., R|S, 2], same frame) three more: the sender's velocity relative to the receiver, in the
    receiver's frame, and the closing speed (> 0 when the gap shrinks), all / speed_scale. Those
    are what time-to-collision reasoning needs, and products an MLP would only approximate.
    """
    r = recv.unsqueeze(-2)  # [..., R, 1, 4]
    s = send.unsqueeze(-3)  # [..., 1, S, 4]
    dx = s[..., 0] - r[..., 0]
    dy = s[..., 1] - r[..., 1]
    cr, sr = r[..., 2], r[..., 3]
    cs, ss = s[..., 2], s[..., 3]
    lx = cr * dx + sr * dy  # sender position in the receiver's frame
    ly = -sr * dx + cr * dy
    # clamp, not `+ eps`: the ONNX optimiser folds a tiny added constant away (then 0/0 = NaN)
    dist = torch.sqrt(torch.clamp(lx * lx + ly * ly, min=1e-6))
    cos_az = lx / dist
    sin_az = ly / dist
    cos_dh = cs * cr + ss * sr
    sin_dh = ss * cr - cs * sr
    if dt is None:
        dt = torch.zeros_like(dist)
    parts = [dist / distance_scale, cos_az, sin_az, cos_dh, sin_dh, dt]
    if recv_vel is not None and send_vel is not None:
        dvx = send_vel.unsqueeze(-3)[..., 0] - recv_vel.unsqueeze(-2)[..., 0]
        dvy = send_vel.unsqueeze(-3)[..., 1] - recv_vel.unsqueeze(-2)[..., 1]
        lvx = cr * dvx + sr * dvy
        lvy = -sr * dvx + cr * dvy
        closing = -(lx * lvx + ly * lvy) / dist
        parts += [lvx / speed_scale, lvy / speed_scale, closing / speed_scale]
    return torch.stack(parts, dim=-1)


class RelativeEncoding(nn.Module):
    """First layer of the relative-encoding MLP: ReLU(LN(Linear(features))) -> rel_hidden channels.

    Its second (linear) layer is folded into the attention's key and value projections
    (`RelAttention`), which then never materialise a [pairs, d] tensor per projection.
    """

    def __init__(self, d_in: int, d_rel: int) -> None:
        super().__init__()
        self.lin = nn.Linear(d_in, d_rel)
        self.norm = nn.LayerNorm(d_rel)

    def forward(self, rel: Tensor) -> Tensor:
        return torch.relu(self.norm(self.lin(rel)))


class RelAttention(nn.Module):
    """Multi-head attention with a per-pair relative embedding added to keys and values.

    recv [*, R, d], send [*, S, d], rel [*', R|1, S, c] (the `RelativeEncoding` features, or None),
    mask [*, R, S] bool (True = may attend; None = all). The key and value terms of a pair are
    k_rel(rel) and v_rel(rel); instead of building those [*, R, S, d] tensors, the query is
    projected into the c relative channels (q . k_rel(u) = (k_rel^T q) . u) and the attention
    weights pool u before v_rel (sum_s w_s v_rel(u_s) = v_rel(sum_s w_s u_s)): the same numbers,
    with one [*, R, S, c] tensor instead of five [*, h, R, S, dh] ones. Fully masked rows give a
    zero update (no NaN). Pre-norm residual block followed by a feed-forward block.
    """

    def __init__(self, d: int, heads: int, dropout: float, self_attention: bool = False,
                 block: bool = True, d_rel: int | None = None) -> None:
        super().__init__()
        self.block = block  # False: return the attention update alone (no residual, no feed-forward)
        self.h = heads
        self.dh = d // heads
        self.norm_q = nn.LayerNorm(d)
        self.norm_kv = self.norm_q if self_attention else nn.LayerNorm(d)
        self.q = nn.Linear(d, d)
        self.k = nn.Linear(d, d)
        self.v = nn.Linear(d, d)
        self.d_rel = d_rel
        if d_rel is not None:
            self.k_rel = nn.Linear(d_rel, d, bias=False)
            self.v_rel = nn.Linear(d_rel, d, bias=False)
        self.out = nn.Linear(d, d)
        self.drop = nn.Dropout(dropout)
        if block:
            self.ff_norm = nn.LayerNorm(d)
            self.ff = nn.Sequential(nn.Linear(d, 4 * d), nn.ReLU(), nn.Dropout(dropout), nn.Linear(4 * d, d))

    def _heads(self, x: Tensor) -> Tensor:
        return x.unflatten(-1, (self.h, self.dh)).transpose(-2, -3)  # [*, h, n, dh]

    def forward(self, recv: Tensor, send: Tensor, rel: Tensor | None, mask: Tensor | None) -> Tensor:
        q = self._heads(self.q(self.norm_q(recv)))
        sn = self.norm_kv(send)
        k, v = self._heads(self.k(sn)), self._heads(self.v(sn))
        scores = q @ k.transpose(-1, -2)  # [*, h, R, S]
        if rel is not None:
            wk = self.k_rel.weight.reshape(self.h, self.dh, -1)  # [h, dh, c]
            qk = (q @ wk).movedim(-3, -1)  # [*, R, c, h]
            scores = scores + (rel @ qk).movedim(-1, -3)  # [*, R, S, h] -> [*, h, R, S]
        scores = scores / math.sqrt(self.dh)
        if mask is not None:
            m = mask.unsqueeze(-3)  # [*, 1, R, S]
            scores = torch.where(m, scores, torch.full_like(scores, _NEG))
            w = torch.softmax(scores, dim=-1) * m.to(scores.dtype)
        else:
            w = torch.softmax(scores, dim=-1)
        upd = w @ v  # [*, h, R, dh] (dropout on the update, not on the weights: cheaper, same role)
        if rel is not None:
            # [*, R, h, S] @ [*, R|1, S, c] -> [*, h, R, c]
            pooled = (w.movedim(-3, -2) @ rel).movedim(-2, -3)
            wv = self.v_rel.weight.reshape(self.h, self.dh, -1).transpose(-1, -2)  # [h, c, dh]
            upd = upd + pooled @ wv
        update = self.drop(self.out(upd.transpose(-2, -3).flatten(-2)))
        if not self.block:
            return update
        x = recv + update
        return x + self.ff(self.ff_norm(x))


class RiskCrossAttention(nn.Module):
    """Asymmetric cross-attention of the decoder: F_c = Attn(Q_traj, F_risk, F_risk).

    The query of future step t of one agent-mode is Q_traj_t = q_tok + e_t; keys and values are the
    risk head's hidden features F_risk_s (nonlinear in the risk token and the step, so the
    attention sees real risk content) at every `stride`-th future step s of the *same* agent-mode
    (full, not causal: a risk later in the horizon may shape the path earlier). Risk never attends
    to trajectory.

    Cost: the [B, N, K, F, *] tensors dominate the decoder, so no per-step query is built. The
    scores are a . k_s + e_t . k_s with a = W_q q_tok + b_q per agent-mode and e_t = W_q emb_t per
    step (shared by all agents); the key bias is left out (it adds a constant per score row, which
    softmax ignores). `forward` returns the head-merged attention output before the
    out-projection and without the value bias: `fold_out(W)` gives the out-projection composed
    with a following linear map W (W W_o, and the constant W (W_o b_v + b_o), exact because each
    head's weights sum to 1), so the decoder applies both as one d x d matmul.
    """

    def __init__(self, d: int, heads: int, dropout: float, stride: int) -> None:
        super().__init__()
        self.h, self.dh, self.stride = heads, d // heads, stride
        self.q = nn.Linear(d, d)
        self.k = nn.Linear(d, d)
        self.v = nn.Linear(d, d)
        self.out = nn.Linear(d, d)
        self.drop = nn.Dropout(dropout)

    def _heads(self, x: Tensor) -> Tensor:
        return x.unflatten(-1, (self.h, self.dh)).transpose(-2, -3)  # [*, h, steps, dh]

    def forward(self, q_tok: Tensor, q_emb: Tensor, risk_features: Tensor) -> Tensor:
        """q_tok [B, N, K, d], q_emb [F, d], risk_features [B, N, K, F, d] -> [B, N, K, F, d]
        (before the out-projection; dropout on it in training)."""
        scale = 1.0 / math.sqrt(self.dh)
        keys = risk_features[..., self.stride - 1 :: self.stride, :]  # [B, N, K, F / stride, d]
        kt = self._heads(keys @ self.k.weight.t()).transpose(-1, -2)  # [B, N, K, h, dh, S]
        v = self._heads(keys @ self.v.weight.t())  # [B, N, K, h, S, dh]
        a = self._heads((self.q(q_tok) * scale).unsqueeze(-2))  # [B, N, K, h, 1, dh]
        e = self._heads(q_emb @ self.q.weight.t() * scale)  # [h, F, dh]
        w = torch.softmax(e @ kt + a @ kt, dim=-1)  # [B, N, K, h, F, S]
        return self.drop((w @ v).transpose(-2, -3).flatten(-2))

    def fold_out(self, weight: Tensor) -> tuple[Tensor, Tensor]:
        """x -> weight @ out(x + b_v) as (matrix, bias) on `forward`'s output."""
        return weight @ self.out.weight, weight @ (self.out.weight @ self.v.bias + self.out.bias)


class RiskHead(nn.Module):
    """risk_t = Linear(F_risk_t), F_risk_t = ReLU(LN(W (r_tok + e_t))): the hidden F_risk is
    shared with the cross-attention; W is applied to the token and the step embedding apart."""

    def __init__(self, d: int) -> None:
        super().__init__()
        self.lin = nn.Linear(d, d)
        self.norm = nn.LayerNorm(d)
        self.out = nn.Linear(d, 1)

    def forward(self, r_tok: Tensor, emb: Tensor) -> tuple[Tensor, Tensor]:
        hidden = torch.relu(self.norm(self.lin(r_tok).unsqueeze(-2) + emb @ self.lin.weight.t()))
        return self.out(hidden).squeeze(-1), hidden  # [B, N, K, F], [B, N, K, F, d]


# ------------------------------------------------------------------------------------------------
# the network
# ------------------------------------------------------------------------------------------------


class RiskPredictor(nn.Module):
    """See the module docstring for what attends to what."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.cfg = cfg
        d, h, p, c = cfg.hidden, cfg.num_heads, cfg.dropout, cfg.rel_hidden
        self.agent_embed = mlp(cfg.agent_hist_dim + cfg.agent_attr_dim, d, d)
        self.point_embed = mlp(2 + 2, d, d)  # point (x, y) and direction to the next point
        self.map_attr_embed = mlp(cfg.map_attr_dim, d, d)
        self.map_fuse = mlp(2 * d, d, d)
        self.rel_temporal = RelativeEncoding(6, c)
        self.rel_map = RelativeEncoding(6, c)
        self.rel_agent = RelativeEncoding(9, c)  # with relative velocity and closing speed
        self.rel_hist = RelativeEncoding(6, c)
        self.temporal_attn = RelAttention(d, h, p, self_attention=True, d_rel=c)
        self.map_attn = RelAttention(d, h, p, d_rel=c)
        self.agent_attn = RelAttention(d, h, p, self_attention=True, d_rel=c)
        # N(0, 1) like nn.Embedding: distinct modes from the start, so winner-takes-all can split them
        self.mode_queries = nn.Parameter(torch.randn(cfg.num_modes, d))
        self.refine_agent = nn.ModuleList(RelAttention(d, h, p, True, d_rel=c) for _ in range(cfg.num_refine))
        self.refine_hist = nn.ModuleList(RelAttention(d, h, p, d_rel=c) for _ in range(cfg.num_refine))
        self.refine_mode = nn.ModuleList(RelAttention(d, h, p, True) for _ in range(cfg.num_refine))
        self.to_q_traj = nn.Linear(d, d)
        self.to_f_risk = nn.Linear(d, d)
        self.future_embed_traj = nn.Parameter(torch.randn(cfg.future_steps, d) * 0.1)
        self.future_embed_risk = nn.Parameter(torch.randn(cfg.future_steps, d) * 0.1)
        self.risk_head = RiskHead(d)
        self.cross_attn = (RiskCrossAttention(d, h, p, cfg.risk_key_stride)
                           if cfg.use_risk_cross_attention else None)
        self.traj_head = mlp(2 * d if cfg.use_risk_cross_attention else d, d, 2)
        self.mode_head = mlp(d, d, 1)
        self.conflict_head = mlp(2 * d, d, 1) if cfg.use_conflict_head else None

    # --- encoders ---------------------------------------------------------------------------

    def _history_poses(self, agent_hist: Tensor) -> Tensor:
        """Per-step poses (x, y, cos, sin) in the agent's own frame, unit-normalised angles."""
        c, s = agent_hist[..., 4], agent_hist[..., 5]
        n = torch.sqrt(torch.clamp(c * c + s * s, min=1e-12))
        return torch.stack([agent_hist[..., 0], agent_hist[..., 1], c / n, s / n], dim=-1)

    def _step_times(self, ref: Tensor) -> Tensor:
        H = self.cfg.history_steps
        return (torch.arange(H, dtype=ref.dtype, device=ref.device) - (H - 1)) * self.cfg.hist_dt

    def _embed(self, agent_hist: Tensor, agent_attr: Tensor, map_points: Tensor, map_attr: Tensor):
        """1. per-step agent tokens [B, N, H, d] and per-polyline map tokens [B, M, d]."""
        B, N, H = agent_hist.shape[:3]
        attr = agent_attr.unsqueeze(2).expand(B, N, H, agent_attr.shape[-1])
        x_hist = self.agent_embed(torch.cat([agent_hist, attr], dim=-1))
        step = map_points[:, :, 1:] - map_points[:, :, :-1]
        step = torch.cat([step, step[:, :, -1:]], dim=2)
        pts = self.point_embed(torch.cat([map_points, step], dim=-1))  # [B, M, P, d]
        x_map = self.map_fuse(torch.cat([pts.max(dim=2).values, self.map_attr_embed(map_attr)], dim=-1))
        return x_hist, x_map

    def _scene_velocity(self, agent_hist: Tensor, apose: Tensor) -> Tensor:
        """Last observed velocity [B, N, 2] rotated from the agent's own frame into the scene frame."""
        H = agent_hist.shape[2]
        v = agent_hist[:, :, H - 1, 2:4]
        c, s = apose[..., 2], apose[..., 3]
        return torch.stack([c * v[..., 0] - s * v[..., 1], s * v[..., 0] + c * v[..., 1]], dim=-1)

    def forward(
        self,
        agent_hist: Tensor,
        agent_hist_mask: Tensor,
        agent_pose: Tensor,
        agent_attr: Tensor,
        agent_mask: Tensor,
        map_points: Tensor,
        map_pose: Tensor,
        map_attr: Tensor,
        map_mask: Tensor,
    ) -> dict[str, Tensor]:
        K = self.cfg.num_modes
        hist_mask = agent_hist_mask & agent_mask.unsqueeze(-1)
        x_hist, x_map = self._embed(agent_hist, agent_attr, map_points, map_attr)
        x_hist, hpose, t = self._temporal(x_hist, agent_hist, hist_mask)
        x_agent, rel_aa, aa_mask = self._interact(x_hist[:, :, agent_hist.shape[2] - 1], x_map, agent_hist,
                                                  agent_pose, agent_mask, map_pose, map_mask)
        # 4. mode tokens [B, K, N, d] (mode-major so agent-agent attention runs per mode)
        x = x_agent.unsqueeze(1) + self.mode_queries.reshape(1, K, 1, -1)
        tok = self._refine(x, x_hist, hpose, t, hist_mask, rel_aa, aa_mask)
        return self._decode(tok, x_agent, agent_hist, agent_mask)

    def _temporal(self, x_hist: Tensor, agent_hist: Tensor, hist_mask: Tensor
                  ) -> tuple[Tensor, Tensor, Tensor]:
        """2. temporal attention over each agent's history (all steps share the agent's frame);
        returns the attended history tokens [B, N, H, d], step poses [B, N, H, 4], step times [H]."""
        B, N, H = agent_hist.shape[:3]
        hpose = self._history_poses(agent_hist)  # [B, N, H, 4]
        t = self._step_times(agent_hist)
        dt = (t.unsqueeze(0) - t.unsqueeze(1)).expand(B, N, H, H)  # sender - receiver
        rel_t = self.rel_temporal(relative_features(hpose, hpose, dt, self.cfg.distance_scale))
        t_mask = hist_mask.unsqueeze(-2).expand(B, N, H, H)
        return self.temporal_attn(x_hist, x_hist, rel_t, t_mask), hpose, t

    def _interact(self, x_agent: Tensor, x_map: Tensor, agent_hist: Tensor, agent_pose: Tensor,
                  agent_mask: Tensor, map_pose: Tensor, map_mask: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """3. agent-map, agent-agent (scene frame poses; agent pairs also see relative velocity);
        returns agent tokens [B, N, d], the agent-pair encoding [B, N, N, c] and its mask."""
        cfg = self.cfg
        apose = pose_from_xyh(agent_pose)
        mpose = pose_from_xyh(map_pose)
        rel_am = self.rel_map(relative_features(apose, mpose, None, cfg.distance_scale))
        am_mask = agent_mask.unsqueeze(-1) & map_mask.unsqueeze(-2)
        x_agent = self.map_attn(x_agent, x_map, rel_am, am_mask)
        vel = self._scene_velocity(agent_hist, apose)
        rel_aa = self.rel_agent(relative_features(apose, apose, None, cfg.distance_scale, vel, vel,
                                                  cfg.speed_scale))  # [B, N, N, c]
        aa_mask = agent_mask.unsqueeze(-1) & agent_mask.unsqueeze(-2)
        return self.agent_attn(x_agent, x_agent, rel_aa, aa_mask), rel_aa, aa_mask

    def _refine(self, x: Tensor, x_hist: Tensor, hpose: Tensor, t: Tensor, hist_mask: Tensor,
                rel_aa: Tensor, aa_mask: Tensor) -> Tensor:
        """5. cascaded refinement of the mode tokens x [B, K, N, d]: agent-agent per mode, the
        agent's own history, then its K modes; returns [B, N, K, d]."""
        B, K, N = x.shape[:3]
        H = x_hist.shape[2]
        origin = torch.zeros_like(hpose[:, :, :1])
        origin = torch.cat([origin[..., :2], torch.ones_like(origin[..., :1]), origin[..., 3:]], dim=-1)
        dt_h = t.reshape(1, 1, 1, H).expand(B, N, 1, H)  # history step time - now
        rel_h = self.rel_hist(relative_features(origin, hpose, dt_h, self.cfg.distance_scale))  # [B,N,1,H,c]
        h_mask = hist_mask.unsqueeze(-2).expand(B, N, K, H)
        rel_aa_k = rel_aa.unsqueeze(1)  # [B, 1, N, N, c], broadcast over modes
        aa_mask_k = aa_mask.unsqueeze(1).expand(B, K, N, N)
        for agent_l, hist_l, mode_l in zip(
            self.refine_agent, self.refine_hist, self.refine_mode, strict=True
        ):
            x = agent_l(x, x, rel_aa_k, aa_mask_k)  # [B,K,N,d]
            xn = x.transpose(1, 2)  # [B, N, K, d]
            xn = hist_l(xn, x_hist, rel_h, h_mask)  # senders: the agent's own history
            xn = mode_l(xn, xn, None, None)  # all K modes of one agent see each other
            x = xn.transpose(1, 2)
        return x.transpose(1, 2)  # [B, N, K, d]

    def _decode(self, tok: Tensor, x_agent: Tensor, agent_hist: Tensor,
                agent_mask: Tensor) -> dict[str, Tensor]:
        """6. risk and trajectory heads, 7. joint mode head, 8. conflict head."""
        cfg = self.cfg
        B, N, H = agent_hist.shape[:3]
        q_tok, r_tok = self.to_q_traj(tok), self.to_f_risk(tok)  # [B, N, K, d]
        risk, f_risk = self.risk_head(r_tok, self.future_embed_risk)  # [B, N, K, F], [B, N, K, F, d]
        # traj head's first Linear on [Q_traj_t; F_c_t] without the concat: W_q (q_tok + e_t) + b
        # split into a per agent-mode and a per step term, W_c F_c folded into the out-projection
        lin, d = self.traj_head[0], cfg.hidden
        w_q = lin.weight[:, :d]
        step = self.future_embed_traj @ w_q.t() + lin.bias  # [F, d]
        pre = (q_tok @ w_q.t()).unsqueeze(3)  # [B, N, K, 1, d]
        if self.cross_attn is not None:
            w_c, b_c = self.cross_attn.fold_out(lin.weight[:, d:])
            attn = self.cross_attn(q_tok, self.future_embed_traj, f_risk)  # [B, N, K, F, d]
            pre = attn @ w_c.t() + pre + (step + b_c)
        else:
            pre = pre + step
        hidden = self.traj_head[2](self.traj_head[1](pre))
        last = self.traj_head[3]
        if cfg.cv_anchor:  # last observed velocity (agent frame) times future time, shared by all modes
            v = agent_hist[:, :, H - 1, 2:4]
            tf = torch.arange(1, cfg.future_steps + 1, dtype=v.dtype, device=v.device) * cfg.hist_dt
            cv = v.reshape(B, N, 1, 1, 2) * tf.reshape(1, 1, 1, -1, 1)  # [B, N, 1, F, 2]
            traj = hidden @ last.weight.t() + (cv + last.bias)  # the bias joins the small anchor
        else:
            traj = last(hidden)

        am = agent_mask.to(tok.dtype).unsqueeze(-1)  # [B, N, 1]
        per_agent = self.mode_head(tok).squeeze(-1)  # [B, N, K]
        mode_logits = (per_agent * am).sum(1) / am.sum(1).clamp(min=1.0)
        out = {"traj": traj, "risk": risk, "mode_logits": mode_logits}
        if self.conflict_head is not None:  # beside the risk head: the agent token and its risk tokens
            feats = torch.cat([x_agent, r_tok.amax(dim=2)], dim=-1)
            out["conflict_logit"] = self.conflict_head(feats).squeeze(-1)
        return out
