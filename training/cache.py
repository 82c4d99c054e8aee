"""On-disk window cache: one compressed `.npz` shard per recording file, so training never relabels.

Shard format (version `SHARD_VERSION`; plain arrays, no pickles, `np.load(allow_pickle=False)`):
W windows, agents padded to the shard's largest window N (>= 1), H history, F future frames.

| key | shape, dtype | content |
|---|---|---|
| `meta` | 0-d str | JSON: version, source file (size, mtime), recordings, config hashes, labels, map |
| `recording`, `scenario` | (W,) str | Recording.name / scenario of each window |
| `start_frame`, `num_agents` | (W,) int64 | first history frame id, real agents |
| `dt` | (W,) float64 | s |
| `track_ids` | (W, N) int64 | -1 in padding |
| `agent_type` | (W, N) int8 | index into AGENT_TYPES, -1 in padding |
| `length`, `width` | (W, N) float64 | m |
| `hist_{x,y,vx,vy,heading}`, `hist_valid` | (W, N, H) float64 / bool | the Segment |
| `future_{x,y,vx,vy,psi}`, `future_valid`, `future_risk` | (W, N, F) float64 / bool | NaN risk = unknown |
| `label_<metric>` | (W, N) float64 | label at the last history frame, for each of LABEL_METRICS present |
| `poly_count` | (W,) int64 | polylines per window |
| `poly_type` | (Q,) int8 | index into POLYLINE_TYPES |
| `poly_len` | (Q,) int64 | points per polyline |
| `poly_points` | (sum poly_len, 2) float64 | all polyline points, window by window |
| `conflict_label` | (W,) bool | FLUID conflict in the future (default `ConflictConfig`) |
| `conflict_min_ttc`, `conflict_pet` | (W,) float64 | s, of the deciding pair (inf = none) |
| `conflict_pair` | (W,) str | `"id1|id2"` of the deciding pair, "" when none |
| `conflict_agent` | (W, N) bool | agent in some conflicting pair (the conflict head's target) |

A shard is rebuilt when its meta no longer matches (format version, source file size/mtime,
feature or risk config hash, labels source, map file). A scenario without a map is built with no
polylines and says so in the meta (`map: null`, `map_missing: true`); `scenarios_without_map`
lets the CLIs warn once per scenario (or refuse, with `--require-maps`).
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from collections.abc import Collection, Iterable, Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path
from typing import Any

import numpy as np

from model.features import POLYLINE_TYPES, FeatureConfig, Polyline, PolylineSet, Segment, ValidatedSegment
from model.maps import find_map, load_map
from risk_labels.config import RiskLabelConfig, config_hash, config_to_dict
from risk_labels.conflict_rule import ConflictResult
from risk_labels.types import AGENT_TYPES, Recording, normalise_agent_type
from training.windows import LABEL_METRICS, Window, windows_from_recording

SHARD_VERSION: int = 2  # 2: conflict labels stored with the windows
DEFAULT_CACHE_DIR = Path(".cache/windows")
_HIST = ("x", "y", "vx", "vy", "heading")
_FUT = ("x", "y", "vx", "vy", "psi")


def file_fingerprint(path: str | Path | None) -> dict[str, Any] | None:
    """Cheap identity of a file (resolved path, size, mtime) for staleness checks."""
    if path is None:
        return None
    p = Path(path).resolve()
    st = p.stat()
    return {"path": str(p), "size": st.st_size, "mtime_ns": st.st_mtime_ns}


def recording_file(name: str) -> str:
    """`"<scenario>/<stem>"` of a recording name (drops the `/case_<id>` of INTERPRET cases)."""
    return "/".join(name.split("/")[:2])


def keeps_recording(wanted: Collection[str] | None, name: str) -> bool:
    """Whether recording `name` is in `wanted`, by its name or its recording file (None keeps all)."""
    return wanted is None or name in wanted or recording_file(name) in wanted


def shard_path(cache_dir: str | Path, source: str | Path) -> Path:
    """Shard file of a recording file: `<cache_dir>/<parent folder>__<stem>.npz`."""
    from risk_labels.recordings import recording_name

    name, _ = recording_name(source)
    return Path(cache_dir) / (name.replace("/", "__") + ".npz")


def check_shard_names(files: Sequence[Path], cache_dir: str | Path) -> None:
    """Raise ValueError when two different files would write the same shard (same
    `<parent folder>__<stem>`, e.g. one scenario folder under two roots), naming both."""
    seen: dict[Path, Path] = {}
    for f in files:
        shard = shard_path(cache_dir, f)
        if shard in seen and seen[shard] != f:
            raise ValueError(f"{seen[shard]} and {f} would both be cached as {shard.name}; "
                             "pass only one of them (or use separate --cache-dir folders)")
        seen[shard] = f


def recording_files(paths: Iterable[str | Path]) -> list[Path]:
    """Resolved recording files under `paths`, sorted; FileNotFoundError for a path without any."""
    from risk_labels.recordings import find_recording_files

    files: set[Path] = set()
    for p in paths:
        found = find_recording_files(p)
        if not found:
            raise FileNotFoundError(f"{p}: no .csv or .csv.gz recordings in this folder")
        files.update(f.resolve() for f in found)
    return sorted(files)


def scenarios_without_map(files: Iterable[Path], maps_dir: str | Path | None = None) -> dict[str, int]:
    """{scenario: number of its files} for the scenarios of `files` that have no map (`find_map`)."""
    from risk_labels.recordings import file_scenario

    out: dict[str, int] = {}
    for f in files:
        scenario = file_scenario(f)
        if find_map(scenario, recording_path=f, maps_dir=maps_dir) is None:
            out[scenario] = out.get(scenario, 0) + 1
    return dict(sorted(out.items()))


def maps_missing_in_shards(shards: Iterable[str | Path]) -> list[str]:
    """Scenarios whose windows in these shards were cut without a map (sorted)."""
    out = set()
    for shard in shards:
        meta = read_shard_meta(shard)
        if meta.get("map") is None:
            out.add(str(meta.get("scenario", "")))
    return sorted(out)


# --------------------------------------------------------------------------------------------
# Windows <-> arrays
# --------------------------------------------------------------------------------------------


def windows_to_arrays(windows: Sequence[Window], cfg: FeatureConfig) -> dict[str, np.ndarray]:
    """Pack windows into the padded shard arrays (see the module docstring)."""
    w, h, f = len(windows), cfg.history, cfg.future
    n = max([1] + [win.num_agents for win in windows])
    metrics = [m for m in LABEL_METRICS if windows and all(m in win.hist_labels for win in windows)]
    a: dict[str, np.ndarray] = {
        "recording": np.array([win.recording for win in windows], dtype=str),
        "scenario": np.array([win.scenario for win in windows], dtype=str),
        "start_frame": np.array([win.start_frame for win in windows], dtype=np.int64),
        "num_agents": np.array([win.num_agents for win in windows], dtype=np.int64),
        "dt": np.array([win.segment.dt for win in windows], dtype=np.float64),
        "track_ids": np.full((w, n), -1, np.int64),
        "agent_type": np.full((w, n), -1, np.int8),
        "length": np.zeros((w, n)),
        "width": np.zeros((w, n)),
        "hist_valid": np.zeros((w, n, h), bool),
        "future_valid": np.zeros((w, n, f), bool),
        "future_risk": np.full((w, n, f), np.nan),
        "conflict_label": np.zeros(w, bool),
        "conflict_min_ttc": np.full(w, np.inf),
        "conflict_pet": np.full(w, np.inf),
        "conflict_pair": np.array([""] * w, dtype=str),
        "conflict_agent": np.zeros((w, n), bool),
    }
    for k in _HIST:
        a[f"hist_{k}"] = np.zeros((w, n, h))
    for k in _FUT:
        a[f"future_{k}"] = np.zeros((w, n, f))
    for m in metrics:
        a[f"label_{m}"] = np.full((w, n), np.nan)
    poly_count, poly_type, poly_len, points, pairs = [], [], [], [], []
    for i, win in enumerate(windows):
        k, seg = win.num_agents, win.segment
        a["track_ids"][i, :k] = win.track_ids
        a["agent_type"][i, :k] = [AGENT_TYPES.index(t) for t in seg.agent_types]
        a["length"][i, :k], a["width"][i, :k] = win.length, win.width
        a["hist_valid"][i, :k] = seg.valid
        for name in _HIST:
            a[f"hist_{name}"][i, :k] = getattr(seg, name)
        a["future_x"][i, :k] = win.future_xy[..., 0]
        a["future_y"][i, :k] = win.future_xy[..., 1]
        a["future_vx"][i, :k], a["future_vy"][i, :k] = win.future_vx, win.future_vy
        a["future_psi"][i, :k] = win.future_psi
        a["future_valid"][i, :k], a["future_risk"][i, :k] = win.future_valid, win.future_risk
        for m in metrics:
            a[f"label_{m}"][i, :k] = win.hist_labels[m]
        c = win.conflict_result()
        a["conflict_label"][i], a["conflict_min_ttc"][i], a["conflict_pet"][i] = c.label, c.min_ttc, c.pet
        a["conflict_agent"][i, :k] = win.conflict_agents()
        pairs.append("" if c.pair is None else "|".join(c.pair))
        poly_count.append(len(seg.polylines))
        for pl in seg.polylines:
            poly_type.append(POLYLINE_TYPES.index(pl.type))
            poly_len.append(len(pl.points))
            points.append(np.asarray(pl.points, dtype=np.float64))
    a["conflict_pair"] = np.array(pairs, dtype=str) if pairs else a["conflict_pair"]
    a["poly_count"] = np.array(poly_count, dtype=np.int64)
    a["poly_type"] = np.array(poly_type, dtype=np.int8)
    a["poly_len"] = np.array(poly_len, dtype=np.int64)
    a["poly_points"] = np.concatenate(points) if points else np.zeros((0, 2))
    return a


_CANONICAL_AGENT_TYPES = np.array([normalise_agent_type(t) == t for t in AGENT_TYPES])


def windows_pass_validation(a: dict[str, np.ndarray], indices: np.ndarray, cfg: FeatureConfig) -> np.ndarray:
    """Which windows at `indices` pass every rule of `model.features.validate_segment` under `cfg`,
    checked on the shard's arrays all at once (about 0.2 ms less per screened window than the
    per-segment checks). The windows that pass are loaded as ValidatedSegment; any other is left
    to `validate_segment`, which rejects it with its own message."""
    idx = np.asarray(indices, dtype=np.int64)
    if a["hist_valid"].shape[2] != cfg.history:  # validate_segment would pad: let it
        return np.zeros(len(idx), dtype=bool)
    n = a["num_agents"][idx]
    real = np.arange(a["track_ids"].shape[1]) < n[:, None]  # (W, N) real agent rows
    valid = a["hist_valid"][idx] & real[..., None]
    dt = a["dt"][idx]
    ok = (n <= cfg.max_agents) & np.isfinite(dt) & (np.abs(dt - cfg.dt) <= cfg.dt_tolerance)
    types = a["agent_type"][idx]
    ok &= ~(real & ((types < 0) | ~_CANONICAL_AGENT_TYPES[np.clip(types, 0, None)])).any(axis=1)
    for name in ("length", "width"):
        v = a[name][idx]
        ok &= ~(real & ~(np.isfinite(v) & (v > 0))).any(axis=1)
    for name in _HIST:
        v = a[f"hist_{name}"][idx]
        bad = ~np.isfinite(v)
        if name in ("x", "y"):
            bad |= np.abs(v) > cfg.max_coordinate_m
        ok &= ~(valid & bad).any(axis=(1, 2))
    ok &= ~(real & ~valid.any(axis=2)).any(axis=1)  # every agent observed at least once
    tids = a["track_ids"][idx]
    ok &= np.array([len(set(row[:k].tolist())) == k for row, k in zip(tids, n.tolist(), strict=True)],
                   dtype=bool)
    # polylines: a known type, at least 2 points, every point finite and within range
    pts, lens = a["poly_points"], a["poly_len"]
    point_bad = ~np.isfinite(pts).all(axis=1) | (np.abs(pts) > cfg.max_coordinate_m).any(axis=1)
    poly_bad = (lens < 2) | (a["poly_type"] < 0) | (a["poly_type"] >= len(POLYLINE_TYPES))
    poly_bad |= np.bincount(np.repeat(np.arange(len(lens)), lens)[point_bad], minlength=len(lens)) > 0
    window_of_poly = np.repeat(np.arange(len(a["poly_count"])), a["poly_count"])
    window_bad = np.bincount(window_of_poly[poly_bad], minlength=len(a["poly_count"])) > 0
    return ok & ~window_bad[idx]


def arrays_to_windows(a: dict[str, np.ndarray], indices: Iterable[int] | None = None,
                      validate: FeatureConfig | None = None) -> list[Window]:
    """Inverse of `windows_to_arrays`; with `indices`, only those windows, in that order. With
    `validate` (the model's FeatureConfig), the windows that pass `windows_pass_validation` carry a
    ValidatedSegment, normalised as `validate_segment` would."""
    metrics = [m for m in LABEL_METRICS if f"label_{m}" in a]
    poly_start = np.concatenate([[0], np.cumsum(a["poly_count"])])
    pt_start = np.concatenate([[0], np.cumsum(a["poly_len"])])
    order = np.arange(len(a["start_frame"])) if indices is None else np.asarray(list(indices), dtype=np.int64)
    checked = (np.zeros(len(order), dtype=bool) if validate is None
               else windows_pass_validation(a, order, validate))
    out = []
    for i, is_checked in zip(order.tolist(), checked.tolist(), strict=True):
        k = int(a["num_agents"][i])
        q0, q1 = int(poly_start[i]), int(poly_start[i + 1])
        polylines: Sequence[Polyline]
        if is_checked:  # checked: the window's points as one array, as validate_segment makes them
            polylines = PolylineSet([POLYLINE_TYPES[t] for t in a["poly_type"][q0:q1].tolist()],
                                    a["poly_points"][pt_start[q0]:pt_start[q1]].astype(np.float64),
                                    a["poly_len"][q0:q1])
        else:
            polylines = [Polyline(POLYLINE_TYPES[int(a["poly_type"][q])],
                                  a["poly_points"][pt_start[q]:pt_start[q + 1]].copy())
                         for q in range(q0, q1)]
        rec, start = str(a["recording"][i]), int(a["start_frame"][i])
        tids = a["track_ids"][i, :k].copy()
        valid = a["hist_valid"][i, :k].copy()
        hist = {name: a[f"hist_{name}"][i, :k] for name in _HIST}
        seg = (ValidatedSegment if is_checked else Segment)(
            id=f"{rec}@{start}",
            dt=float(a["dt"][i]),
            agent_ids=[str(t) for t in tids],
            agent_types=[AGENT_TYPES[int(t)] for t in a["agent_type"][i, :k]],
            length=a["length"][i, :k].copy(),
            width=a["width"][i, :k].copy(),
            valid=valid,
            polylines=polylines,
            **{name: np.where(valid, v, 0.0) if is_checked else v.copy() for name, v in hist.items()},
        )
        out.append(
            Window(
                recording=rec,
                scenario=str(a["scenario"][i]),
                start_frame=start,
                segment=seg,
                track_ids=tids,
                future_xy=np.stack([a["future_x"][i, :k], a["future_y"][i, :k]], axis=-1),
                future_valid=a["future_valid"][i, :k].copy(),
                future_risk=a["future_risk"][i, :k].copy(),
                future_psi=a["future_psi"][i, :k].copy(),
                future_vx=a["future_vx"][i, :k].copy(),
                future_vy=a["future_vy"][i, :k].copy(),
                length=seg.length.copy(),
                width=seg.width.copy(),
                hist_labels={m: a[f"label_{m}"][i, :k].copy() for m in metrics},
                conflict=_stored_conflict(a, i, k),
            )
        )
    return out


def _stored_conflict(a: dict[str, np.ndarray], i: int, k: int) -> ConflictResult | None:
    """The conflict label stored for window i (None for shards written before it was stored)."""
    if "conflict_label" not in a:
        return None
    pair = str(a["conflict_pair"][i])
    return ConflictResult(
        label=bool(a["conflict_label"][i]),
        pair=tuple(pair.split("|")) if pair else None,
        min_ttc=float(a["conflict_min_ttc"][i]),
        pet=float(a["conflict_pet"][i]),
        agents=tuple(np.flatnonzero(a["conflict_agent"][i, :k]).tolist()),
    )


def write_shard(
    path: str | Path, windows: Sequence[Window], meta: dict[str, Any], cfg: FeatureConfig
) -> Path:
    """Write a shard atomically (temp file + rename), so a killed build never leaves a torn file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    arrays = windows_to_arrays(windows, cfg)
    arrays["meta"] = np.array(json.dumps(meta, sort_keys=True))
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp.npz")
    np.savez_compressed(tmp, **arrays)
    os.replace(tmp, path)
    return path


def read_shard_meta(path: str | Path) -> dict[str, Any]:
    with np.load(path, allow_pickle=False) as z:
        return json.loads(str(z["meta"]))


def load_shard(path: str | Path, indices: Iterable[int] | None = None,
               validate: FeatureConfig | None = None) -> list[Window]:
    """All windows of one shard, or those at `indices` (in that order: a worker scoring part of a
    shard builds only its own windows); `validate`: see `arrays_to_windows`."""
    return arrays_to_windows(read_shard_arrays(path), indices, validate)


def read_shard_arrays(path: str | Path) -> dict[str, np.ndarray]:
    """Every array of one shard but its meta (decompressed once; see the module docstring)."""
    with np.load(path, allow_pickle=False) as z:
        return {k: z[k] for k in z.files if k != "meta"}


def iter_windows(
    cache_dir: str | Path = DEFAULT_CACHE_DIR, recordings: Iterable[str] | None = None
) -> Iterator[Window]:
    """Windows of every shard under `cache_dir` (sorted by file name); `recordings` keeps only
    windows whose recording name or recording file (`recording_file`) is listed."""
    wanted = None if recordings is None else set(recordings)
    for path in sorted(Path(cache_dir).glob("*.npz")):
        if wanted is not None:
            names = read_shard_meta(path).get("recordings", [])
            if not any(keeps_recording(wanted, n) for n in names):
                continue
        for win in load_shard(path):
            if keeps_recording(wanted, win.recording):
                yield win


def split_by_recording(
    names: Iterable[str], val_fraction: float, seed: int = 0
) -> tuple[list[str], list[str]]:
    """Deterministic train/validation split by recording FILE, stratified by scenario.

    Per scenario, round(val_fraction * files) files (at least 1 when the scenario has 2 or more
    files and val_fraction > 0) are drawn with `numpy.random.default_rng(seed)` from the sorted
    file list; every name (recording or case) of a drawn file goes to validation. Returns
    (train names, validation names), each sorted.
    """
    if not 0.0 <= val_fraction < 1.0:
        raise ValueError(f"val_fraction must be in [0, 1), got {val_fraction}")
    names = sorted(set(names))
    files = sorted({recording_file(n) for n in names})
    by_scenario: dict[str, list[str]] = {}
    for f in files:
        by_scenario.setdefault(f.split("/")[0], []).append(f)
    rng = np.random.default_rng(seed)
    val_files: set[str] = set()
    for scen in sorted(by_scenario):
        fs = by_scenario[scen]
        k = int(round(val_fraction * len(fs)))
        k = min(max(k, 1), len(fs) - 1) if val_fraction > 0 and len(fs) >= 2 else 0
        val_files.update(fs[j] for j in rng.permutation(len(fs))[:k])
    val = [n for n in names if recording_file(n) in val_files]
    train = [n for n in names if recording_file(n) not in val_files]
    return train, val


# --------------------------------------------------------------------------------------------
# Labels
# --------------------------------------------------------------------------------------------


def labels_from_table(
    rec: Recording, table: dict[str, np.ndarray], metrics: Sequence[str]
) -> dict[str, np.ndarray]:
    """Scatter long-format label rows (columns recording, track_id, frame_id, metrics...) of one
    recording into (A, T) arrays; entries without a row are NaN."""
    sel = table["recording"] == rec.name
    if not sel.any():
        raise ValueError(f"labels table has no rows for recording {rec.name!r}")
    tid = table["track_id"][sel].astype(np.int64)
    fid = table["frame_id"][sel].astype(np.int64) - int(rec.frame_ids[0])
    order = np.argsort(rec.track_ids, kind="stable")
    pos = np.clip(np.searchsorted(rec.track_ids[order], tid), 0, max(rec.num_agents - 1, 0))
    ai = order[pos] if rec.num_agents else np.zeros(0, dtype=np.int64)
    ok = (rec.track_ids[ai] == tid) & (fid >= 0) & (fid < rec.num_frames) if rec.num_agents else fid < -1
    out = {}
    for m in metrics:
        if m not in table:
            continue
        arr = np.full((rec.num_agents, rec.num_frames), np.nan)
        arr[ai[ok], fid[ok]] = table[m][sel][ok].astype(np.float64)
        out[m] = arr
    if "risk" not in out:
        raise ValueError("labels table lacks the 'risk' column")
    return out


def read_labels_table(path: str | Path, recordings: Sequence[str]) -> dict[str, np.ndarray]:
    """Rows of `recordings` from a `riskscreen label` Parquet (or CSV) table, as numpy columns."""
    path = Path(path)
    if path.suffix == ".parquet":
        import pyarrow.parquet as pq

        schema = pq.read_schema(path)
        cols = [c for c in ("recording", "track_id", "frame_id", *LABEL_METRICS) if c in schema.names]
        t = pq.read_table(path, columns=cols, filters=[("recording", "in", list(recordings))])
        return {c: t.column(c).to_numpy(zero_copy_only=False) for c in cols}
    import pandas as pd

    df = pd.read_csv(path)
    df = df[df["recording"].isin(list(recordings))]
    return {
        c: df[c].to_numpy() for c in df.columns if c in ("recording", "track_id", "frame_id", *LABEL_METRICS)
    }


def compute_labels(rec: Recording, risk_cfg: RiskLabelConfig) -> dict[str, np.ndarray]:
    """Physics labels of a recording via `risk_labels.pipeline.label_recording`."""
    from risk_labels.pipeline import label_recording

    return label_recording(rec, risk_cfg, metrics=LABEL_METRICS)


# --------------------------------------------------------------------------------------------
# Building
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass
class ShardResult:
    source: str
    shard: str
    windows: int
    recordings: int
    seconds: float
    rebuilt: bool


def shard_meta(
    source: Path,
    feature_cfg: FeatureConfig,
    risk_cfg: RiskLabelConfig,
    labels_parquet: Path | None,
    map_path: Path | None,
) -> dict[str, Any]:
    """The identity of a shard; a shard whose stored meta differs in any of these keys is stale."""
    return {
        "version": SHARD_VERSION,
        "source": file_fingerprint(source),
        "feature_config_hash": config_hash(feature_cfg),
        "risk_config_hash": config_hash(risk_cfg),
        "labels": "computed" if labels_parquet is None else file_fingerprint(labels_parquet),
        "map": file_fingerprint(map_path),
    }


def build_shard(
    source: str | Path,
    cache_dir: str | Path,
    risk_cfg: RiskLabelConfig,
    feature_cfg: FeatureConfig,
    labels_parquet: str | Path | None = None,
    maps_dir: str | Path | None = None,
    force: bool = False,
) -> ShardResult:
    """Windows of one recording file -> its shard (skipped when an up-to-date shard exists)."""
    from risk_labels.recordings import load_recordings

    t0 = time.perf_counter()
    source = Path(source)
    out = shard_path(cache_dir, source)
    labels_path = None if labels_parquet is None else Path(labels_parquet)
    recs = load_recordings(source)
    scenario = recs[0].scenario if recs else source.parent.name
    map_path = find_map(scenario, recording_path=source, maps_dir=maps_dir)
    meta = shard_meta(source, feature_cfg, risk_cfg, labels_path, map_path)
    if out.is_file() and not force:
        try:
            old = read_shard_meta(out)
            if all(old.get(k) == v for k, v in meta.items()):
                return ShardResult(str(source), str(out), old["windows"], old["num_recordings"], 0.0, False)
        except (OSError, ValueError, KeyError):
            pass  # unreadable or old shard: rebuild
    map_data = load_map(map_path) if map_path is not None else None
    table = read_labels_table(labels_path, [r.name for r in recs]) if labels_path is not None else None
    windows: list[Window] = []
    for rec in recs:
        labels = (
            labels_from_table(rec, table, LABEL_METRICS)
            if table is not None
            else compute_labels(rec, risk_cfg)
        )
        windows.extend(windows_from_recording(rec, labels, feature_cfg, map_data))
    meta.update(
        recordings=[r.name for r in recs],
        num_recordings=len(recs),
        windows=len(windows),
        scenario=scenario,
        map_missing=map_path is None,
        feature_config=config_to_dict(feature_cfg),
    )
    write_shard(out, windows, meta, feature_cfg)
    return ShardResult(str(source), str(out), len(windows), len(recs), time.perf_counter() - t0, True)


def build_cache(
    paths: Sequence[str | Path],
    cache_dir: str | Path = DEFAULT_CACHE_DIR,
    risk_cfg: RiskLabelConfig | None = None,
    feature_cfg: FeatureConfig | None = None,
    workers: int = 1,
    labels_parquet: str | Path | None = None,
    maps_dir: str | Path | None = None,
    force: bool = False,
    progress: bool = True,
) -> list[ShardResult]:
    """Build (or refresh) the shards of every recording file under `paths`, in a process pool.

    Returns one ShardResult per file, in file order. Up-to-date shards are kept (`rebuilt=False`).
    FileNotFoundError when a path holds no recording, ValueError when two files would share a
    shard name (`check_shard_names`); a corrupt file raises its RecordingError (a ValueError).
    """
    from risk_labels.progress import progress as progress_bar

    risk_cfg = risk_cfg or RiskLabelConfig()
    feature_cfg = feature_cfg or FeatureConfig()
    files = recording_files(paths)
    check_shard_names(files, cache_dir)
    Path(cache_dir).mkdir(parents=True, exist_ok=True)
    args = (cache_dir, risk_cfg, feature_cfg, labels_parquet, maps_dir, force)
    results: dict[Path, ShardResult] = {}
    bar = progress_bar(total=len(files), desc="build-cache", unit="files", disable=not progress)
    try:
        if workers <= 1 or len(files) <= 1:
            for f in files:
                results[f] = build_shard(f, *args)
                bar.update()
        else:
            with ProcessPoolExecutor(max_workers=workers) as pool:
                futures = {pool.submit(build_shard, f, *args): f for f in files}
                for fut in as_completed(futures):
                    results[futures[fut]] = fut.result()
                    bar.update()
    finally:
        bar.close()
    return [results[f] for f in files]
