"""Screening: score every window from its history only, label it from its future, rank.

One row per window (`RANKED_COLUMNS`): the learned model's scenario score and the agent that
drives it, the ground-truth conflict label (`training.conflicts`), and every baseline screener
evaluated at the last history frame and aggregated per window by the max over its agents:

| column | screener | from |
|---|---|---|
| `score` | the model: aggregated mode-probability-weighted future risk | ONNX outputs |
| `physics_risk` | integrated risk (DRF x dynamic cost) | `hist_labels["risk"]` |
| `inv_ttc` | 1 / TTC (2D box, constant velocity) | `hist_labels["ttc"]` |
| `inv_thw` | 1 / THW | `hist_labels["thw"]` |
| `drac` | DRAC | `hist_labels["drac"]` |
| `inv_pet` | 1 / predicted PET (constant velocity) | `hist_labels["pet"]` |
| `podar` | PODAR | `hist_labels["podar"]` |
| `model_no_attn` | the w/o-cross-attention model, same aggregation | second ONNX file |

Missing measures (no leader, no other agent: TTC = inf, NaN) score 0; TTC = 0 scores +inf.

Scenario aggregation of the model (`ScreenConfig.aggregation`), all from the per-agent, per-step
risk r[n, f] = sum_k p_k risk[n, k, f] (p = softmax of the joint mode logits, risk in label
units), over the agents real at the last history frame:

- `max` (default, identical to `model.features.decode_outputs`' `score`): max over n and f;
- `mean`: mean over n and f;
- `topk-mean`: mean of the `top_k_agents` largest per-agent peaks max_f r[n, f].

The driver is always the agent with the largest peak max_f r[n, f].
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Callable, Iterable, Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from training.conflicts import ConflictConfig, WindowTracks, label_window

AGGREGATIONS: tuple[str, ...] = ("max", "mean", "topk-mean")

BASELINES: dict[str, tuple[str, bool]] = {
    # column: (hist_labels metric, inverted)
    "physics_risk": ("risk", False),
    "inv_ttc": ("ttc", True),
    "inv_thw": ("thw", True),
    "drac": ("drac", False),
    "inv_pet": ("pet", True),
    "podar": ("podar", False),
}
"""Baseline screeners: the window's max over agents of the (inverted) measure at the last history frame."""

METHOD_LABELS: dict[str, str] = {
    "score": "model",
    "model_no_attn": "model w/o attn",
    "physics_risk": "physics risk",
    "inv_ttc": "1/TTC",
    "inv_thw": "1/THW",
    "drac": "DRAC",
    "inv_pet": "1/PET (predicted)",
    "podar": "PODAR",
}
"""Display names of the score columns, in report order."""

RANKED_COLUMNS: tuple[str, ...] = (
    "rank", "recording", "scenario", "start_frame", "n_agents", "score", "driver",
    "label", "min_ttc", "pet", "conflict_pair", *BASELINES,
)
METADATA_KEY = b"riskscreen.screen"


@dataclasses.dataclass(frozen=True)
class ScreenConfig:
    """Everything `riskscreen screen` can tune."""

    aggregation: str = "max"  # one of AGGREGATIONS
    top_k_agents: int = 3  # agents averaged by the topk-mean aggregation
    batch_size: int = 32  # windows per onnxruntime call
    threads: int = 1  # onnxruntime intra-op threads
    conflicts: ConflictConfig = dataclasses.field(default_factory=ConflictConfig)

    def __post_init__(self) -> None:
        if self.aggregation not in AGGREGATIONS:
            raise ValueError(f"aggregation {self.aggregation!r}: expected one of {', '.join(AGGREGATIONS)}")
        if self.top_k_agents < 1:
            raise ValueError(f"top_k_agents must be >= 1, got {self.top_k_agents}")
        if self.batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {self.batch_size}")


# --------------------------------------------------------------------------------------------
# scenario aggregation (the one place it is computed from raw outputs)
# --------------------------------------------------------------------------------------------


def aggregate_risk(risk: np.ndarray, real: np.ndarray, agent_ids: Sequence[str], method: str,
                   top_k: int = 3) -> tuple[float, str]:
    """(scenario score, driver id) from per-agent weighted risk (N, F) and the real-agent mask (N,)."""
    risk = np.asarray(risk, dtype=np.float64)
    real = np.asarray(real, dtype=bool)
    if not real.any() or risk.size == 0:
        return 0.0, ""
    idx = np.flatnonzero(real)
    peaks = risk[idx].max(axis=1)
    driver = str(agent_ids[int(idx[int(np.argmax(peaks))])])
    if method == "max":
        score = float(peaks.max())
    elif method == "mean":
        score = float(risk[idx].mean())
    elif method == "topk-mean":
        score = float(np.sort(peaks)[::-1][:top_k].mean())
    else:
        raise ValueError(f"aggregation {method!r}: expected one of {', '.join(AGGREGATIONS)}")
    return score, driver


def baseline_scores(hist_labels: dict[str, np.ndarray]) -> dict[str, float]:
    """Every baseline's window score: max over agents of the measure (inverted where needed)."""
    out = {}
    for col, (metric, inverted) in BASELINES.items():
        v = np.asarray(hist_labels.get(metric, np.zeros(0)), dtype=np.float64)
        v = v[~np.isnan(v)]
        if inverted:
            with np.errstate(divide="ignore"):
                v = np.where(v <= 0, np.inf, 1.0 / np.where(v <= 0, 1.0, v))
        out[col] = float(v.max()) if v.size else 0.0
    return out


# --------------------------------------------------------------------------------------------
# the model through onnxruntime
# --------------------------------------------------------------------------------------------


class OnnxScreener:
    """One exported model: features (its own FeatureConfig from the metadata) -> onnxruntime -> scores."""

    def __init__(self, path: str | Path, cfg: ScreenConfig) -> None:
        import onnxruntime as ort

        from model.features import FeatureConfig

        self.path = Path(path)
        if not self.path.is_file():
            raise FileNotFoundError(f"model {self.path} does not exist")
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = cfg.threads
        opts.inter_op_num_threads = 1
        try:
            self.session = ort.InferenceSession(str(self.path), opts, providers=["CPUExecutionProvider"])
        except Exception as exc:  # onnxruntime raises its own exception types
            raise ValueError(f"model {self.path}: onnxruntime cannot load it ({exc})") from None
        meta = self.session.get_modelmeta().custom_metadata_map
        raw = meta.get("riskscreen.feature_config")
        if raw is None:
            raise ValueError(f"model {self.path}: no riskscreen.feature_config metadata "
                             "(not a riskscreen export)")
        fields = {f.name for f in dataclasses.fields(FeatureConfig)}
        self.feature_cfg = FeatureConfig(**{k: v for k, v in json.loads(raw).items() if k in fields})
        self.input_names = [i.name for i in self.session.get_inputs()]
        self.cfg = cfg
        self.rejected = 0  # segments the feature builder refused (scored NaN)

    def outputs(self, segments: Sequence[Any]) -> tuple[list[Any], dict[str, np.ndarray]]:
        """(scene frames, raw outputs) of one batch of segments."""
        from model.features import build_features

        feats, frames = build_features(segments, self.feature_cfg)
        arrays = feats.as_dict()
        names = [o.name for o in self.session.get_outputs()]
        values = self.session.run(names, {n: arrays[n] for n in self.input_names})
        return frames, dict(zip(names, values, strict=True))

    def score(self, segments: Sequence[Any]) -> list[tuple[float, str]]:
        """(scenario score, driver id) per segment; a segment the feature builder rejects scores
        (NaN, "") and is counted in `rejected` (the others of its batch are scored one by one)."""
        try:
            return self._score_batch(segments)
        except ValueError:
            if len(segments) == 1:
                self.rejected += 1
                return [(float("nan"), "")]
            return [s for seg in segments for s in self.score([seg])]

    def _score_batch(self, segments: Sequence[Any]) -> list[tuple[float, str]]:
        from model.features import decode_outputs

        frames, out = self.outputs(segments)
        results = decode_outputs(frames, out, top_k=1, cfg=self.feature_cfg)
        scores = []
        for res in results:
            risk = np.stack([a["risk"] for a in res["agents"]]) if res["agents"] else np.zeros((0, 0))
            real = np.array([a["valid"] for a in res["agents"]], dtype=bool)
            ids = [a["id"] for a in res["agents"]]
            scores.append(aggregate_risk(risk, real, ids, self.cfg.aggregation, self.cfg.top_k_agents))
        return scores


# --------------------------------------------------------------------------------------------
# windows
# --------------------------------------------------------------------------------------------


def window_shards(paths: Sequence[str | Path], cache_dir: str | Path, feature_cfg: Any,
                  maps_dir: str | Path | None = None, labels_table: str | Path | None = None,
                  workers: int = 1, progress: bool = True) -> list[tuple[Path, int]]:
    """(shard path, window count) of every recording file under `paths`.

    A shard already in `cache_dir` is used when it was cut from the same file with the model's
    feature config (whatever its label source); the others are built (`training.cache.build_cache`,
    physics labels computed or taken from `labels_table`) and kept for next time.
    """
    from risk_labels.recordings import find_recording_files
    from training.cache import build_cache, config_hash, file_fingerprint, read_shard_meta, shard_path

    files: list[Path] = []
    for p in paths:
        if not Path(p).exists():
            raise FileNotFoundError(f"{p}: no such file or folder")
        files.extend(f.resolve() for f in find_recording_files(p))
    files = sorted(set(files))
    if not files:
        raise FileNotFoundError(f"no recording files under {', '.join(str(p) for p in paths)}")
    want = config_hash(feature_cfg)
    ready: dict[Path, tuple[Path, int]] = {}
    for f in files:
        shard = shard_path(cache_dir, f)
        try:
            meta = read_shard_meta(shard) if shard.is_file() else None
        except (OSError, ValueError, KeyError):
            meta = None
        if meta and meta.get("feature_config_hash") == want and meta.get("source") == file_fingerprint(f):
            ready[f] = (shard, int(meta.get("windows", 0)))
    missing = [f for f in files if f not in ready]
    if missing:
        results = build_cache(missing, cache_dir, feature_cfg=feature_cfg, workers=workers,
                              labels_parquet=labels_table, maps_dir=maps_dir, progress=progress)
        for f, r in zip(missing, results, strict=True):
            ready[f] = (Path(r.shard), r.windows)
    return [ready[f] for f in files]


def iter_shard_windows(shards: Iterable[tuple[Path, int]],
                       keep: Callable[[str], bool] | None = None) -> Iterator[Any]:
    """Windows of the shards in order; `keep(recording name)` filters them."""
    from training.cache import load_shard

    for shard, _ in shards:
        for w in load_shard(shard):
            if keep is None or keep(w.recording):
                yield w


def _batches(items: Iterable[Any], size: int) -> Iterator[list[Any]]:
    batch: list[Any] = []
    for it in items:
        batch.append(it)
        if len(batch) == size:
            yield batch
            batch = []
    if batch:
        yield batch


# --------------------------------------------------------------------------------------------
# screening
# --------------------------------------------------------------------------------------------


def screen_windows(windows: Iterable[Any], model: OnnxScreener, no_attn: OnnxScreener | None = None,
                   cfg: ScreenConfig | None = None, progress: bool = True,
                   total: int | None = None) -> dict[str, list]:
    """Columns of the ranked table (unsorted) for `windows`, scored batch by batch."""
    from tqdm import tqdm

    cfg = cfg or model.cfg
    cols: dict[str, list] = {c: [] for c in RANKED_COLUMNS if c != "rank"}
    if no_attn is not None:
        cols["model_no_attn"] = []
    with tqdm(total=total, desc="screen", unit="window", disable=not progress) as bar:
        for batch in _batches(windows, cfg.batch_size):
            segs = [w.segment for w in batch]
            scored = model.score(segs)
            other = no_attn.score(segs) if no_attn is not None else None
            for k, w in enumerate(batch):
                conflict = label_window(WindowTracks.from_window(w), cfg.conflicts)
                cols["recording"].append(w.recording)
                cols["scenario"].append(w.scenario)
                cols["start_frame"].append(int(w.start_frame))
                cols["n_agents"].append(int(w.num_agents))
                cols["score"].append(scored[k][0])
                cols["driver"].append(scored[k][1])
                cols["label"].append(bool(conflict.label))
                cols["min_ttc"].append(conflict.min_ttc)
                cols["pet"].append(conflict.pet)
                cols["conflict_pair"].append("" if conflict.pair is None else "|".join(conflict.pair))
                for col, value in baseline_scores(w.hist_labels).items():
                    cols[col].append(value)
                if other is not None:
                    cols["model_no_attn"].append(other[k][0])
            bar.update(len(batch))
    return cols


def rank_columns(cols: dict[str, list]) -> dict[str, np.ndarray]:
    """Sort by score (descending; ties by recording, start frame) and add `rank` (1 = riskiest)."""
    arrays = {k: np.asarray(v) for k, v in cols.items()}
    n = len(arrays["score"])
    if n == 0:
        return {"rank": np.zeros(0, np.int64), **arrays}
    order = np.lexsort((arrays["start_frame"], arrays["recording"], -arrays["score"].astype(np.float64)))
    out = {"rank": np.arange(1, n + 1, dtype=np.int64)}
    out.update({k: v[order] for k, v in arrays.items()})
    return out


def write_ranked(ranked: dict[str, np.ndarray], out: str | Path, meta: dict[str, Any]) -> Path:
    """Parquet with the ranked rows; `meta` (methods, aggregation, models) in the schema metadata."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    types = {"rank": pa.int64(), "start_frame": pa.int64(), "n_agents": pa.int64(), "label": pa.bool_(),
             "recording": pa.string(), "scenario": pa.string(), "driver": pa.string(),
             "conflict_pair": pa.string()}
    fields, arrays = [], []
    for name, values in ranked.items():
        t = types.get(name, pa.float64())
        fields.append(pa.field(name, t))
        arrays.append(pa.array(values.tolist() if values.dtype.kind in "OU" else values, type=t))
    schema = pa.schema(fields, metadata={METADATA_KEY: json.dumps(meta, sort_keys=True).encode()})
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(pa.Table.from_arrays(arrays, schema=schema), out)
    return out


def read_ranked(path: str | Path) -> tuple[Any, dict[str, Any]]:
    """(pandas DataFrame, screen metadata) of a ranked Parquet; clear errors for foreign files."""
    import pyarrow.parquet as pq

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such file")
    try:
        table = pq.read_table(path)
    except Exception as exc:  # pyarrow raises several types for non-Parquet input
        raise ValueError(f"{path}: not a Parquet file ({exc})") from None
    missing = [c for c in ("score", "label", "scenario") if c not in table.column_names]
    if missing:
        raise ValueError(f"{path}: not a `riskscreen screen` table (missing columns {', '.join(missing)})")
    raw = (table.schema.metadata or {}).get(METADATA_KEY)
    meta = json.loads(raw) if raw else {}
    return table.to_pandas(), meta


def screen_metadata(model: OnnxScreener, no_attn: OnnxScreener | None, cfg: ScreenConfig,
                    paths: Sequence[str | Path], maps_missing: Sequence[str] = ()) -> dict[str, Any]:
    """What produced the table (stored in the Parquet schema metadata, read by the report);
    `maps_missing`: scenarios whose windows were cut without a map."""

    from model.checksum import sha256_file

    def ident(m: OnnxScreener) -> dict[str, str]:
        return {"path": str(m.path), "sha256": sha256_file(m.path)}

    methods = ["score"] + (["model_no_attn"] if no_attn is not None else []) + list(BASELINES)
    return {
        "methods": methods,
        "method_labels": {m: METHOD_LABELS[m] for m in methods},
        "aggregation": cfg.aggregation,
        "top_k_agents": cfg.top_k_agents,
        "conflicts": dataclasses.asdict(cfg.conflicts),
        "model": ident(model),
        "model_no_attn": ident(no_attn) if no_attn is not None else None,
        "inputs": [str(p) for p in paths],
        "maps_missing": sorted(maps_missing),
    }
