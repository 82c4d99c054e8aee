"""Random feature arrays of the documented shapes (numpy only), for tests and benchmarks.

They follow the `build_features` contract (docs/ARCHITECTURE.md): padded agents and polylines are
all-masked zero rows, the last history step of every real agent is observed, poses in metres and
radians. Only shapes and masks matter here, not realism.
"""

from __future__ import annotations

import numpy as np


def synthetic_features(
    batch: int,
    agents: int,
    polylines: int,
    *,
    n_valid_agents: list[int] | None = None,
    n_valid_polylines: list[int] | None = None,
    history_steps: int = 10,
    points: int = 20,
    agent_attr_dim: int = 8,
    map_attr_dim: int = 8,
    seed: int = 0,
) -> dict[str, np.ndarray]:
    """Feature dict with `n_valid_*[b]` real rows per scene (default: all rows real)."""
    rng = np.random.default_rng(seed)
    B, N, M, H, P = batch, agents, polylines, history_steps, points
    nva = n_valid_agents if n_valid_agents is not None else [N] * B
    nvm = n_valid_polylines if n_valid_polylines is not None else [M] * B
    agent_mask = np.arange(N)[None, :] < np.asarray(nva)[:, None]
    map_mask = np.arange(M)[None, :] < np.asarray(nvm)[:, None]
    speed = rng.uniform(0, 12, size=(B, N, 1))
    t = (np.arange(H) - (H - 1)) * 0.1
    dh = rng.normal(0, 0.05, size=(B, N, 1)) * t
    hist = np.zeros((B, N, H, 6))
    hist[..., 0] = speed * t + rng.normal(0, 0.1, (B, N, H))
    hist[..., 1] = rng.normal(0, 0.1, (B, N, H))
    hist[..., 2] = speed + rng.normal(0, 0.3, (B, N, H))
    hist[..., 3] = rng.normal(0, 0.3, (B, N, H))
    hist[..., 4] = np.cos(dh)
    hist[..., 5] = np.sin(dh)
    hist_mask = rng.random((B, N, H)) > 0.2
    hist_mask[..., H - 1] = True
    hist_mask &= agent_mask[..., None]
    hist *= hist_mask[..., None]
    pose = np.concatenate([rng.normal(0, 20, (B, N, 2)), rng.uniform(-np.pi, np.pi, (B, N, 1))], -1)
    attr = np.zeros((B, N, agent_attr_dim))
    attr[..., 0] = rng.uniform(3.5, 5.5, (B, N))
    attr[..., 1] = rng.uniform(1.6, 2.2, (B, N))
    attr[np.arange(B)[:, None], np.arange(N)[None, :], 2 + rng.integers(0, agent_attr_dim - 2, (B, N))] = 1
    s = np.linspace(-10, 10, P)
    mpts = np.stack([s[None, None].repeat(B, 0).repeat(M, 1), rng.normal(0, 0.3, (B, M, P))], -1)
    mpose = np.concatenate([rng.normal(0, 30, (B, M, 2)), rng.uniform(-np.pi, np.pi, (B, M, 1))], -1)
    mattr = np.zeros((B, M, map_attr_dim))
    mattr[np.arange(B)[:, None], np.arange(M)[None, :], rng.integers(0, map_attr_dim, (B, M))] = 1
    am, mm = agent_mask[..., None], map_mask[..., None]
    return {
        "agent_hist": hist.astype(np.float32),
        "agent_hist_mask": hist_mask,
        "agent_pose": (pose * am).astype(np.float32),
        "agent_attr": (attr * am).astype(np.float32),
        "agent_mask": agent_mask,
        "map_points": (mpts * mm[..., None]).astype(np.float32),
        "map_pose": (mpose * mm).astype(np.float32),
        "map_attr": (mattr * mm).astype(np.float32),
        "map_mask": map_mask,
    }
