"""Screening: score every window from its history only, label it from its future, rank.

One row per window (`RANKED_COLUMNS`): the model's scenario score with its explanation, the
ground-truth conflict label (`training.conflicts`), the model's separate pieces of evidence (for
the ablations), and every baseline screener evaluated at the last history frame and aggregated per
window by the max over its agents:

| column | screener | from |
|---|---|---|
| `score` | the model's scenario score (`--aggregation`, default `fused`) | ONNX outputs + combiner |
| `conflict_probability` | the fused, calibrated P(conflict) (`model.fusion`) | ONNX outputs + combiner |
| `driver`, `counterpart`, `peak_t_s` | who drives the score, with whom, when (s) | `decode_outputs` |
| `model_risk` | max over agents and steps of the mode-weighted predicted risk | risk head |
| `conflict_head` | largest per-agent conflict-head probability | conflict head |
| `pred_conflict` | predicted-future P(conflict): the FLUID rule on the K modes | `model.future_ssm` |
| `pred_inv_ttc` | predicted-future mode-weighted max 1/TTC | `model.future_ssm` |
| `physics_risk` | integrated risk (DRF x dynamic cost) | `hist_labels["risk"]` |
| `inv_ttc` | 1 / TTC (2D box, constant velocity) | `hist_labels["ttc"]` |
| `inv_thw` | 1 / THW | `hist_labels["thw"]` |
| `drac` | DRAC | `hist_labels["drac"]` |
| `inv_pet` | 1 / predicted PET (constant velocity) | `hist_labels["pet"]` |
| `podar` | PODAR | `hist_labels["podar"]` |
| `model_no_attn`, `model_no_conflict` | the ablation models' fused scores | other ONNX files |

Missing measures (no leader, no other agent: TTC = inf, NaN) score 0; TTC = 0 scores +inf.

Scenario aggregation of the model (`ScreenConfig.aggregation`):
- `fused` (default): the model's combiner (`riskscreen.combiner` metadata), the same number as
  the service's `scenario_score` and `conflict_probability`;
- from the per-agent, per-step risk r[n, f] = sum_k p_k risk[n, k, f] over real agents:
  `max` (= `model_risk`), `mean`, `topk-mean` (mean of the `top_k_agents` largest peaks).

Streaming: windows are scored in parts of shards (in `workers` processes, one onnxruntime session
per model per process; within a shard, windows of similar shape are batched together,
`shape_order`, and large shards are cut at batch boundaries so that the workers finish together,
`plan_parts`) and each part's rows are appended to a temporary Parquet file as they come;
only the final sort by score reads the (columnar, compact) table back. `screen_stream` yields the
per-part row batches, so other sinks (a database, Ray) consume the same rows.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import os
from collections.abc import Callable, Collection, Iterable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from training.conflicts import ConflictConfig

AGGREGATIONS: tuple[str, ...] = ("fused", "max", "mean", "topk-mean")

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

EVIDENCE: dict[str, str] = {
    # column: key of the decode_outputs result
    "model_risk": "risk_peak",
    "conflict_head": "conflict_max",
    "pred_conflict": "pred_conflict",
    "pred_inv_ttc": "pred_inv_ttc",
}
"""The model's separate pieces of evidence, each a screening score of its own (ablation rows)."""

EXTRA_MODELS: dict[str, str] = {
    "model_no_attn": "--no-attn-model",
    "model_no_conflict": "--no-conflict-model",
}
"""Ablation models screened beside the main one (their fused scores), and the flag that adds each."""

METHOD_LABELS: dict[str, str] = {
    "score": "model (fused score)",
    "model_risk": "model: predicted risk only",
    "conflict_head": "model: conflict head only",
    "pred_conflict": "predicted-future SSMs: P(conflict)",
    "pred_inv_ttc": "predicted-future SSMs: 1/TTC",
    "model_no_attn": "model w/o attn (fused)",
    "model_no_conflict": "model w/o conflict head (fused)",
    "physics_risk": "physics risk",
    "inv_ttc": "1/TTC",
    "inv_thw": "1/THW",
    "drac": "DRAC",
    "inv_pet": "1/PET (predicted)",
    "podar": "PODAR",
}
"""Display names of the score columns, in report order."""

RANKED_COLUMNS: tuple[str, ...] = (
    "rank", "recording", "scenario", "start_frame", "n_agents", "score", "conflict_probability",
    "driver", "counterpart", "peak_t_s", "label", "min_ttc", "pet", "conflict_pair", *EVIDENCE, *BASELINES,
)
COLUMN_TYPES: dict[str, str] = {
    "rank": "int64", "start_frame": "int64", "n_agents": "int64", "label": "bool", "recording": "string",
    "scenario": "string", "driver": "string", "counterpart": "string", "conflict_pair": "string",
}
"""Arrow types of the ranked table's non-float columns (every other column is float64)."""
METADATA_KEY = b"riskscreen.screen"


@dataclasses.dataclass(frozen=True)
class ScreenConfig:
    """Everything `riskscreen screen` can tune."""

    aggregation: str = "fused"  # one of AGGREGATIONS
    top_k_agents: int = 3  # agents averaged by the topk-mean aggregation
    batch_size: int = 32  # most windows per onnxruntime call (`batch_bounds`)
    threads: int = 1  # onnxruntime intra-op threads (per worker process)
    workers: int = 1  # processes scoring shards in parallel
    conflicts: ConflictConfig = dataclasses.field(default_factory=ConflictConfig)

    def __post_init__(self) -> None:
        if self.aggregation not in AGGREGATIONS:
            raise ValueError(f"aggregation {self.aggregation!r}: expected one of {', '.join(AGGREGATIONS)}")
        for name in ("top_k_agents", "batch_size", "threads", "workers"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")


# --------------------------------------------------------------------------------------------
# scenario aggregation (the one place it is computed from raw outputs)
# --------------------------------------------------------------------------------------------


def aggregate_risk(risk: np.ndarray, real: np.ndarray, agent_ids: Sequence[str], method: str,
                   top_k: int = 3) -> tuple[float, str]:
    """(scenario score, driver id) from per-agent weighted risk (N, F) and the real-agent mask (N,);
    for the risk aggregations (`max`, `mean`, `topk-mean`; `fused` needs the combiner)."""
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
        raise ValueError(f"aggregation {method!r}: expected one of {', '.join(AGGREGATIONS[1:])}")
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

NAN_RESULT: dict[str, Any] = {"score": float("nan"), "conflict_probability": float("nan"), "driver": "",
                              "counterpart": "", "peak_t_s": float("nan"),
                              **{c: float("nan") for c in EVIDENCE}}
"""The model columns of a window the feature builder rejects (ranked last by the report)."""


class OnnxScreener:
    """One exported model: features (its own FeatureConfig from the metadata) -> onnxruntime ->
    `decode_outputs` (with the model's combiner) -> the model columns of the ranked table."""

    def __init__(self, path: str | Path, cfg: ScreenConfig) -> None:
        from model.onnx_io import OnnxModelError, open_model

        self.path = Path(path)
        if not self.path.is_file():
            raise FileNotFoundError(f"model {self.path} does not exist")
        try:
            model = open_model(self.path, threads=cfg.threads, inter_op_threads=1)
        except OnnxModelError as exc:
            raise ValueError(f"model {exc}") from None
        self.session = model.session
        self.metadata = model.metadata
        self.feature_cfg = model.feature_config
        self.combiner = model.combiner
        self.training_recordings = model.training_recordings
        self.input_names = [i.name for i in self.session.get_inputs()]
        self.output_names = [o.name for o in self.session.get_outputs()]
        self.cfg = cfg
        self.rejected = 0  # segments the feature builder refused (scored NaN)

    def outputs(self, segments: Sequence[Any]) -> tuple[list[Any], dict[str, np.ndarray]]:
        """(scene frames, raw outputs) of one batch of segments."""
        from model.features import build_features

        feats, frames = build_features(segments, self.feature_cfg)
        arrays = feats.as_dict()
        values = self.session.run(self.output_names, {n: arrays[n] for n in self.input_names})
        return frames, dict(zip(self.output_names, values, strict=True))

    def results(self, segments: Sequence[Any], top_k: int = 1) -> list[dict[str, Any]]:
        """`decode_outputs` results of one batch (raises ValueError for a rejected segment)."""
        from model.features import decode_outputs

        frames, out = self.outputs(segments)
        return decode_outputs(frames, out, top_k=top_k, cfg=self.feature_cfg, combiner=self.combiner)

    def score(self, segments: Sequence[Any]) -> list[dict[str, Any]]:
        """The model columns per segment; a segment the feature builder rejects gets NAN_RESULT and
        is counted in `rejected` (the others of its batch are scored one by one)."""
        try:
            return [self.columns(r) for r in self.results(segments)]
        except ValueError:
            if len(segments) == 1:
                self.rejected += 1
                return [dict(NAN_RESULT)]
            return [row for seg in segments for row in self.score([seg])]

    def columns(self, res: dict[str, Any]) -> dict[str, Any]:
        """The ranked table's model columns of one decoded result, with `score` per aggregation."""
        row = {"score": float(res["score"]), "conflict_probability": float(res["conflict_probability"]),
               "driver": res["driver"], "counterpart": res["counterpart"], "peak_t_s": float(res["peak_t_s"]),
               **{c: float(res[k]) for c, k in EVIDENCE.items()}}
        if self.cfg.aggregation != "fused":
            risk = np.stack([a["risk"] for a in res["agents"]]) if res["agents"] else np.zeros((0, 0))
            real = np.array([a["valid"] for a in res["agents"]], dtype=bool)
            ids = [a["id"] for a in res["agents"]]
            row["score"], row["driver"] = aggregate_risk(risk, real, ids, self.cfg.aggregation,
                                                         self.cfg.top_k_agents)
        return row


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
    from training.cache import (
        build_cache,
        check_shard_names,
        config_hash,
        file_fingerprint,
        read_shard_meta,
        shard_path,
    )

    files: list[Path] = []
    for p in paths:
        if not Path(p).exists():
            raise FileNotFoundError(f"{p}: no such file or folder")
        files.extend(f.resolve() for f in find_recording_files(p))
    files = sorted(set(files))
    if not files:
        raise FileNotFoundError(f"no recording files under {', '.join(str(p) for p in paths)}")
    check_shard_names(files, cache_dir)  # two files may not share one shard (same <scenario>/<stem>)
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


def shape_order(num_agents: Sequence[int], num_polylines: Sequence[int]) -> np.ndarray:
    """The order in which a shard's windows are batched: by agent count, then polyline count
    (stable). A batch pads to its largest window and the network's cost grows with the agent pairs,
    so neighbours in time (whose agent counts differ) cost more together than sorted ones (about
    20% of onnxruntime's time on real shards, bench/profile_screen.py). The local path
    (`screen_part`) and Ray (`ray_stages.PrepareWindowsTask`) both use it, so their batches agree."""
    return np.lexsort((np.asarray(num_polylines, dtype=np.int64), np.asarray(num_agents, dtype=np.int64)))


def in_batch_order(windows: Sequence[Any]) -> list[Any]:
    """`windows` in `shape_order` (how `screen_part` batches one shard's windows)."""
    order = shape_order([w.num_agents for w in windows], [len(w.segment.polylines) for w in windows])
    return [windows[i] for i in order]


def batch_bounds(num_agents: Sequence[int], batch_size: int) -> np.ndarray:
    """Where the batches of windows with these agent counts (in batching order) start, then the
    end: a batch holds at most `batch_size` windows, and ends early where the agent count changes
    once it holds half of that. So a batch seldom pads to a larger neighbour: on the bench's shards
    2.1% of the agent rows computed are padding instead of 6.9%, for 55 calls instead of 45, and
    onnxruntime takes 4-9% less time (three alternating runs). Cutting depends only on the windows
    from a batch's start, so a run of whole batches cuts into the same batches again."""
    counts = np.asarray(num_agents, dtype=np.int64)
    half = max(1, batch_size // 2)
    bounds, start = [0], 0
    for i in range(1, len(counts)):
        if i - start == batch_size or (i - start >= half and counts[i] != counts[i - 1]):
            bounds.append(i)
            start = i
    if len(counts):
        bounds.append(len(counts))
    return np.asarray(bounds, dtype=np.int64)


def shard_batches(arrays: Mapping[str, np.ndarray], batch_size: int, wanted: Collection[str] | None = None
                  ) -> tuple[np.ndarray, np.ndarray]:
    """(indices, bounds): the windows of a shard (its arrays, or the open npz file: only the
    recording, agent and polyline counts are read) whose recording is `wanted`
    (`training.cache.keeps_recording`), in batching order (`shape_order`), and their
    `batch_bounds`."""
    from training.cache import keeps_recording

    names = arrays["recording"].tolist()
    agents, polylines = arrays["num_agents"], arrays["poly_count"]
    kept = np.flatnonzero(np.array([keeps_recording(wanted, r) for r in names], dtype=bool))
    indices = kept[shape_order(agents[kept], polylines[kept])]
    return indices, batch_bounds(agents[indices], batch_size)


PARTS_PER_WORKER = 4
"""`plan_parts` cuts the run into about this many parts per worker, so that no worker idles while
another finishes a large shard (one part of a shard costs one more read of its arrays)."""


@dataclasses.dataclass(frozen=True)
class ShardPart:
    """Batches index, index + count, index + 2 count, ... of one shard (its windows in batching
    order cut by `batch_bounds`, `shard_batches`): one task of a screen worker. A part holds whole
    batches of the shard, so the batches, and so the scores, do not depend on the cut; taking every
    count-th batch gives each part a like share of small and large windows (batching order sorts
    them by agent count)."""

    shard: str
    index: int
    count: int
    windows: int  # planned from the window count (batches of batch_size), for the progress bar

    def positions(self, bounds: np.ndarray) -> np.ndarray:
        """Positions, among the shard's windows in batching order, of this part's windows (its
        batches of `bounds`, in order)."""
        picked = zip(bounds[:-1][self.index :: self.count], bounds[1:][self.index :: self.count], strict=True)
        return np.array([p for lo, hi in picked for p in range(lo, hi)], dtype=np.int64)


def plan_parts(shards: Sequence[tuple[Path, int]], workers: int, batch_size: int) -> list[ShardPart]:
    """The shards (path, window count) cut into parts of whole batches, largest first (longest
    processing time first: the small parts at the end fill the gaps), about PARTS_PER_WORKER per
    worker over the run. With one worker, one part per shard."""
    total = sum(n for _, n in shards)
    target = max(total, 1) if workers <= 1 else max(batch_size, total // (workers * PARTS_PER_WORKER))
    parts = []
    for shard, n in shards:
        batches = max(1, -(-n // batch_size))
        count = min(batches, max(1, round(n / target)))
        sizes = [min(batch_size, n - b * batch_size) for b in range(batches)]
        parts += [ShardPart(str(shard), i, count, sum(sizes[i::count])) for i in range(count)]
    return sorted(parts, key=lambda p: -p.windows)  # stable: shard order among equal parts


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
# screening: one shard -> its rows; many shards -> a stream of row batches
# --------------------------------------------------------------------------------------------


def empty_columns(extra: Iterable[str] = ()) -> dict[str, list]:
    return {c: [] for c in RANKED_COLUMNS if c != "rank"} | {c: [] for c in extra}


def screen_windows(windows: Iterable[Any], model: OnnxScreener, extra: dict[str, OnnxScreener] | None = None,
                   cfg: ScreenConfig | None = None, progress: Callable[[int], None] | None = None
                   ) -> dict[str, np.ndarray]:
    """Columns of the ranked table (unsorted, no `rank`) for `windows`, scored batch by batch.

    `extra` maps EXTRA_MODELS columns to their models (their fused scores); `progress(n)` is
    called after every batch with its window count.
    """
    cfg = cfg or model.cfg
    extra = extra or {}
    cols = empty_columns(extra)
    windows = list(windows)
    bounds = batch_bounds([w.num_agents for w in windows], cfg.batch_size)
    for batch in (windows[lo:hi] for lo, hi in itertools.pairwise(bounds)):
        segs = [w.segment for w in batch]
        scored = model.score(segs)
        others = {name: m.score(segs) for name, m in extra.items()}
        for k, w in enumerate(batch):
            conflict = w.conflict_result(cfg.conflicts)
            row = {
                "recording": w.recording, "scenario": w.scenario, "start_frame": int(w.start_frame),
                "n_agents": int(w.num_agents), "label": bool(conflict.label), "min_ttc": conflict.min_ttc,
                "pet": conflict.pet,
                "conflict_pair": "" if conflict.pair is None else "|".join(conflict.pair),
                **scored[k], **baseline_scores(w.hist_labels),
                **{name: o[k]["score"] for name, o in others.items()},
            }
            for c, values in cols.items():
                values.append(row[c])
        if progress is not None:
            progress(len(batch))
    return {c: np.asarray(v) for c, v in cols.items()}


@dataclasses.dataclass(frozen=True)
class ScreenJob:
    """What a worker process needs to score shards (picklable)."""

    model: str
    extra: dict[str, str]
    cfg: ScreenConfig
    keep: frozenset[str] | None  # recording names / files to keep (None = all)


_WORKER: dict[str, Any] = {}


def _init_worker(job: ScreenJob) -> None:
    """One onnxruntime session per model per worker process, created once."""
    _WORKER["job"] = job
    _WORKER["model"] = OnnxScreener(job.model, job.cfg)
    _WORKER["extra"] = {name: OnnxScreener(path, job.cfg) for name, path in job.extra.items()}


def screen_part(part: ShardPart) -> tuple[dict[str, np.ndarray], int]:
    """Rows of one shard part in a worker (after `_init_worker`), and how many windows it rejected."""
    from training.cache import arrays_to_windows, read_shard_arrays

    job: ScreenJob = _WORKER["job"]
    model = _WORKER["model"]
    before = model.rejected
    arrays = read_shard_arrays(part.shard)  # once: the batch plan and the windows come from it
    indices, bounds = shard_batches(arrays, job.cfg.batch_size, job.keep)
    windows = arrays_to_windows(arrays, indices[part.positions(bounds)], validate=model.feature_cfg)
    cols = screen_windows(windows, model, _WORKER["extra"], job.cfg)
    return cols, model.rejected - before


def screen_stream(shards: Sequence[tuple[Path, int]], job: ScreenJob, progress: bool = True
                  ) -> Iterator[tuple[dict[str, np.ndarray], int]]:
    """(rows, rejected) of every shard part (`plan_parts`) as it is finished, in `job.cfg.workers`
    processes.

    Row order follows completion (the ranked table is sorted afterwards); each worker holds its
    own sessions, so the models are loaded `workers` times, not once per part.
    """
    from concurrent.futures import ProcessPoolExecutor, as_completed

    from risk_labels.progress import progress as progress_bar

    parts = plan_parts(shards, job.cfg.workers, job.cfg.batch_size)
    total = sum(n for _, n in shards)
    with progress_bar(total=total, desc="screen", unit="window", disable=not progress) as bar:
        if job.cfg.workers <= 1 or len(parts) <= 1:
            _init_worker(job)
            for part in parts:
                cols, rejected = screen_part(part)
                bar.update(part.windows)
                yield cols, rejected
            return
        pool = ProcessPoolExecutor(max_workers=job.cfg.workers, initializer=_init_worker, initargs=(job,))
        with pool:
            futures = {pool.submit(screen_part, part): part for part in parts}
            for fut in as_completed(futures):
                cols, rejected = fut.result()
                bar.update(futures[fut].windows)
                yield cols, rejected


# --------------------------------------------------------------------------------------------
# the ranked table: rows appended as they come, sorted once at the end
# --------------------------------------------------------------------------------------------


def _schema(columns: Sequence[str], metadata: dict[str, Any] | None = None):
    import pyarrow as pa

    kinds = {"int64": pa.int64(), "bool": pa.bool_(), "string": pa.string()}
    fields = [pa.field(c, kinds.get(COLUMN_TYPES.get(c, ""), pa.float64())) for c in columns]
    meta = None if metadata is None else {METADATA_KEY: json.dumps(metadata, sort_keys=True).encode()}
    return pa.schema(fields, metadata=meta)


class RankedWriter:
    """Appends row batches to `<out>.partial.parquet`; `finish` sorts them into `out` (atomic)."""

    def __init__(self, out: str | Path, columns: Sequence[str]) -> None:
        import pyarrow.parquet as pq

        self.out = Path(out)
        self.out.parent.mkdir(parents=True, exist_ok=True)
        self.columns = [c for c in columns if c != "rank"]
        self.partial = self.out.with_name(f".{self.out.name}.{os.getpid()}.partial.parquet")
        self.schema = _schema(self.columns)
        self._writer = pq.ParquetWriter(self.partial, self.schema)
        self.rows = 0

    def add(self, cols: dict[str, np.ndarray]) -> None:
        import pyarrow as pa

        n = len(cols["score"])
        if n == 0:
            return
        arrays = [arrow_column(cols[c], self.schema.field(c).type) for c in self.columns]
        self._writer.write_table(pa.Table.from_arrays(arrays, schema=self.schema))
        self.rows += n

    def finish(self, meta: dict[str, Any]) -> Path:
        """Sort by score (descending; ties: recording, start frame), add `rank`, write `out`."""
        import pyarrow as pa
        import pyarrow.parquet as pq

        self._writer.close()
        table = pq.ParquetFile(self.partial).read()  # not pq.read_table: its datasets import pandas
        order = rank_order(numpy_column(table, "score"), numpy_column(table, "recording"),
                           numpy_column(table, "start_frame"))
        table = table.take(arrow_column(order, pa.int64()))
        table = table.add_column(0, pa.field("rank", pa.int64()), arrow_column(np.arange(1, len(order) + 1),
                                                                                pa.int64()))
        table = table.replace_schema_metadata({METADATA_KEY: json.dumps(meta, sort_keys=True).encode()})
        tmp = self.out.with_name(f".{self.out.name}.{os.getpid()}.tmp")
        pq.write_table(table, tmp)
        os.replace(tmp, self.out)
        self.partial.unlink(missing_ok=True)
        return self.out

    def abort(self) -> None:
        self._writer.close()
        self.partial.unlink(missing_ok=True)


def arrow_column(values: Any, kind: Any) -> Any:
    """A pyarrow array (no nulls) of one int64, float64, bool or string column, built from its
    buffers: `pa.array` imports pandas on its first call (a quarter of a second of CPU per screen
    process, while the workers need both cores)."""
    import pyarrow as pa

    v = np.asarray(values)
    if pa.types.is_string(kind):
        data = [str(x).encode() for x in v.tolist()]
        offsets = np.zeros(len(data) + 1, dtype=np.int32)
        np.cumsum([len(b) for b in data], out=offsets[1:])
        buffers = [None, pa.py_buffer(offsets), pa.py_buffer(b"".join(data))]
    elif pa.types.is_boolean(kind):
        buffers = [None, pa.py_buffer(np.packbits(v.astype(bool), bitorder="little"))]
    else:
        buffers = [None, pa.py_buffer(np.ascontiguousarray(v, dtype=kind.to_pandas_dtype()))]
    return pa.Array.from_buffers(kind, len(v), buffers)


def numpy_column(table: Any, name: str) -> np.ndarray:
    """One column of an Arrow table as numpy (no nulls), read from its buffers or as Python strings:
    pyarrow's `to_numpy` imports pandas (see `arrow_column`)."""
    import pyarrow as pa

    col = table.column(name).combine_chunks()
    if pa.types.is_string(col.type) or pa.types.is_boolean(col.type):
        return np.asarray(col.to_pylist())
    dtype = np.dtype(col.type.to_pandas_dtype())
    return np.frombuffer(col.buffers()[1], dtype=dtype, count=len(col), offset=col.offset * dtype.itemsize)


def rank_order(score: np.ndarray, recording: np.ndarray, start_frame: np.ndarray) -> np.ndarray:
    """Indices by score descending (NaN last), ties by recording then start frame."""
    score = np.asarray(score, dtype=np.float64)
    return np.lexsort((np.asarray(start_frame), np.asarray(recording).astype(str), -score))


def rank_columns(cols: dict[str, Sequence]) -> dict[str, np.ndarray]:
    """Sort by score (descending; ties by recording, start frame) and add `rank` (1 = riskiest)."""
    arrays = {k: np.asarray(v) for k, v in cols.items()}
    n = len(arrays["score"])
    if n == 0:
        return {"rank": np.zeros(0, np.int64), **arrays}
    order = rank_order(arrays["score"], arrays["recording"], arrays["start_frame"])
    out = {"rank": np.arange(1, n + 1, dtype=np.int64)}
    out.update({k: v[order] for k, v in arrays.items()})
    return out


def write_ranked(ranked: dict[str, np.ndarray], out: str | Path, meta: dict[str, Any]) -> Path:
    """Parquet with already-ranked rows; `meta` (methods, aggregation, models) in the schema metadata."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    schema = _schema(list(ranked), meta)
    arrays = [arrow_column(ranked[c], schema.field(c).type) for c in ranked]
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


def screen_metadata(model: OnnxScreener, extra: dict[str, OnnxScreener], cfg: ScreenConfig,
                    paths: Sequence[str | Path], overlap: Sequence[str] = (),
                    maps_missing: Sequence[str] = ()) -> dict[str, Any]:
    """What produced the table (stored in the Parquet schema metadata, read by the report);
    `overlap`: screened files that were training recordings; `maps_missing`: scenarios whose
    windows were cut without a map."""

    from model.checksum import sha256_file

    def ident(m: OnnxScreener) -> dict[str, Any]:
        return {"path": str(m.path), "sha256": sha256_file(m.path),
                "combiner_calibrated": m.combiner.calibrated}

    methods = ["score", *EVIDENCE, *[c for c in EXTRA_MODELS if c in extra], *BASELINES]
    return {
        "methods": methods,
        "method_labels": {m: METHOD_LABELS[m] for m in methods},
        "aggregation": cfg.aggregation,
        "top_k_agents": cfg.top_k_agents,
        "conflicts": dataclasses.asdict(cfg.conflicts),
        "model": ident(model),
        **{name: ident(m) for name, m in extra.items()},
        "inputs": [str(p) for p in paths],
        "screened_training_recordings": list(overlap),
        "maps_missing": sorted(maps_missing),
    }
