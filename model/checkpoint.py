"""The training checkpoint's schema, in one place for the writer (`training.train`) and the readers
(`model.export`, `riskscreen evaluate --checkpoint`, `train --resume`).

A checkpoint is a `torch.save` dict. `MODEL_KEYS` are what exporting needs (`REQUIRED` of them at
least); `RESUME_KEYS` are what continuing a run needs on top of them; `INFO_KEYS` describe the run
for the model card.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

MODEL_KEYS: dict[str, str] = {
    "model_state": "state_dict of the RiskPredictor",
    "model_config": "dataclasses.asdict(ModelConfig)",
    "preset": "model preset name",
    "feature_config": "feature_config_dict(FeatureConfig) the model was trained with",
}
REQUIRED: tuple[str, ...] = ("model_state", "model_config")
RESUME_KEYS: dict[str, str] = {
    "optimizer": "AdamW state_dict",
    "step": "optimiser steps taken",
    "epoch": "epochs finished",
    "elapsed_seconds": "training wall-clock time so far (the --max-minutes budget)",
    "best_fde": "best dev minJointFDE so far (m)",
    "torch_rng": "torch RNG state",
}
INFO_KEYS: dict[str, str] = {
    "train_config": "dataclasses.asdict(TrainConfig)",
    "metrics": "the last epoch's metrics row",
    "training_data": "one-line description of the training and dev windows",
    "training_recordings": "recording files of train + dev (screen warns about them)",
    "command": "the command line that trained it",
}


def make_checkpoint(**values: Any) -> dict[str, Any]:
    """A checkpoint dict; refuses unknown keys and missing model keys (the schema above)."""
    known = MODEL_KEYS.keys() | RESUME_KEYS.keys() | INFO_KEYS.keys()
    unknown = sorted(set(values) - known)
    if unknown:
        raise KeyError(f"checkpoint: unknown keys {unknown}")
    missing = sorted(set(REQUIRED) - set(values))
    if missing:
        raise KeyError(f"checkpoint: missing {missing}")
    return dict(values)


def read_checkpoint(path: str | Path, map_location: str = "cpu", need_resume: bool = False) -> dict[str, Any]:
    """The checkpoint dict at `path`; clear errors when the file is missing or is not one of ours."""
    import torch

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint {path} does not exist")
    ckpt = torch.load(path, map_location=map_location, weights_only=False)
    need = list(REQUIRED) + (list(RESUME_KEYS) if need_resume else [])
    missing = [k for k in need if not isinstance(ckpt, dict) or k not in ckpt]
    if missing:
        raise ValueError(f"{path}: not a riskscreen checkpoint (missing {', '.join(missing)})")
    return ckpt
