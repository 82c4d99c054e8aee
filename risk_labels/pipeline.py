"""Label recordings with every per-frame risk metric, batched over frames, parallel over files.

A metric is a kernel `(AgentStates, RiskLabelConfig) -> (N,)`; the registry maps metric names to
kernels so tests can inject their own. Many frames of one recording are flattened into one
`AgentStates` (group = frame) and handed to the kernel at once, which keeps numpy busy instead of
Python. Output order is fixed (files sorted, rows by recording, track_id, frame_id), so the
labels are identical whatever the number of worker processes.
"""

from __future__ import annotations

import importlib
import os
import tempfile
from collections.abc import Callable, Iterable, Iterator, Sequence
from concurrent.futures import Future, ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from risk_labels.config import RiskLabelConfig, config_hash, config_to_dict
from risk_labels.recordings import _load_file, find_recording_files, recording_name, states_at_frames
from risk_labels.types import AgentStates, Recording

Kernel = Callable[[AgentStates, RiskLabelConfig], np.ndarray]


@dataclass(frozen=True)
class Metric:
    """One label column: how to compute it and what it means."""

    name: str
    kernel: Kernel
    unit: str
    needs_curvature: bool = False  # the kernel reads AgentStates.curvature
    description: str = ""
    module: str | None = None  # the risk_labels module the kernel lives in (checked before a run)


def _lazy(module: str, function: str, section: str | None) -> Kernel:
    """A kernel that imports `risk_labels.<module>` on first use (keeps start-up and tests light)."""

    def kernel(states: AgentStates, cfg: RiskLabelConfig) -> np.ndarray:
        fn = getattr(importlib.import_module(f"risk_labels.{module}"), function)
        return fn(states, cfg if section is None else getattr(cfg, section))

    kernel.__qualname__ = kernel.__name__ = f"{module}.{function}"
    return kernel


# Kernels are module-level picklable objects only when referenced by name; `_lazy` closures are
# rebuilt in every worker from this table, so it holds names, not functions.
_DEFAULT_SPECS: dict[str, tuple[str, str, str | None, str, bool, str]] = {
    # risk: sum of DRF (1) x cost (1) x dA, an area; PODAR: 0.1 x the attenuated collision energy
    # 0.5 (m_e s_e + m_o s_o) v'^2 in kJ (tonnes, m/s), so 1 stands for 10 kJ
    "risk": ("integrated", "integrated_risk", None, "m^2", True, "integrated DRF x dynamic cost risk"),
    "podar": ("podar", "podar", "podar", "10 kJ", False, "PODAR, max over objects"),
    "ttc": ("ssm", "ttc", "ssm", "s", False, "2D box time to collision, min over others (inf: none)"),
    "thw": ("ssm", "thw", "ssm", "s", False, "time headway to the nearest leader (inf: none)"),
    "drac": ("ssm", "drac", "ssm", "m/s^2", False, "2D deceleration rate to avoid a crash, max over others"),
    "pet": ("ssm", "pet_predicted", "ssm", "s", False, "predicted post-encroachment time, min (inf: none)"),
}

METRIC_NAMES: tuple[str, ...] = tuple(_DEFAULT_SPECS)
"""All label columns, in their canonical (output) order."""

METRIC_UNITS: dict[str, str] = {name: spec[3] for name, spec in _DEFAULT_SPECS.items()}
"""Unit of each label column (plots and the label table's metadata use these)."""

METADATA_KEY = b"riskscreen.labels"
"""Parquet schema metadata key of a label table (JSON, see `label_metadata`)."""


def default_registry() -> dict[str, Metric]:
    """The production metrics, backed by the risk_labels kernels."""
    return {
        name: Metric(name, _lazy(mod, fn, section), unit, curv, desc, f"risk_labels.{mod}")
        for name, (mod, fn, section, unit, curv, desc) in _DEFAULT_SPECS.items()
    }


def parse_metrics(text: str | Sequence[str], registry: dict[str, Metric] | None = None) -> tuple[str, ...]:
    """Metric names from `"risk,ttc"` or a list, validated and put in canonical order."""
    reg = registry or default_registry()
    names = [t.strip() for t in (text.split(",") if isinstance(text, str) else text) if t.strip()]
    if not names:
        raise ValueError(f"no metric given; choose from {', '.join(reg)}")
    unknown = [n for n in names if n not in reg]
    if unknown:
        raise ValueError(f"unknown metric {unknown[0]!r}; choose from {', '.join(reg)}")
    return tuple(n for n in reg if n in names)


def require_kernels(names: Sequence[str], registry: dict[str, Metric] | None = None) -> None:
    """Import every kernel module the metrics need, so a missing one fails before any work."""
    reg = registry or default_registry()
    modules = {reg[n].module for n in names if reg[n].module}
    if any(reg[n].needs_curvature for n in names) and registry is None:
        modules.add("risk_labels.drf")
    for module in sorted(modules):
        try:
            importlib.import_module(module)
        except ImportError as exc:
            users = [n for n in names if reg[n].module == module]
            raise ImportError(
                f"metric {', '.join(users) or 'risk'} needs {module}, which cannot be imported ({exc})"
            ) from None


def _curvature(rec: Recording, cfg: RiskLabelConfig) -> np.ndarray:
    drf = importlib.import_module("risk_labels.drf")
    return np.asarray(drf.curvature_from_track(rec.x, rec.y, rec.psi, rec.valid, cfg.drf), dtype=np.float64)


def frame_batches(
    rec: Recording, frames: np.ndarray, frames_per_batch: int, max_agents_per_batch: int
) -> Iterator[np.ndarray]:
    """Consecutive frame indices grouped so a batch has at most `frames_per_batch` frames and
    (unless one frame alone exceeds it) at most `max_agents_per_batch` agent-frames."""
    counts = rec.valid[:, frames].sum(axis=0)
    start = 0
    total = 0
    for k in range(frames.size):
        c = int(counts[k])
        if k > start and (k - start >= frames_per_batch or total + c > max_agents_per_batch):
            yield frames[start:k]
            start, total = k, 0
        total += c
    if start < frames.size:
        yield frames[start:]


def label_recording(
    rec: Recording,
    cfg: RiskLabelConfig | None = None,
    metrics: Sequence[str] = METRIC_NAMES,
    frames_per_batch: int = 16,
    *,
    max_agents_per_batch: int = 1024,
    frames: np.ndarray | None = None,
    registry: dict[str, Metric] | None = None,
) -> dict[str, np.ndarray]:
    """Every requested metric for every valid (agent, frame): `{name: (A, T) float64}`, NaN where
    `rec.valid` is False (or outside `frames`, the optional subset of frame indices to label).

    Deterministic: the batches depend only on the recording and the batch limits, and every
    kernel aggregates within a frame, so batching never changes a value.
    """
    cfg = cfg or RiskLabelConfig()
    reg = registry or default_registry()
    names = parse_metrics(list(metrics), reg)
    chosen = [reg[n] for n in names]
    frames = np.arange(rec.num_frames) if frames is None else np.asarray(frames, dtype=np.int64)
    curvature = _curvature(rec, cfg) if any(m.needs_curvature for m in chosen) else None
    out = {n: np.full(rec.valid.shape, np.nan, dtype=np.float64) for n in names}
    for batch in frame_batches(rec, frames, frames_per_batch, max_agents_per_batch):
        states, a, t = states_at_frames(rec, batch, curvature)
        if states.n == 0:
            continue
        for m in chosen:
            values = np.asarray(m.kernel(states, cfg), dtype=np.float64)
            if values.shape != (states.n,):
                raise RuntimeError(f"metric {m.name!r} returned shape {values.shape}, expected ({states.n},)")
            out[m.name][a, t] = values
    return out


def label_to_table(rec: Recording, labels: dict[str, np.ndarray]):
    """The labels of one recording as a pyarrow Table, one row per valid (track_id, frame_id),
    ordered by track_id then frame_id; columns `recording, track_id, frame_id, <metrics...>`."""
    import pyarrow as pa

    a, t = np.nonzero(rec.valid)  # row-major: track order (sorted ids), then frame order
    columns = {
        "recording": pa.array([rec.name] * a.size, type=pa.string()),
        "track_id": pa.array(rec.track_ids[a], type=pa.int64()),
        "frame_id": pa.array(rec.frame_ids[t], type=pa.int64()),
    }
    for name in [n for n in METRIC_NAMES if n in labels] + [n for n in labels if n not in METRIC_NAMES]:
        columns[name] = pa.array(labels[name][a, t], type=pa.float64())
    return pa.table(columns)


def label_metadata(cfg: RiskLabelConfig, metrics: Sequence[str],
                   registry: dict[str, Metric] | None = None) -> dict:
    """What produced a label table: riskscreen version, the RiskLabelConfig (and its hash, the one
    build-cache shards record as `risk_config_hash`), the metrics with their units."""
    from riskscreen import __version__

    reg = registry or default_registry()
    return {
        "version": __version__,
        "risk_config_hash": config_hash(cfg),
        "risk_config": config_to_dict(cfg),
        "metrics": list(metrics),
        "units": {m: reg[m].unit for m in metrics if m in reg},
    }


def read_label_metadata(path: str | Path) -> dict:
    """The `label_metadata` stored in a label Parquet ({} for a table written without it)."""
    import json

    import pyarrow.parquet as pq

    raw = (pq.read_schema(path).metadata or {}).get(METADATA_KEY)
    return json.loads(raw) if raw else {}


def table_schema(metrics: Sequence[str], metadata: dict | None = None):
    import json

    import pyarrow as pa

    fields = [
        pa.field("recording", pa.string()),
        pa.field("track_id", pa.int64()),
        pa.field("frame_id", pa.int64()),
    ]
    meta = None if metadata is None else {METADATA_KEY: json.dumps(metadata, sort_keys=True).encode()}
    return pa.schema(fields + [pa.field(m, pa.float64()) for m in metrics], metadata=meta)


# ---------------------------------------------------------------------------------------------
# Many files: one task per file, results written in input order as they arrive.
# ---------------------------------------------------------------------------------------------


@dataclass
class FileResult:
    """What labelling one file produced (tables are pyarrow Tables, one per recording/case)."""

    path: str
    tables: list
    agent_frames: int
    skipped_rows: int
    recordings: int


def label_file(
    path: str | Path,
    cfg: RiskLabelConfig,
    metrics: Sequence[str],
    skip_bad_rows: bool = False,
    registry: dict[str, Metric] | None = None,
    frames_per_batch: int = 16,
) -> FileResult:
    """Load one file (continuous recording or case file) and label every recording in it."""
    recs = _load_file(Path(path), skip_bad_rows=skip_bad_rows)
    tables = []
    n = 0
    for rec in recs:
        labels = label_recording(rec, cfg, metrics, frames_per_batch, registry=registry)
        tables.append(label_to_table(rec, labels))
        n += int(rec.valid.sum())
    return FileResult(str(path), tables, n, sum(r.skipped_rows for r in recs), len(recs))


def collect_files(paths: Iterable[str | Path]) -> list[Path]:
    """Recording files under the given files/folders: deduplicated, sorted by recording name.

    Raises FileNotFoundError for a missing path or a folder without csv files, and ValueError
    when two different files would produce the same recording name.
    """
    files: dict[Path, None] = {}
    for p in paths:
        found = find_recording_files(p)
        if not found:
            raise FileNotFoundError(f"{p}: no .csv or .csv.gz recordings in this folder")
        for f in found:
            files[f.resolve()] = None
    by_name: dict[str, Path] = {}
    for f in files:
        name = recording_name(f)[0]
        if name in by_name:
            raise ValueError(f"{by_name[name]} and {f} would both be labelled as recording {name!r}")
        by_name[name] = f
    return [by_name[n] for n in sorted(by_name)]


def _ordered_results(
    files: Sequence[Path], workers: int, task: Callable[[Path], FileResult]
) -> Iterator[FileResult]:
    """Results in input order; at most 2 * workers files in flight (bounded memory)."""
    if workers <= 1:
        for f in files:
            yield task(f)
        return
    with ProcessPoolExecutor(max_workers=workers) as pool:
        pending: list[Future] = []
        it = iter(files)
        for f in it:
            pending.append(pool.submit(task, f))
            if len(pending) >= 2 * workers:
                break
        while pending:
            result = pending.pop(0).result()
            nxt = next(it, None)
            if nxt is not None:
                pending.append(pool.submit(task, nxt))
            yield result


class _FileTask:
    """Picklable per-file job for the process pool."""

    def __init__(self, cfg, metrics, skip_bad_rows, registry, frames_per_batch):
        self.args = (cfg, tuple(metrics), skip_bad_rows, registry, frames_per_batch)

    def __call__(self, path: Path) -> FileResult:
        cfg, metrics, skip, registry, fpb = self.args
        return label_file(path, cfg, metrics, skip, registry, fpb)


@dataclass
class LabelSummary:
    files: int
    recordings: int
    rows: int
    skipped_rows: int
    out: Path


def label_files(
    files: Sequence[Path],
    out: str | Path,
    cfg: RiskLabelConfig | None = None,
    metrics: Sequence[str] = METRIC_NAMES,
    *,
    workers: int = 1,
    csv: bool = False,
    skip_bad_rows: bool = False,
    registry: dict[str, Metric] | None = None,
    frames_per_batch: int = 16,
    progress: Callable[[FileResult], None] | None = None,
) -> LabelSummary:
    """Label `files` into one Parquet (or CSV) file, written incrementally and atomically.

    The output appears only when every file succeeded (written to a temp file, then renamed).
    `registry=None` uses the production kernels (resolved inside each worker). A Parquet output
    carries `label_metadata` in its schema metadata (CSV has no place for it).
    """
    import pyarrow.csv as pacsv
    import pyarrow.parquet as pq

    cfg = cfg or RiskLabelConfig()
    names = parse_metrics(list(metrics), registry)
    schema = table_schema(names, None if csv else label_metadata(cfg, names, registry))
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(prefix=out.name + ".", suffix=".part", dir=out.parent)
    os.close(fd)
    tmp = Path(tmp_name)
    writer = (
        pacsv.CSVWriter(str(tmp), schema) if csv else pq.ParquetWriter(str(tmp), schema, compression="zstd")
    )
    summary = LabelSummary(0, 0, 0, 0, out)
    try:
        task = _FileTask(cfg, names, skip_bad_rows, registry, frames_per_batch)
        for result in _ordered_results(files, workers, task):
            for table in result.tables:
                if table.num_rows:
                    writer.write_table(table.select(schema.names).cast(schema))
            summary.files += 1
            summary.recordings += result.recordings
            summary.rows += result.agent_frames
            summary.skipped_rows += result.skipped_rows
            if progress is not None:
                progress(result)
        writer.close()
        umask = os.umask(0)
        os.umask(umask)
        tmp.chmod(0o666 & ~umask)  # mkstemp makes it private; the result is an ordinary file
        tmp.replace(out)
    except BaseException:
        writer.close()
        tmp.unlink(missing_ok=True)
        raise
    return summary
