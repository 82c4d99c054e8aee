"""`riskscreen screen` and `riskscreen report` end to end on a small synthetic recording."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from riskscreen.cli import app
from training import screening_metrics as sm
from training.conflicts import WindowTracks, label_window_reference
from training.screen import BASELINES, EVIDENCE, METHOD_LABELS, aggregate_risk, baseline_scores

runner = CliRunner()

HEADER = "track_id,frame_id,timestamp_ms,agent_type,x,y,vx,vy,psi_rad,length,width"
N_FRAMES = 200  # 20 s -> windows start at frames 1, 11, ..., 161 (17 windows)


def _write_recording(folder: Path) -> Path:
    """Leader at 10 m/s; a follower 14 m behind that speeds up by up to 4.5 m/s between 8 s and
    12 s (closing to a 0.5 m bumper gap, TTC about 1 s around 10 s); a car on a far parallel road;
    a standing pedestrian. Conflict windows: those whose future covers the closing."""
    t = np.arange(N_FRAMES) * 0.1
    bump = np.where((t >= 8) & (t <= 12), np.sin(np.pi * (t - 8) / 4) ** 2, 0.0)
    v2 = 10 + 4.5 * bump
    x2 = -14 + np.concatenate([[0.0], np.cumsum((v2[1:] + v2[:-1]) / 2 * 0.1)])
    tracks = {
        1: ("car", 10 * t, 0 * t, 10 + 0 * t, 0 * t, 0.0),
        2: ("car", x2, 0 * t, v2, 0 * t, 0.0),
        3: ("car", 150 - 8 * t, 40 + 0 * t, -8 + 0 * t, 0 * t, math.pi),
    }
    lines = [HEADER]
    for f in range(N_FRAMES):
        for tid, (kind, x, y, vx, vy, psi) in tracks.items():
            lines.append(f"{tid},{f + 1},{(f + 1) * 100},{kind},{x[f]:.4f},{y[f]:.4f},{vx[f]:.4f},"
                         f"{vy[f]:.4f},{psi:.5f},4.5,1.8")
        lines.append(f"4,{f + 1},{(f + 1) * 100},pedestrian/bicycle,60.0,-20.0,0.0,0.0,,,")
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / "vehicle_tracks_000.csv"
    path.write_text("\n".join(lines) + "\n")
    return path


@pytest.fixture(scope="module")
def tiny_model(tmp_path_factory) -> Path:
    from model.export import export_tiny_for_tests

    return Path(export_tiny_for_tests(tmp_path_factory.mktemp("model") / "tiny.onnx"))


@pytest.fixture(scope="module")
def screened(tmp_path_factory, tiny_model):
    root = tmp_path_factory.mktemp("screen")
    rec = _write_recording(root / "data" / "DR_TEST_Synthetic")
    out = root / "ranked.parquet"
    cache = root / "cache"
    result = runner.invoke(app, ["screen", str(rec), "--model", str(tiny_model), "--no-attn-model",
                                 str(tiny_model), "--cache-dir", str(cache), "--out", str(out),
                                 "--batch-size", "4"])
    assert result.exit_code == 0, result.output
    return root, out, cache, result.output


def test_screen_writes_a_ranked_table(screened):
    import pandas as pd

    from training.cache import iter_windows

    _, out, cache, output = screened
    df = pd.read_parquet(out)
    assert len(df) == 17 and "17 windows" in output
    for col in ("rank", "recording", "scenario", "start_frame", "n_agents", "score", "conflict_probability",
                "driver", "counterpart", "peak_t_s", "label", "min_ttc", "pet", "conflict_pair",
                "model_no_attn", *EVIDENCE, *BASELINES):
        assert col in df.columns
    # the fused score is the conflict probability; the explanation names real agents of the window
    np.testing.assert_allclose(df["score"], df["conflict_probability"], rtol=1e-12)
    assert set(df["driver"]) <= {"1", "2", "3", "4"} and set(df["counterpart"]) <= {"", "1", "2", "3", "4"}
    assert (df["rank"].to_numpy() == np.arange(1, 18)).all()
    assert np.all(np.diff(df["score"].to_numpy()) <= 0)
    assert np.isfinite(df["score"]).all()
    # the same model twice: the w/o-attn column must equal the main score
    np.testing.assert_allclose(df["model_no_attn"], df["score"], rtol=1e-12)
    # labels: recomputed from the cached windows with the loop reference
    windows = {w.start_frame: w for w in iter_windows(cache)}
    assert set(windows) == set(df["start_frame"])
    for _, row in df.iterrows():
        w = windows[row["start_frame"]]
        ref = label_window_reference(WindowTracks.from_window(w))
        assert bool(row["label"]) == ref.label
        assert row["n_agents"] == w.num_agents
        for col, value in baseline_scores(w.hist_labels).items():
            assert row[col] == pytest.approx(value) or (np.isinf(row[col]) and np.isinf(value))
    # the closing episode (about 9.3 s to 11.5 s) makes the windows whose future covers it positive
    positive_starts = sorted(df.loc[df["label"], "start_frame"])
    assert positive_starts == [61, 71, 81, 91, 101]
    assert set(df.loc[df["label"], "conflict_pair"]) == {"1|2"}


def test_fused_score_equals_decode_outputs_score(screened, tiny_model):
    import pandas as pd

    from model.features import decode_outputs
    from training.cache import iter_windows
    from training.screen import OnnxScreener, ScreenConfig

    _, out, cache, _ = screened
    df = pd.read_parquet(out).set_index("start_frame")
    windows = list(iter_windows(cache))[:5]
    scorer = OnnxScreener(tiny_model, ScreenConfig())
    frames, outputs = scorer.outputs([w.segment for w in windows])
    decoded = decode_outputs(frames, outputs, cfg=scorer.feature_cfg)
    for w, res in zip(windows, decoded, strict=True):
        assert df.loc[w.start_frame, "score"] == pytest.approx(res["score"], rel=1e-6)


def test_aggregations_on_constructed_risk():
    risk = np.array([[0.1, 0.5, 0.2], [0.3, 0.3, 0.3], [2.0, 0.0, 0.0], [9.0, 9.0, 9.0]])
    real = np.array([True, True, True, False])  # the last row is padding / not real
    ids = ["a", "b", "c", "d"]
    assert aggregate_risk(risk, real, ids, "max") == (2.0, "c")
    assert aggregate_risk(risk, real, ids, "mean")[0] == pytest.approx(risk[:3].mean())
    assert aggregate_risk(risk, real, ids, "topk-mean", top_k=2)[0] == pytest.approx((2.0 + 0.5) / 2)
    assert aggregate_risk(risk, real, ids, "topk-mean", top_k=10)[0] == pytest.approx((2.0 + 0.5 + 0.3) / 3)
    assert aggregate_risk(risk, np.zeros(4, bool), ids, "max") == (0.0, "")
    with pytest.raises(ValueError):
        aggregate_risk(risk, real, ids, "median")


def test_baseline_scores_invert_and_ignore_missing():
    labels = {"risk": np.array([1.0, np.nan, 3.0]), "ttc": np.array([np.inf, 0.5, np.nan]),
              "thw": np.array([np.inf, np.inf, np.inf]), "drac": np.array([np.nan, np.nan, np.nan]),
              "pet": np.array([0.0, 2.0, np.inf]), "podar": np.array([0.2, 0.1, 0.0])}
    s = baseline_scores(labels)
    assert s == {"physics_risk": 3.0, "inv_ttc": 2.0, "inv_thw": 0.0, "drac": 0.0, "inv_pet": math.inf,
                 "podar": 0.2}


def test_report_writes_table_and_figures(screened, tiny_model):
    import pandas as pd

    root, out, cache, _ = screened
    report = root / "report"
    result = runner.invoke(app, ["report", str(out), "--out", str(report), "--model", str(tiny_model),
                                 "--cache-dir", str(cache)])
    assert result.exit_code == 0, result.output
    for name in ("report.md", "roc_pr.png", "risk_by_scenario.png", "workload_recall.png", "examples.png"):
        assert (report / name).is_file() and (report / name).stat().st_size > 0, name
    text = (report / "report.md").read_text()
    df = pd.read_parquet(out)
    y = df["label"].to_numpy()
    for col, name in (("score", METHOD_LABELS["score"]), ("podar", "PODAR"), ("inv_ttc", "1/TTC"),
                      ("pred_conflict", METHOD_LABELS["pred_conflict"])):
        row = next(line for line in text.splitlines() if line.startswith(f"| {name} |"))
        cells = [c.strip() for c in row.strip("|").split("|")]
        assert float(cells[1]) == pytest.approx(sm.roc_auc(y, df[col]), abs=5e-4)
        assert float(cells[2]) == pytest.approx(sm.average_precision(y, df[col]), abs=5e-4)
        assert float(cells[3]) == pytest.approx(y.mean(), abs=5e-4)  # 17 windows < 100: all windows
    assert "windows: 17, positive" in text and "5 (29.41%)" in text


def test_report_without_model_skips_examples_with_a_message(screened):
    root, out, _, _ = screened
    report = root / "report_plain"
    result = runner.invoke(app, ["report", str(out), "--out", str(report)])
    assert result.exit_code == 0, result.output
    assert "examples.png skipped" in result.output
    assert (report / "report.md").is_file() and not (report / "examples.png").exists()


def test_screen_and_report_reject_bad_input(screened, tiny_model, tmp_path):
    root, out, cache, _ = screened
    rec = root / "data" / "DR_TEST_Synthetic" / "vehicle_tracks_000.csv"
    r = runner.invoke(app, ["screen", str(rec), "--model", str(tmp_path / "missing.onnx"),
                            "--out", str(tmp_path / "r.parquet")])
    assert r.exit_code == 2 and "does not exist" in r.output
    r = runner.invoke(app, ["screen", str(rec), "--model", str(tiny_model), "--aggregation", "median",
                            "--out", str(tmp_path / "r.parquet")])
    assert r.exit_code == 2 and "aggregation" in r.output
    split = tmp_path / "split.json"
    split.write_text(json.dumps({"train": [], "val": ["DR_OTHER/vehicle_tracks_009"]}))
    r = runner.invoke(app, ["screen", str(rec), "--model", str(tiny_model), "--cache-dir", str(cache),
                            "--split", str(split), "--out", str(tmp_path / "r.parquet")])
    assert r.exit_code == 2 and "split" in r.output
    not_parquet = tmp_path / "x.parquet"
    not_parquet.write_text("hello")
    r = runner.invoke(app, ["report", str(not_parquet), "--out", str(tmp_path / "rep")])
    assert r.exit_code == 2 and "not a Parquet file" in r.output


def test_screen_keeps_only_the_validation_split(screened, tiny_model, tmp_path):
    import pandas as pd

    root, _, cache, _ = screened
    rec = root / "data" / "DR_TEST_Synthetic" / "vehicle_tracks_000.csv"
    split = tmp_path / "split.json"
    split.write_text(json.dumps({"train": [], "val": ["DR_TEST_Synthetic/vehicle_tracks_000"]}))
    out = tmp_path / "val.parquet"
    r = runner.invoke(app, ["screen", str(rec), "--model", str(tiny_model), "--cache-dir", str(cache),
                            "--split", str(split), "--aggregation", "topk-mean", "--out", str(out),
                            "--report", str(tmp_path / "rep")])
    assert r.exit_code == 0, r.output
    df = pd.read_parquet(out)
    assert len(df) == 17 and set(df["recording"]) == {"DR_TEST_Synthetic/vehicle_tracks_000"}
    # --report runs the report in the same command, example figure included
    assert (tmp_path / "rep" / "report.md").is_file() and (tmp_path / "rep" / "examples.png").is_file()
    assert "aggregation: `topk-mean`" in (tmp_path / "rep" / "report.md").read_text()


def test_a_segment_the_feature_builder_rejects_scores_nan_and_the_rest_survive(screened, tiny_model):
    import copy

    from training.cache import iter_windows
    from training.screen import OnnxScreener, ScreenConfig

    _, _, cache, _ = screened
    windows = list(iter_windows(cache))[:3]
    bad = copy.deepcopy(windows[1].segment)
    bad.x[0, -1] = np.nan  # an observed NaN coordinate
    scorer = OnnxScreener(tiny_model, ScreenConfig())
    good = scorer.score([w.segment for w in windows])
    mixed = scorer.score([windows[0].segment, bad, windows[2].segment])
    assert scorer.rejected == 1
    assert math.isnan(mixed[1]["score"]) and mixed[1]["driver"] == ""
    for k in (0, 2):
        assert mixed[k]["score"] == pytest.approx(good[k]["score"])
        assert mixed[k]["driver"] == good[k]["driver"]


def test_parallel_screening_writes_the_same_table(tmp_path, tiny_model):
    """Two recording files scored in two worker processes, each file cut into parts, give exactly
    the single-process table."""
    import pandas as pd

    data = tmp_path / "data"
    _write_recording(data / "DR_TEST_Synthetic")
    _write_recording(data / "DR_TEST_Other")
    tables = []
    for workers in ("1", "2"):  # batches of 4: with 2 workers each shard is cut into 4 parts
        out = tmp_path / f"ranked_{workers}.parquet"
        r = runner.invoke(app, ["screen", str(data), "--model", str(tiny_model), "--cache-dir",
                                str(tmp_path / "cache"), "--out", str(out), "-j", workers,
                                "--batch-size", "4"])
        assert r.exit_code == 0, r.output
        tables.append(pd.read_parquet(out))
    assert len(tables[0]) == 34
    pd.testing.assert_frame_equal(tables[0], tables[1])
    assert not list(tmp_path.glob(".*partial*"))  # the streaming part file is gone


def test_versus_best_baseline_picks_the_best_per_metric_and_applies_the_bar():
    from training.report import versus_best_baseline

    def summary(auc, ap, p100):
        return sm.ScreeningSummary(auc=auc, ap=ap, precision_at={100: p100}, workload=0.5, recall_target=0.8,
                                   n_windows=1000, n_positive=50)

    summaries = {"score": summary(0.80, 0.30, 0.40), "inv_ttc": summary(0.74, 0.13, 0.20),
                 "podar": summary(0.76, 0.10, 0.45)}
    rows = {line.split("|")[1].strip(): [c.strip() for c in line.strip("|").split("|")]
            for line in versus_best_baseline(summaries, {}) if line.startswith("| ") and "---" not in line}
    assert rows["AUC"][2:] == ["PODAR 0.760", "best + 0.05 = 0.810", "not met"]  # 0.80 < 0.81
    assert rows["AP"][2:] == ["1/TTC 0.130", "1.5 x best = 0.195", "met"]
    assert rows["P@100"][2:] == ["PODAR 0.450", "best = 0.450", "not met"]
    assert versus_best_baseline({"score": summaries["score"]}, {}) == []  # no baseline screened


def test_batch_order_groups_shapes_and_changes_no_score(tiny_model):
    """Windows batched by shape (`in_batch_order`) pad fewer agent rows than in file order and score
    the same within float rounding (padding is masked), each window keeping its own row."""
    from synthetic_windows import synthetic_windows

    from training.screen import EVIDENCE, OnnxScreener, ScreenConfig, in_batch_order, screen_windows

    windows = [w for w in synthetic_windows(40, seed=3) if w.num_agents >= 2]
    counts = [w.num_agents for w in windows]
    assert len(set(counts)) > 1  # the check needs windows of different sizes
    cfg = ScreenConfig(batch_size=4)
    scorer = OnnxScreener(tiny_model, cfg)
    ordered = in_batch_order(windows)
    assert sorted(map(id, ordered)) == sorted(map(id, windows))
    assert [w.num_agents for w in ordered] == sorted(counts)

    def padded_rows(ws):
        return sum(len(b) * max(w.num_agents for w in b) for b in (ws[i:i + 4] for i in range(0, len(ws), 4)))

    assert padded_rows(ordered) < padded_rows(windows)
    plain = screen_windows(windows, scorer, cfg=cfg)
    grouped = screen_windows(ordered, scorer, cfg=cfg)
    position = {id(w): i for i, w in enumerate(ordered)}
    rows = [position[id(w)] for w in windows]  # screen_windows keeps its input order
    for name in ("score", "conflict_probability", *EVIDENCE):
        np.testing.assert_allclose(grouped[name][rows], plain[name], rtol=1e-6, atol=1e-7, err_msg=name)
    assert list(grouped["label"][rows]) == list(plain["label"])


@pytest.mark.parametrize("workers, batch, sizes", [(2, 4, [17, 17, 3, 0]), (2, 32, [300, 297, 137, 40, 1]),
                                                   (1, 32, [300, 137]), (4, 8, [1000, 9, 8])])
def test_plan_parts_cuts_whole_batches_that_cover_every_window_once(workers, batch, sizes):
    import itertools

    from training.screen import batch_bounds, plan_parts

    rng = np.random.default_rng(len(sizes))
    shards = [(f"s{k}.npz", n) for k, n in enumerate(sizes)]
    parts = plan_parts(shards, workers, batch)
    assert [p.windows for p in parts] == sorted((p.windows for p in parts), reverse=True)  # largest first
    for shard, n in shards:
        counts = np.sort(rng.integers(1, 12, n))  # agent counts, in batching order
        bounds = batch_bounds(counts, batch)
        whole = {tuple(range(lo, hi)) for lo, hi in itertools.pairwise(bounds)}
        mine = [p for p in parts if p.shard == shard]
        assert sum(p.windows for p in mine) == n  # the progress bar's plan
        positions = [p.positions(bounds) for p in mine]
        assert sorted(np.concatenate(positions).tolist()) == list(range(n))  # each window once
        for q in positions:  # a part's windows, cut again as screen_windows cuts them: the shard's batches
            again = batch_bounds(counts[q], batch)
            assert all(tuple(q[lo:hi].tolist()) in whole for lo, hi in itertools.pairwise(again))
        if workers == 1:
            assert len(mine) == 1
    if workers > 1 and sum(sizes) >= 4 * workers * batch:
        assert len(parts) >= 2 * workers  # enough parts for the workers to finish together


def test_batch_bounds_end_batches_where_the_agent_count_changes_once_half_full():
    import itertools

    from training.screen import batch_bounds

    assert batch_bounds([1, 1, 1, 2, 2, 2, 2, 2, 3], 4).tolist() == [0, 3, 7, 9]
    assert batch_bounds([5, 6, 7, 8], 4).tolist() == [0, 2, 4]  # a batch is cut early only once 2 (half) full
    assert batch_bounds([], 32).tolist() == [0]
    assert batch_bounds([3] * 70, 32).tolist() == [0, 32, 64, 70]  # one agent count: fixed batches
    counts = np.sort(np.random.default_rng(0).integers(1, 18, 400))
    bounds = batch_bounds(counts, 32)
    sizes = np.diff(bounds)
    assert sizes.max() <= 32 and sizes.sum() == 400
    for lo, hi in itertools.pairwise(bounds):
        changes = np.flatnonzero(np.diff(counts[lo:hi])) + 1  # where the count changes inside the batch
        assert (changes < 16).all()  # only before the batch was half full

    def padding(b):
        return sum(int((hi - lo) * counts[lo:hi].max() - counts[lo:hi].sum())
                   for lo, hi in itertools.pairwise(b))

    assert padding(bounds) < padding(np.r_[np.arange(0, 400, 32), 400])  # fewer padded agent rows


def test_arrow_columns_round_trip_without_pandas():
    """The ranked table's columns go to Arrow and back exactly (strings with non-ASCII letters,
    NaN and inf floats, booleans, large ints, empty columns), in a process without pandas."""
    import subprocess
    import sys

    code = """
import sys
import numpy as np
import pyarrow as pa
from training.screen import arrow_column, numpy_column
cols = {"s": (np.array(["a", "", "Zürich|Straße", "x" * 300], dtype=object), pa.string()),
        "f": (np.array([0.5, np.nan, -np.inf, 1e300]), pa.float64()),
        "b": (np.array([True, False, False, True, True, False, True, True, True]), pa.bool_()),
        "i": (np.array([2**62, -1, 0, 7]), pa.int64()),
        "e": (np.zeros(0), pa.float64())}
for name, (values, kind) in cols.items():
    table = pa.table({name: arrow_column(values, kind)})
    assert table.column(name).to_pylist() == values.tolist() or name == "f", name
    back = numpy_column(table, name)
    assert back.tolist() == values.tolist() or name == "f", name
    if name == "f":
        np.testing.assert_array_equal(back, values)
assert "pandas" not in sys.modules
print("ok")
"""
    root = Path(__file__).resolve().parents[1]
    res = subprocess.run([sys.executable, "-c", code], cwd=root, capture_output=True, text=True)
    assert res.returncode == 0 and res.stdout.strip() == "ok", res.stderr
