"""`build-cache` and `screen` on Ray (`--engine ray`), on top of `risk_labels.ray_engine`.

- build-cache: one Ray task per recording file running `training.cache.build_shard` (the shards
  land in the cache folder as they do locally; `_manifest.json` beside them).
- screen, in two steps:
  1. one Ray task per recording file: `training.screen.window_shards` for that file (reuse its
     shard or build it) and the indices of its windows kept by the split;
  2. Ray Data over those windows: `map_batches` with an actor pool, one onnxruntime session per
     model (main and ablations) per actor; each batch goes through `training.screen.screen_windows`,
     so the rows are computed by the screen module itself. The driver gathers the rows of each
     recording file and writes its partition (`scenario=<scenario>/<stem>.parquet`, the ranked
     table's columns without `rank`) as soon as the file is complete, then returns all rows for
     the one ranked table that `riskscreen screen` writes, exactly as the local path does.

Batches are the local path's batches: each file's windows cut every `batch_size` windows, never
across files (onnxruntime's results for a window move in the 8th digit with the padding of the
batch it is in, so the same batches are what makes the values identical, and a re-run that
skips finished files gives the same values as a full run).
Each row carries its batch number; blocks hold whole batches and the actor checks that every
batch it scores is complete. A re-run skips the files of the manifest and batches the remaining
ones afresh.

Fault tolerance is Ray's: a dead task is retried (`max_retries`), a dead actor is restarted and
its batch rerun by Ray Data; rows are keyed by (file, window index) and a duplicate is an error.
"""

from __future__ import annotations

import collections
import dataclasses
import itertools
import math
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from risk_labels.ray_engine import (
    FileStatus,
    Manifest,
    RunSummary,
    check_out_dir,
    connect,
    error_text,
    file_key,
    partition_path,
    quiet_ray_data,
    require_ray,
    run_file_tasks,
)

# ---------------------------------------------------------------------------------------------
# build-cache
# ---------------------------------------------------------------------------------------------


class BuildShardTask:
    """`build_shard` of one recording file (picklable; runs in a Ray worker)."""

    def __init__(self, cache_dir: Path, risk_cfg, feature_cfg, labels_parquet=None, maps_dir=None,
                 force: bool = False) -> None:
        resolve = lambda p: None if p is None else Path(p).resolve()  # noqa: E731
        self.args = (Path(cache_dir).resolve(), risk_cfg, feature_cfg, resolve(labels_parquet),
                     resolve(maps_dir), force)

    def __call__(self, path: Path) -> dict[str, Any]:
        from training.cache import build_shard

        r = build_shard(path, *self.args)
        return {"rows": r.windows, "output": Path(r.shard).name, "recordings": r.recordings,
                "rebuilt": r.rebuilt}


def build_cache_with_ray(
    paths: Sequence[str | Path],
    cache_dir: str | Path,
    risk_cfg=None,
    feature_cfg=None,
    *,
    labels_parquet: str | Path | None = None,
    maps_dir: str | Path | None = None,
    force: bool = False,
    address: str | None = None,
    num_cpus: int | None = None,
    max_retries: int = 3,
    progress: bool = True,
) -> RunSummary:
    """`riskscreen build-cache --engine ray`: the shards `build_cache` writes, one Ray task per file;
    `_manifest.json` in the cache folder. `force` rebuilds every shard (manifest ignored)."""
    from model.features import FeatureConfig
    from risk_labels.config import RiskLabelConfig
    from risk_labels.pipeline import collect_files
    from training.cache import check_shard_names, config_hash, file_fingerprint

    t0 = time.perf_counter()
    risk_cfg = risk_cfg or RiskLabelConfig()
    feature_cfg = feature_cfg or FeatureConfig()
    files = collect_files(paths)
    check_shard_names(files, cache_dir)
    cache_dir = Path(cache_dir)
    config = {"feature_config_hash": config_hash(feature_cfg), "risk_config_hash": config_hash(risk_cfg),
              "labels": file_fingerprint(labels_parquet),
              "maps_dir": None if maps_dir is None else str(Path(maps_dir).resolve())}
    manifest = Manifest(cache_dir, "build-cache", config)
    task = BuildShardTask(cache_dir, risk_cfg, feature_cfg, labels_parquet, maps_dir, force)
    statuses = run_file_tasks(files, task, manifest=manifest, max_retries=max_retries, desc="build-cache",
                              progress=progress, reuse=not force, address=address, num_cpus=num_cpus)
    return RunSummary("build-cache", cache_dir, statuses, time.perf_counter() - t0, unit="windows")


# ---------------------------------------------------------------------------------------------
# screen
# ---------------------------------------------------------------------------------------------


class PrepareWindowsTask:
    """Step 1 for one recording file: its shard (reused or built), the kept window indices in
    batching order and their batch bounds (`training.screen.shard_batches`)."""

    def __init__(self, cache_dir: Path, feature_cfg, maps_dir=None, labels_table=None,
                 keep_names: set[str] | None = None, batch_size: int = 32) -> None:
        resolve = lambda p: None if p is None else Path(p).resolve()  # noqa: E731
        self.args = (Path(cache_dir).resolve(), feature_cfg, resolve(maps_dir), resolve(labels_table))
        self.keep_names = None if keep_names is None else set(keep_names)
        self.batch_size = batch_size

    def __call__(self, path: Path) -> dict[str, Any]:
        from training.screen import shard_batches, window_shards

        cache_dir, feature_cfg, maps_dir, labels = self.args
        [(shard, n)] = window_shards([path], cache_dir, feature_cfg, maps_dir=maps_dir, labels_table=labels,
                                     workers=1, progress=False)
        with np.load(shard, allow_pickle=False) as z:  # reads only the arrays shard_batches asks for
            indices, bounds = shard_batches(z, self.batch_size, self.keep_names)
        return {"rows": len(indices), "output": str(shard), "indices": indices.tolist(),
                "bounds": bounds.tolist()}  # screen_part's batches


class ScreenActor:
    """One actor of the Ray Data pool: the onnxruntime session(s), and `screen_windows` per batch.

    Input rows: `file` (int), `shard` (str), `index` (window in the shard), `batch`, `batch_len`;
    output: the columns of `screen_windows` plus `file` and `index`.
    """

    def __init__(self, model_path: str, extra_paths: dict[str, str], cfg) -> None:
        from training.screen import OnnxScreener

        self.cfg = cfg
        self.model = OnnxScreener(model_path, cfg)
        self.extra = {name: OnnxScreener(p, cfg) for name, p in extra_paths.items()}
        self._shards: collections.OrderedDict[str, list] = collections.OrderedDict()

    def _window(self, shard: str, index: int):
        from training.cache import load_shard

        if shard not in self._shards:
            self._shards[shard] = load_shard(shard, validate=self.model.feature_cfg)
            while len(self._shards) > 2:  # a batch spans at most a few files; keep memory flat
                self._shards.popitem(last=False)
        self._shards.move_to_end(shard)
        return self._shards[shard][index]

    def score_batch(self, rows: dict[str, list]) -> dict[str, list]:
        from training.screen import screen_windows

        windows = [self._window(s, i) for s, i in zip(rows["shard"], rows["index"], strict=True)]
        cols = {k: v.tolist() for k, v in screen_windows(windows, self.model, self.extra, self.cfg).items()}
        cols["file"] = list(rows["file"])
        cols["index"] = list(rows["index"])
        return cols

    def __call__(self, batch):
        import pyarrow as pa

        rows = batch.to_pydict()
        groups: dict[int, list[int]] = {}
        for k, b in enumerate(rows["batch"]):
            groups.setdefault(b, []).append(k)
        tables = []
        for b, ks in groups.items():
            if len(ks) != rows["batch_len"][ks[0]]:
                raise RuntimeError(f"screening batch {b} arrived split ({len(ks)} of "
                                   f"{rows['batch_len'][ks[0]]} windows); results would differ from "
                                   "the local path")
            part = {name: [rows[name][k] for k in ks] for name in ("file", "shard", "index")}
            tables.append(pa.table(self.score_batch(part)))
        return pa.concat_tables(tables)


def _plan_blocks(prepared: list[tuple[int, str, list[int], list[int]]], batch_size: int, actors: int):
    """Arrow blocks of window rows in file order, cut into the local path's batches (per file, at
    the bounds `training.screen.shard_batches` gave); a block holds whole batches, about one file's
    worth (at least 4 blocks per actor when there are enough)."""
    import pyarrow as pa

    rows = [(f, s, i) for f, s, idx, _ in prepared for i in idx]
    if not rows:
        return []
    batch, batch_len, starts = [], [], []  # starts: the row where each batch begins
    for _, _, _, bounds in prepared:  # batches never cross files
        for lo, hi in itertools.pairwise(bounds):
            starts.append(len(batch))
            batch += [len(starts) - 1] * (hi - lo)
            batch_len += [hi - lo] * (hi - lo)
    n_batches = len(starts)
    per_file = len(rows) / max(1, len(prepared))
    per_block = max(1, min(round(per_file / batch_size), math.ceil(n_batches / (4 * max(1, actors)))))
    cuts = [*starts[::per_block], len(rows)]  # blocks end on batch boundaries: no batch is split
    return [pa.table({"file": [r[0] for r in rows[a:b]], "shard": [r[1] for r in rows[a:b]],
                      "index": [r[2] for r in rows[a:b]], "batch": batch[a:b], "batch_len": batch_len[a:b]})
            for a, b in itertools.pairwise(cuts)]


def _table_columns(table) -> dict[str, np.ndarray]:
    """Parquet columns back to the numpy arrays `screen_windows`' lists would give (str as '<U')."""
    import pyarrow as pa

    out = {}
    for name in table.column_names:
        col = table.column(name)
        arr = col.to_numpy(zero_copy_only=False)
        out[name] = arr.astype(str) if pa.types.is_string(col.type) else arr
    return out


def _write_partition(cols: dict[str, Any], path: Path, meta: dict[str, Any]) -> None:
    import os

    from training.screen import write_ranked

    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        write_ranked({k: (np.asarray(v) if len(v) else np.asarray(v, dtype=object)) for k, v in cols.items()},
                     tmp, meta)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


@dataclasses.dataclass
class _Pending:
    status: FileStatus
    expected: int
    parts: list = dataclasses.field(default_factory=list)
    seen: set[int] = dataclasses.field(default_factory=set)  # window indices received


def screen_with_ray(
    files: Sequence[Path],
    cache_dir: str | Path,
    model,
    extra=None,
    cfg=None,
    parts_dir: str | Path = "out/ranked_parts",
    *,
    maps_dir: str | Path | None = None,
    labels_table: str | Path | None = None,
    keep_names: set[str] | None = None,
    address: str | None = None,
    num_cpus: int | None = None,
    actors: int | None = None,
    max_retries: int = 3,
    progress: bool = True,
    actor_cls: type = ScreenActor,
) -> tuple[dict[str, np.ndarray], RunSummary]:
    """`riskscreen screen --engine ray`: (unranked columns of every finished file, summary).

    `model` and `extra` (ablation column -> model) are the driver's `OnnxScreener`s (each actor
    loads its own from `.path`);
    partitions and `_manifest.json` go to `parts_dir`. `actors`: pool size (default: the CPUs
    of the cluster). `actor_cls` lets tests inject a failing actor.
    """
    from model.checksum import sha256_file
    from training.screen import screen_windows

    t0 = time.perf_counter()
    cfg = cfg or model.cfg
    extra = extra or {}
    parts_dir = Path(parts_dir)
    check_out_dir(parts_dir, "--parts")
    config = {"model": sha256_file(model.path),
              **{name: sha256_file(m.path) for name, m in extra.items()},
              "screen_config": dataclasses.asdict(cfg),
              "feature_config": dataclasses.asdict(model.feature_cfg),
              "split": None if keep_names is None else sorted(keep_names)}
    manifest = Manifest(parts_dir, "screen", config)
    files = list(files)
    names = [file_key(f) for f in files]
    position = {n: i for i, n in enumerate(names)}
    statuses: dict[str, FileStatus] = {}
    todo = []
    for f in files:
        old = manifest.reused(f)
        if old is not None:
            statuses[old.name] = old
        else:
            todo.append(f)
    if todo:
        connect(address, num_cpus)
        task = PrepareWindowsTask(Path(cache_dir), model.feature_cfg, maps_dir, labels_table, keep_names,
                                  cfg.batch_size)
        prepared = run_file_tasks(todo, task, max_retries=max_retries, desc="screen: windows",
                                  progress=progress)
        empty = screen_windows([], model, extra, cfg)
        pending: dict[int, _Pending] = {}
        plan = []
        for st in prepared:
            statuses[st.name] = st
            if st.status == "failed":
                continue
            fi = position[st.name]
            shard, indices, bounds = st.output, st.extra.pop("indices"), st.extra.pop("bounds")
            st.output, st.extra = partition_path(st.name), {"shard": shard}
            (parts_dir / st.output).parent.mkdir(parents=True, exist_ok=True)
            pending[fi] = _Pending(st, len(indices))
            plan.append((fi, shard, indices, bounds))
        meta = {"stage": "screen-partition", "config_hash": manifest.config_hash}

        def finish(fi: int) -> None:
            p = pending.pop(fi)
            if p.parts:
                import pyarrow as pa

                table = pa.concat_tables(p.parts).sort_by("index").drop_columns(["file", "index"])
                cols: dict[str, Any] = _table_columns(table)
            else:
                cols = {k: [] for k in empty}
            _write_partition(cols, parts_dir / p.status.output, meta)
            p.status.status = "done"
            manifest.record(p.status)
            manifest.save(every_s=2.0)

        for fi in [fi for fi, p in pending.items() if p.expected == 0]:
            finish(fi)
        if pending:
            _score(plan, pending, finish, model, extra, cfg, actors, actor_cls, progress)
        for st in prepared:
            if st.status == "failed":
                manifest.record(st)
        manifest.save()
    ordered = [statuses[n] for n in names]
    summary = RunSummary("screen", parts_dir, ordered, time.perf_counter() - t0, unit="windows")
    return read_partitions(parts_dir, [s for s in ordered if s.status != "failed"]), summary


def _score(plan, pending, finish, model, extra, cfg, actors, actor_cls, progress) -> None:
    """Step 2: Ray Data over the planned windows; partitions written as files complete."""
    import ray.data
    from tqdm import tqdm

    ray = require_ray()
    quiet_ray_data()
    if actors is None:
        actors = max(1, int(ray.cluster_resources().get("CPU", 1)))
    blocks = _plan_blocks(plan, cfg.batch_size, actors)
    total = sum(p.expected for p in pending.values())
    ds = ray.data.from_arrow(blocks).map_batches(
        actor_cls,
        compute=ray.data.ActorPoolStrategy(min_size=1, max_size=actors),
        batch_size=None,  # one call per block: blocks hold whole screening batches (_plan_blocks)
        batch_format="pyarrow",
        num_cpus=1,
        fn_constructor_kwargs={"model_path": str(model.path),
                               "extra_paths": {name: str(m.path) for name, m in extra.items()}, "cfg": cfg},
    )
    with tqdm(total=total, desc="screen", unit="window", disable=not progress, dynamic_ncols=True) as bar:
        try:
            for out in ds.iter_batches(batch_size=None, batch_format="pyarrow"):
                file_col = out.column("file").to_numpy()
                for fi in np.unique(file_col).tolist():
                    part = out.filter(np.asarray(file_col == fi))
                    idx = set(part.column("index").to_pylist())
                    p = pending.get(fi)
                    if p is None or len(idx) != part.num_rows or idx & p.seen:
                        raise RuntimeError(f"Ray Data returned a window of file {fi} twice")
                    p.parts.append(part)
                    p.seen |= idx
                    if len(p.seen) == p.expected:
                        finish(fi)
                bar.update(out.num_rows)
                bar.set_postfix_str(f"{len(pending)} files open")
        except Exception as exc:  # the dataset failed: every unfinished file fails with its error
            text = error_text(exc)
            for p in pending.values():
                p.status.status, p.status.error = "failed", f"screening: {text}"
            pending.clear()


def read_partitions(parts_dir: Path, statuses: Sequence[FileStatus]) -> dict[str, np.ndarray]:
    """The unranked columns of the given files' partitions, in their order."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    tables = [pq.read_table(parts_dir / s.output) for s in statuses if s.output]
    tables = [t.replace_schema_metadata(None) for t in tables]
    if not tables:
        return {}
    return _table_columns(pa.concat_tables(tables))
