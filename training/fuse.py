"""Fit an exported model's fused scenario score (`model.fusion`) on training-side windows.

The model is run through the same path as `screen` and the service (`OnnxScreener` ->
`decode_outputs`), the FUSION_FEATURES of every window are collected with its FLUID label, and a
logistic combiner is fitted and written into the ONNX metadata (`riskscreen.combiner`) and the
model card. Fit on the dev files of the training run (never the reported test files): the network
was not trained on them, so the combiner sees the network as a screen would.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from model.fusion import METADATA_KEY, Combiner, fit_combiner


def fusion_rows(model_path: str | Path, windows: Sequence, batch_size: int = 32,
                progress: bool = True) -> tuple[list[dict[str, float]], np.ndarray]:
    """(feature rows, labels) of `windows` under the model at `model_path` (rejected windows skipped)."""
    from risk_labels.progress import progress as progress_bar
    from training.screen import OnnxScreener, ScreenConfig, _batches

    scorer = OnnxScreener(model_path, ScreenConfig(batch_size=batch_size))
    rows, labels = [], []
    with progress_bar(total=len(windows), desc="fuse", unit="window", disable=not progress) as bar:
        for batch in _batches(windows, batch_size):
            try:
                results = scorer.results([w.segment for w in batch])
            except ValueError:
                results = []
                for w in batch:
                    try:
                        results.extend(scorer.results([w.segment]))
                    except ValueError:
                        results.append(None)
            for w, r in zip(batch, results, strict=True):
                if r is not None:
                    rows.append(r["features"])
                    labels.append(w.conflict_result().label)
            bar.update(len(batch))
    return rows, np.asarray(labels, dtype=bool)


def fit_and_store(model_path: str | Path, cache_dir: str | Path, recordings: Sequence[str],
                  max_windows: int | None = None, seed: int = 0, progress: bool = True) -> Combiner:
    """Fit the combiner on the windows of `recordings` in `cache_dir` and store it in the model."""
    from model.export import update_metadata
    from training.dataset import load_windows

    windows = load_windows(cache_dir, recordings, max_windows, seed=seed)
    if not windows:
        raise ValueError(f"no windows of the {len(recordings)} fitting recordings in {cache_dir}")
    rows, labels = fusion_rows(model_path, windows, progress=progress)
    files = sorted({"/".join(r.split("/")[:2]) for r in recordings})
    note = f"{len(rows)} windows ({int(labels.sum())} conflicts) of {len(files)} dev recording files"
    combiner = fit_combiner(rows, labels, fitted_on=note)
    update_metadata(model_path, {METADATA_KEY: combiner.to_json()},
                    {"combiner": dataclasses.asdict(combiner)})
    return combiner
