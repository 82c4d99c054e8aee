"""One fused scenario score: a calibrated logistic combiner over the model's screening evidence.

The combiner is fitted on training-side windows (the dev files of a run: never the files a report
scores) by `riskscreen export --fit-split`, and stored in the ONNX metadata (`riskscreen.combiner`),
so `screen`, `report` and the service compute the same number for the same window. numpy only.

Features of one segment (`FUSION_FEATURES`), all from its history and the network's outputs:

| name | value |
|---|---|
| `risk_peak` | log1p(max over real agents and steps of the mode-weighted predicted risk) |
| `conflict_head` | logit of the largest per-agent conflict-head probability |
| `pred_conflict` | predicted-future conflict probability (FLUID rule on the K modes, `model.future_ssm`) |
| `pred_inv_ttc` | log1p(mode-weighted max predicted-future 1/TTC) |
| `last_inv_ttc` | log1p(max 1/TTC at the last history frame over the segment's agents) |

A model without a fitted combiner (untrained test models) uses `UNFITTED`: the probability is a
monotone function of `risk_peak` alone and is flagged `calibrated = False`.
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Mapping, Sequence

import numpy as np

from model.future_ssm import MIN_TTC_S

FUSION_FEATURES: tuple[str, ...] = ("risk_peak", "conflict_head", "pred_conflict", "pred_inv_ttc",
                                    "last_inv_ttc")
METADATA_KEY = "combiner"  # riskscreen.combiner in the ONNX metadata
LOGIT_CLIP = 1e-6  # probabilities are clipped to [clip, 1 - clip] before the logit


def logit(p: float) -> float:
    p = min(max(float(p), LOGIT_CLIP), 1.0 - LOGIT_CLIP)
    return math.log(p / (1.0 - p))


def capped_inverse_ttc(ttc: np.ndarray) -> np.ndarray:
    """1 / max(TTC, MIN_TTC_S), 0 where TTC is inf or NaN (no closing partner)."""
    t = np.asarray(ttc, dtype=np.float64)
    return np.where(np.isfinite(t), 1.0 / np.maximum(t, MIN_TTC_S), 0.0)


def last_frame_ttc(segments, reals) -> list[np.ndarray]:
    """Per segment, (n,) box TTC (s) at the last history frame of each agent present there against
    the others (inf for the rest), all segments in one vectorised call (group = segment)."""
    from risk_labels.config import SSMConfig
    from risk_labels.ssm import ttc
    from risk_labels.types import AgentStates

    outs = [np.full(len(seg.agent_ids), np.inf) for seg in segments]
    cols: dict[str, list[np.ndarray]] = {k: [] for k in ("x", "y", "vx", "vy", "psi", "length", "width",
                                                         "agent_type", "group")}
    where: list[tuple[int, np.ndarray]] = []
    for s, (seg, real) in enumerate(zip(segments, reals, strict=True)):
        idx = np.flatnonzero(np.asarray(real, dtype=bool))
        if idx.size < 2:
            continue
        last = np.asarray(seg.valid).shape[1] - 1
        for name, src in (("x", seg.x), ("y", seg.y), ("vx", seg.vx), ("vy", seg.vy), ("psi", seg.heading)):
            cols[name].append(np.asarray(src, dtype=np.float64)[idx, last])
        cols["length"].append(np.asarray(seg.length, dtype=np.float64)[idx])
        cols["width"].append(np.asarray(seg.width, dtype=np.float64)[idx])
        cols["agent_type"].append(np.asarray(seg.agent_types)[idx])
        cols["group"].append(np.full(idx.size, s, np.int64))
        where.append((s, idx))
    if where:
        states = AgentStates(**{k: np.concatenate(v) for k, v in cols.items()})
        values = ttc(states, SSMConfig())
        start = 0
        for s, idx in where:
            outs[s][idx] = values[start:start + idx.size]
            start += idx.size
    return outs


def segment_features(risk_peak: float, conflict_max: float, pred_conflict: float, pred_inv_ttc: float,
                     last_inv_ttc: float) -> dict[str, float]:
    """The FUSION_FEATURES of one segment from its raw evidence (probabilities, 1/s)."""
    return {
        "risk_peak": math.log1p(max(float(risk_peak), 0.0)),
        "conflict_head": logit(conflict_max),
        "pred_conflict": float(pred_conflict),
        "pred_inv_ttc": math.log1p(max(float(pred_inv_ttc), 0.0)),
        "last_inv_ttc": math.log1p(max(float(last_inv_ttc), 0.0)),
    }


@dataclasses.dataclass(frozen=True)
class Combiner:
    """p(conflict) = sigmoid(bias + sum_f w_f (x_f - mean_f) / scale_f)."""

    features: tuple[str, ...]
    mean: tuple[float, ...]
    scale: tuple[float, ...]
    weights: tuple[float, ...]
    bias: float
    calibrated: bool = True
    fitted_on: str = ""  # what it was fitted on (files, windows, positives)

    def logit(self, values: Mapping[str, float]) -> float:
        z = self.bias
        for f, m, s, w in zip(self.features, self.mean, self.scale, self.weights, strict=True):
            z += w * (float(values[f]) - m) / s
        return z

    def probability(self, values: Mapping[str, float]) -> float:
        z = self.logit(values)
        return 1.0 / (1.0 + math.exp(-z)) if z >= 0 else math.exp(z) / (1.0 + math.exp(z))

    def to_json(self) -> str:
        return json.dumps(dataclasses.asdict(self), sort_keys=True)

    @classmethod
    def from_json(cls, text: str) -> Combiner:
        raw = json.loads(text)
        try:
            c = cls(features=tuple(raw["features"]), mean=tuple(map(float, raw["mean"])),
                    scale=tuple(map(float, raw["scale"])), weights=tuple(map(float, raw["weights"])),
                    bias=float(raw["bias"]), calibrated=bool(raw.get("calibrated", True)),
                    fitted_on=str(raw.get("fitted_on", "")))
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"combiner metadata is malformed ({exc})") from None
        unknown = [f for f in c.features if f not in FUSION_FEATURES]
        if unknown or not (len(c.features) == len(c.mean) == len(c.scale) == len(c.weights)):
            raise ValueError(f"combiner metadata is malformed (features {list(c.features)})")
        return c


def combiner_from_metadata(metadata: Mapping[str, str]) -> Combiner:
    """The model's combiner from its `riskscreen.*` metadata (prefix stripped); UNFITTED if none."""
    raw = metadata.get(METADATA_KEY)
    return UNFITTED if not raw else Combiner.from_json(raw)


UNFITTED = Combiner(features=("risk_peak",), mean=(0.0,), scale=(1.0,), weights=(1.0,), bias=0.0,
                    calibrated=False, fitted_on="not fitted: a monotone function of risk_peak only")


def fit_combiner(rows: Sequence[Mapping[str, float]], labels: Sequence[bool],
                 features: Sequence[str] = FUSION_FEATURES, l2: float = 1e-2, fitted_on: str = "",
                 iterations: int = 50) -> Combiner:
    """L2-regularised logistic regression on standardised features, by Newton's method.

    Features that are constant on the fitting windows get weight 0 (nothing to learn from them).
    `l2` is the penalty on the standardised weights (per window: the loss is the mean log-loss).
    """
    y = np.asarray(labels, dtype=np.float64)
    if y.size == 0 or y.min() == y.max():
        raise ValueError("fit_combiner needs windows of both classes")
    x = np.array([[float(r[f]) for f in features] for r in rows], dtype=np.float64)
    if not np.isfinite(x).all():
        bad = sorted({features[j] for j in np.nonzero(~np.isfinite(x))[1]})
        raise ValueError(f"fit_combiner: non-finite feature values in {', '.join(bad)}")
    mean = x.mean(0)
    scale = x.std(0)
    constant = scale < 1e-12
    scale = np.where(constant, 1.0, scale)
    z = np.where(constant, 0.0, (x - mean) / scale)
    a = np.column_stack([np.ones(len(y)), z])
    w = np.zeros(a.shape[1])
    w[0] = math.log(y.mean() / (1.0 - y.mean()))
    penalty = np.full(a.shape[1], l2)
    penalty[0] = 0.0  # the bias is not shrunk
    n = len(y)
    for _ in range(iterations):
        p = 1.0 / (1.0 + np.exp(-(a @ w)))
        grad = a.T @ (p - y) / n + penalty * w
        hess = (a * (p * (1 - p))[:, None]).T @ a / n + np.diag(penalty + 1e-12)
        step = np.linalg.solve(hess, grad)
        w -= step
        if np.max(np.abs(step)) < 1e-10:
            break
    weights = np.where(constant, 0.0, w[1:])
    return Combiner(features=tuple(features), mean=tuple(mean.tolist()), scale=tuple(scale.tolist()),
                    weights=tuple(weights.tolist()), bias=float(w[0]), calibrated=True, fitted_on=fitted_on)
