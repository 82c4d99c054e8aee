"""`--engine ray` for label, build-cache and screen: same rows and values as the local path on a
real slice, a killed worker retried without duplicates, re-runs that skip finished files, a bad
recording that fails alone.

One local Ray (`ray.init(num_cpus=2)`) serves the whole module; the slice is two real recording
files cut to their first 120 frames (9 windows each) plus one file with a corrupt row.
"""

from __future__ import annotations

import dataclasses
import gzip
import json
import os
import sys
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from risk_labels.ray_engine import MANIFEST_NAME, Manifest, file_key, partition_path, read_dataset
from riskscreen.cli import app

SLICE = (("DR_USA_Intersection_GL", "vehicle_tracks_002"), ("DR_USA_Roundabout_FT", "vehicle_tracks_028"))
FRAMES = 120
BATCH = 4  # 9 windows per file: batches 3 and 5 span two files
runner = CliRunner()


# ---------------------------------------------------------------------------------------------
# No Ray needed
# ---------------------------------------------------------------------------------------------


def test_without_ray_the_engine_says_how_to_install_it(monkeypatch, tmp_path):
    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` raises ImportError
    rec = Path(__file__).parent / "fixtures" / "synthetic_tracks.csv"
    result = runner.invoke(app, ["label", str(rec), "--out", str(tmp_path / "o"), "--engine", "ray"])
    assert result.exit_code == 2
    assert "riskscreen[ray]" in result.output and "Traceback" not in result.output


def test_partition_paths_are_hive_style_and_escaped():
    assert partition_path("DR_USA_Roundabout_FT/vehicle_tracks_003") == \
        "scenario=DR_USA_Roundabout_FT/vehicle_tracks_003.parquet"
    assert partition_path("a b/c=d") == "scenario=a%20b/c%3Dd.parquet"


def test_manifest_reuses_only_unchanged_finished_files(tmp_path):
    src = tmp_path / "S" / "vehicle_tracks_000.csv"
    src.parent.mkdir()
    src.write_text("x\n")
    out = tmp_path / "out"
    (out / "scenario=S").mkdir(parents=True)
    (out / "scenario=S" / "vehicle_tracks_000.parquet").write_text("")
    from risk_labels.ray_engine import FileStatus

    m = Manifest(out, "label", {"a": 1})
    m.record(FileStatus(file_key(src), str(src), "done", 5, partition_path(file_key(src))))
    m.save()
    assert Manifest(out, "label", {"a": 1}).reused(src).rows == 5
    assert Manifest(out, "label", {"a": 2}).reused(src) is None  # another config: redo
    assert Manifest(out, "label", {"a": 2}).replaced == m.config_hash
    src.write_text("changed\n")
    assert Manifest(out, "label", {"a": 1}).reused(src) is None  # source changed: redo
    data = json.loads((out / MANIFEST_NAME).read_text())
    assert data["files"]["S/vehicle_tracks_000"]["status"] == "done" and data["totals"]["rows"] == 5


# ---------------------------------------------------------------------------------------------
# With a local Ray
# ---------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def ray_session():
    ray = pytest.importorskip("ray", reason="Ray is not installed (pip install 'riskscreen[ray]')")
    ray.init(num_cpus=2, include_dashboard=False, _temp_dir="/tmp/riskscreen-ray-tests",
             log_to_driver=False)
    from risk_labels.ray_engine import quiet_ray_data

    quiet_ray_data()
    yield ray
    ray.shutdown()


@pytest.fixture(scope="module")
def corpus(data_root, tmp_path_factory):
    """(folder, good files, bad file): the real slice and a copy of one file with a corrupt x."""
    root = tmp_path_factory.mktemp("ray") / "data"
    good = []
    for scenario, stem in SLICE:
        with gzip.open(data_root / "recorded_trackfiles" / scenario / f"{stem}.csv.gz", "rt") as fh:
            lines = fh.read().splitlines()
        col = lines[0].split(",").index("frame_id")
        keep = [lines[0]] + [ln for ln in lines[1:] if int(ln.split(",")[col]) <= FRAMES]
        path = root / scenario / f"{stem}.csv"
        path.parent.mkdir(parents=True)
        path.write_text("\n".join(keep) + "\n")
        good.append(path)
    bad = root / "DR_BAD_Copy" / "vehicle_tracks_000.csv"
    bad.parent.mkdir()
    lines = good[0].read_text().splitlines()
    fields = lines[5].split(",")
    fields[lines[0].split(",").index("x")] = "abc"
    lines[5] = ",".join(fields)
    bad.write_text("\n".join(lines) + "\n")
    return root, good, bad


def crash_once_kernel(kernel, marker: Path):
    """`kernel`, except that the first call anywhere kills its worker process (os._exit)."""
    def crash_once(states, cfg):
        if not marker.exists():
            marker.touch()
            os._exit(1)
        return kernel(states, cfg)

    return crash_once


def test_label_on_ray_matches_local_survives_a_killed_worker_and_resumes(ray_session, corpus, tmp_path):
    import pyarrow.parquet as pq

    from risk_labels.pipeline import default_registry, label_files
    from risk_labels.ray_engine import label_with_ray

    root, good, bad = corpus
    label_files(good, tmp_path / "local.parquet")
    local = pq.read_table(tmp_path / "local.parquet")

    marker = tmp_path / "killed"
    registry = default_registry()
    registry["risk"] = dataclasses.replace(registry["risk"], kernel=crash_once_kernel(registry["risk"].kernel,
                                                                                       marker))
    out = tmp_path / "labels"
    sunk = []  # the --db hook: each finished file's rows, on the driver
    summary = label_with_ray(sorted([*good, bad]), out, registry=registry, max_retries=2, progress=False,
                             sink=sunk.append)
    assert marker.exists()  # a worker really died mid-file, and its file was retried
    status = {s.name: s for s in summary.statuses}
    assert [s.name for s in summary.failed] == ["DR_BAD_Copy/vehicle_tracks_000"]
    assert "line 6" in status["DR_BAD_Copy/vehicle_tracks_000"].error
    assert "'x'" in status["DR_BAD_Copy/vehicle_tracks_000"].error

    table = read_dataset(out)
    assert table.num_rows == local.num_rows  # complete, and no duplicated rows
    recordings = table.column("recording").to_pylist()
    assert table.column("scenario").to_pylist() == [r.split("/")[0] for r in recordings]
    rows = table.drop_columns(["scenario"]).sort_by([("recording", "ascending"), ("track_id", "ascending"),
                                                     ("frame_id", "ascending")])
    assert rows.equals(local)
    assert sorted(Path(r.path).name for r in sunk) == sorted(f.name for f in good)
    assert sum(t.num_rows for r in sunk for t in r.tables) == local.num_rows
    manifest = json.loads((out / MANIFEST_NAME).read_text())
    assert manifest["stage"] == "label" and manifest["config_hash"]
    files = manifest["files"]
    assert {k: v["status"] for k, v in files.items()} == {
        "DR_USA_Intersection_GL/vehicle_tracks_002": "done",
        "DR_USA_Roundabout_FT/vehicle_tracks_028": "done",
        "DR_BAD_Copy/vehicle_tracks_000": "failed"}
    assert sum(v["rows"] for v in files.values()) == local.num_rows
    assert "RecordingError" in files["DR_BAD_Copy/vehicle_tracks_000"]["error"]

    stamps = {p: p.stat().st_mtime_ns for p in out.rglob("*.parquet")}
    again = label_with_ray(sorted([*good, bad]), out, registry=registry, progress=False)
    assert sorted(s.status for s in again.statuses) == ["failed", "reused", "reused"]
    assert {p: p.stat().st_mtime_ns for p in out.rglob("*.parquet")} == stamps  # nothing rewritten


def test_label_cli_on_ray_reports_the_bad_file_and_writes_the_rest(ray_session, corpus, tmp_path):
    root, good, bad = corpus
    out = tmp_path / "labels.parquet"
    result = runner.invoke(app, ["label", str(root), "--out", str(out), "--engine", "ray"])
    assert result.exit_code == 2, result.output
    assert "1 of 3 files failed" in result.output and "DR_BAD_Copy/vehicle_tracks_000" in result.output
    assert sorted(p.relative_to(out).as_posix() for p in out.rglob("*.parquet")) == [
        partition_path(file_key(f)) for f in sorted(good, key=file_key)]
    duckdb = pytest.importorskip("duckdb", reason="duckdb not installed (optional reader check)")
    query = (f"select count(*), count(distinct scenario) from read_parquet('{out}/*/*.parquet', "
             "hive_partitioning=true)")
    assert duckdb.connect().execute(query).fetchall()[0] == (read_dataset(out).num_rows, 2)


@pytest.fixture(scope="module")
def local_cache(corpus, tmp_path_factory):
    from training.cache import build_cache

    root, good, _ = corpus
    cache = tmp_path_factory.mktemp("cache-local")
    build_cache(good, cache, progress=False)
    return cache


def test_build_cache_on_ray_writes_the_local_shards(ray_session, corpus, local_cache, tmp_path):
    root, good, bad = corpus
    cache = tmp_path / "cache"
    result = runner.invoke(app, ["build-cache", str(root), "--cache-dir", str(cache), "--engine", "ray"])
    assert result.exit_code == 2 and "1 of 3 files failed" in result.output, result.output
    manifest = json.loads((cache / MANIFEST_NAME).read_text())
    assert manifest["files"]["DR_BAD_Copy/vehicle_tracks_000"]["status"] == "failed"
    for f in good:
        name = file_key(f).replace("/", "__") + ".npz"
        entry = manifest["files"][file_key(f)]
        assert (entry["status"], entry["rows"], entry["output"]) == ("done", 9, name)
        with np.load(local_cache / name) as a, np.load(cache / name) as b:
            assert sorted(a.files) == sorted(b.files)
            for key in a.files:
                np.testing.assert_array_equal(a[key], b[key], err_msg=key)
    again = runner.invoke(app, ["build-cache", str(root), "--cache-dir", str(cache), "--engine", "ray"])
    assert "0 done, 2 already done (skipped), 1 failed" in again.output, again.output


def crash_once_actor(marker: Path):
    from training.ray_stages import ScreenActor

    class CrashOnceActor(ScreenActor):
        def __call__(self, batch):
            if not marker.exists():
                marker.touch()
                os._exit(1)
            return super().__call__(batch)

    return CrashOnceActor


@pytest.fixture(scope="module")
def tiny_model(tmp_path_factory):
    from model.export import export_tiny_for_tests

    return Path(export_tiny_for_tests(tmp_path_factory.mktemp("model") / "tiny.onnx"))


def test_screen_on_ray_matches_local_with_a_killed_actor_and_a_bad_file(ray_session, corpus, local_cache,
                                                                         tiny_model, tmp_path):
    from training.ray_stages import screen_with_ray
    from training.screen import (
        OnnxScreener,
        ScreenConfig,
        in_batch_order,
        iter_shard_windows,
        rank_columns,
        screen_windows,
        window_shards,
    )

    root, good, bad = corpus
    cfg = ScreenConfig(batch_size=BATCH)
    model = OnnxScreener(tiny_model, cfg)
    shards = window_shards(sorted(good), local_cache, model.feature_cfg, progress=False)
    per_file = [screen_windows(in_batch_order(list(iter_shard_windows([shard]))), model, cfg=cfg)
                for shard in shards]
    local = rank_columns({k: np.concatenate([c[k] for c in per_file]) for k in per_file[0]})
    assert len(local["score"]) == 18  # batches per file, as `riskscreen screen` cuts them

    marker = tmp_path / "killed"
    parts = tmp_path / "parts"
    files = sorted([*good, bad], key=file_key)
    cols, summary = screen_with_ray(files, local_cache, model, None, cfg, parts, progress=False,
                                    actor_cls=crash_once_actor(marker), actors=2)
    assert marker.exists()  # an actor died mid-run; Ray Data restarted it and reran its batch
    assert [s.name for s in summary.failed] == ["DR_BAD_Copy/vehicle_tracks_000"]
    assert "RecordingError" in summary.failed[0].error
    ray_ranked = rank_columns(cols)
    assert list(ray_ranked) == list(local)
    for name in local:
        np.testing.assert_array_equal(ray_ranked[name], local[name], err_msg=name)  # exact, not close
    table = read_dataset(parts)
    keys = list(zip(table.column("recording").to_pylist(), table.column("start_frame").to_pylist(),
                    strict=True))
    assert len(keys) == len(set(keys)) == 18

    again_cols, again = screen_with_ray(files, local_cache, model, None, cfg, parts, progress=False)
    assert sorted(s.status for s in again.statuses) == ["failed", "reused", "reused"]
    for name in local:
        np.testing.assert_array_equal(rank_columns(again_cols)[name], local[name], err_msg=name)


def test_screen_cli_on_ray_writes_the_local_ranked_table(ray_session, corpus, local_cache, tiny_model,
                                                         tmp_path):
    import pyarrow.parquet as pq

    root, good, _ = corpus
    common = [*map(str, good), "--model", str(tiny_model), "--cache-dir", str(local_cache), "--batch-size",
              str(BATCH)]
    local = runner.invoke(app, ["screen", *common, "--out", str(tmp_path / "local.parquet")])
    assert local.exit_code == 0, local.output
    on_ray = runner.invoke(app, ["screen", *common, "--out", str(tmp_path / "ray.parquet"), "--engine",
                                 "ray"])
    assert on_ray.exit_code == 0, on_ray.output
    assert "screen (ray): 2 files, 2 done" in on_ray.output
    assert pq.read_table(tmp_path / "ray.parquet").equals(pq.read_table(tmp_path / "local.parquet"))
    assert (tmp_path / "ray_parts" / MANIFEST_NAME).is_file()
