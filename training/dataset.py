"""Cache windows -> batches of network inputs and targets (torch), through `model.features`.

Features are built per batch by the same numpy `build_features` the service calls (no
train/serve skew). Agent and polyline axes are padded up to bucket multiples, so a run sees few
distinct shapes; padded rows are masked and never change valid outputs.
"""

from __future__ import annotations

import functools
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset

from model.features import FeatureConfig, build_features, build_targets
from training.windows import Window

TARGET_NAMES = ("target_traj", "target_valid", "target_risk", "target_risk_valid", "target_conflict",
                "target_conflict_valid")


def bucket(n: int, step: int, cap: int | None = None) -> int:
    """`n` rounded up to a multiple of `step` (at least `step`), never above `cap` unless n is."""
    b = max(step, -(-max(n, 1) // step) * step)
    if cap is not None:
        b = max(min(b, cap), n)
    return b


class WindowDataset(Dataset):
    """A list of windows held in memory (shards are small; loading them once is cheapest)."""

    def __init__(self, windows: Sequence[Window]) -> None:
        self.windows = list(windows)

    def __len__(self) -> int:
        return len(self.windows)

    def __getitem__(self, i: int) -> Window:
        return self.windows[i]


def _pad_axis1(a: np.ndarray, size: int) -> np.ndarray:
    """Zero / False rows appended on axis 1 (the padding convention of build_features)."""
    extra = size - a.shape[1]
    if extra <= 0:
        return np.ascontiguousarray(a)
    pad = [(0, 0)] * a.ndim
    pad[1] = (0, extra)
    return np.pad(a, pad)


def collate_windows(
    windows: Sequence[Window],
    feature_cfg: FeatureConfig,
    agent_bucket: int = 8,
    polyline_bucket: int = 16,
) -> dict[str, Any]:
    """Windows -> dict of tensors (feature names + TARGET_NAMES) plus `scenario`, `recording`,
    `frames` (SceneFrames) and `hist_risk` [B, N] (label-units risk at the last history frame)."""
    feats, frames = build_features([w.segment for w in windows], feature_cfg)
    targets = build_targets(windows, frames, feature_cfg)
    n = bucket(feats["agent_mask"].shape[1], agent_bucket, feature_cfg.max_agents)
    m = bucket(feats["map_mask"].shape[1], polyline_bucket, feature_cfg.max_polylines)
    arrays = {k: _pad_axis1(v, m if k.startswith("map_") else n) for k, v in feats.items()}
    arrays.update({k: _pad_axis1(v, n) for k, v in targets.items()})
    batch: dict[str, Any] = {k: torch.from_numpy(v) for k, v in arrays.items()}
    n_pad = batch["agent_mask"].shape[1]
    hist_risk = np.full((len(windows), n_pad), np.nan, np.float64)
    for i, w in enumerate(windows):
        r = w.hist_labels.get("risk")
        if r is not None:
            hist_risk[i, : len(r)] = r
    batch["hist_risk"] = torch.from_numpy(hist_risk)
    batch["scenario"] = [w.scenario for w in windows]
    batch["recording"] = [w.recording for w in windows]
    batch["frames"] = frames
    return batch


def make_loader(
    windows: Sequence[Window],
    feature_cfg: FeatureConfig,
    batch_size: int,
    shuffle: bool,
    seed: int = 0,
    agent_bucket: int = 8,
    polyline_bucket: int = 16,
) -> DataLoader:
    """Single-process loader (the machines have 2 cores; worker processes would only compete)."""
    gen = torch.Generator()
    gen.manual_seed(seed)
    collate = functools.partial(
        collate_windows, feature_cfg=feature_cfg, agent_bucket=agent_bucket, polyline_bucket=polyline_bucket
    )
    return DataLoader(
        WindowDataset(windows),
        batch_size=batch_size,
        shuffle=shuffle,
        generator=gen,
        collate_fn=collate,
        num_workers=0,
        drop_last=False,
    )


def cache_recordings(cache_dir: str | Path) -> list[str]:
    """Recording names stored in the cache (from the shard metadata, without loading windows)."""
    from training.cache import read_shard_meta

    paths = sorted(Path(cache_dir).glob("*.npz"))
    if not paths:
        raise FileNotFoundError(f"no cache shards (*.npz) under {cache_dir}; run `riskscreen build-cache`")
    names: list[str] = []
    for p in paths:
        names.extend(read_shard_meta(p).get("recordings", []))
    return sorted(set(names))


def load_windows(
    cache_dir: str | Path,
    recordings: Iterable[str] | None = None,
    max_windows: int | None = None,
    seed: int = 0,
    min_agents: int = 1,
) -> list[Window]:
    """Windows of the given recordings (names or recording files; None = all), in shard order.

    With `max_windows`, a seeded uniform random subset over all matching windows (so a budgeted run
    still sees every scenario); shards are read one at a time and only the drawn windows are kept,
    so memory follows the subset, not the cache.
    """
    from training.cache import keeps_recording, load_shard

    paths = sorted(Path(cache_dir).glob("*.npz"))
    wanted = None if recordings is None else set(recordings)
    keep_idx: list[np.ndarray] = []
    for p in paths:  # cheap pass: only the per-window name and agent-count arrays are read
        with np.load(p, allow_pickle=False) as z:
            names, counts = z["recording"], z["num_agents"]
        kept = [keeps_recording(wanted, str(n)) and c >= min_agents
                for n, c in zip(names, counts, strict=True)]
        keep_idx.append(np.array(kept, dtype=bool))
    total = int(sum(k.sum() for k in keep_idx))
    if max_windows is not None and 0 < max_windows < total:
        chosen = np.zeros(total, dtype=bool)
        chosen[np.random.default_rng(seed).permutation(total)[:max_windows]] = True
        offset = 0
        for k in keep_idx:
            n = int(k.sum())
            k[k] = chosen[offset : offset + n]
            offset += n
    out: list[Window] = []
    for p, k in zip(paths, keep_idx, strict=True):
        if k.any():
            wins = load_shard(p)
            out.extend(w for w, keep in zip(wins, k, strict=True) if keep)
    return out


def to_device(batch: dict[str, Any], device: torch.device) -> dict[str, Any]:
    return {k: (v.to(device) if isinstance(v, torch.Tensor) else v) for k, v in batch.items()}
