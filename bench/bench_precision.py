"""Accuracy and CPU speed of the bundled model at fp32, fp16 and int8 on held-out recordings.

    python bench/bench_precision.py [--model M.onnx] [--files 21] [--repeats 3] [-j 2]

Held-out = the recording files of the data folder that are not in the model's
`training_recordings` metadata (for the bundled model: evaluation 1's 21 test files). Their window
shards are built or reused in --cache-dir. For each precision (`model.precision.convert`) it
prints the screening AUC / AP / P@100 of the fused score against the FLUID conflict labels,
minJointADE / FDE against the ground-truth futures, their relative change against fp32 (the
issue's bar: within 1%), and onnxruntime's CPU ms per window at batch 32 on one thread (median
of --repeats passes over the same batches, the precisions alternating pass by pass).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
DEFAULT_DATA = ROOT.parent / "shared/data/interaction/recorded_trackfiles"


def held_out_files(data: Path, training: set[str]) -> list[Path]:
    from risk_labels.recordings import find_recording_files, recording_name

    return [f for f in sorted(find_recording_files(data)) if recording_name(f)[0] not in training]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("data", nargs="?", type=Path, default=DEFAULT_DATA)
    ap.add_argument("--model", type=Path, default=ROOT / "model/bundled/riskscreen-small.onnx")
    ap.add_argument("--files", type=int, default=0, help="at most this many held-out files (0 = all)")
    ap.add_argument("--cache-dir", type=Path, default=ROOT / ".cache/windows")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("-j", "--workers", type=int, default=2, help="processes building missing shards")
    args = ap.parse_args()

    import numpy as np

    from model.features import build_features
    from model.onnx_io import open_model
    from model.precision import PRECISIONS, convert
    from training.evaluate import evaluate, onnx_predictor
    from training.screen import OnnxScreener, ScreenConfig, in_batch_order, iter_shard_windows, screen_windows
    from training.screening_metrics import average_precision, precision_at_k, roc_auc

    base = open_model(args.model, threads=1)
    files = held_out_files(args.data, base.training_recordings)
    if args.files:
        files = files[: args.files]
    if not files:
        raise SystemExit("no held-out recording files (every file is in the model's training_recordings)")
    from training.screen import window_shards

    shards = window_shards(files, args.cache_dir, base.feature_config, workers=args.workers)
    windows = in_batch_order(list(iter_shard_windows(shards)))
    print(f"{args.model.name}: {len(files)} held-out files, {len(windows)} windows")
    tmp = Path(tempfile.mkdtemp(prefix="bench_precision_"))
    paths = {p: convert(args.model, tmp / f"model_{p}.onnx", p) for p in PRECISIONS}
    cfg = ScreenConfig(batch_size=32, threads=1)
    rows = {}
    for p, path in paths.items():
        scorer = OnnxScreener(path, cfg)
        cols = screen_windows(windows, scorer, cfg=cfg)
        y, s = cols["label"].astype(bool), cols["score"]
        traj = evaluate(onnx_predictor(path, threads=1), windows, base.feature_config, progress=False)
        overall = traj["model"]["overall"]
        rows[p] = {"auc": roc_auc(y, s), "ap": average_precision(y, s), "p100": precision_at_k(y, s, 100),
                   "ade": overall["minJointADE"], "fde": overall["minJointFDE"], "scorer": scorer}
    batches = [windows[i:i + 32] for i in range(0, len(windows), 32)][:24]
    feeds = []
    for b in batches:
        fb, _ = build_features([w.segment for w in b], base.feature_config)
        a = fb.as_dict()
        feeds.append((len(b), {n: a[n] for n in rows["fp32"]["scorer"].input_names}))
    times: dict[str, list[float]] = {p: [] for p in PRECISIONS}
    for _ in range(args.repeats):
        for p in PRECISIONS:
            sess = rows[p]["scorer"].session
            c0 = time.process_time()
            for _, feed in feeds:
                sess.run(None, feed)
            times[p].append(1000 * (time.process_time() - c0) / sum(n for n, _ in feeds))
    ref = rows["fp32"]
    print("| precision | AUC | AP | P@100 | minJointADE m | minJointFDE m | worst change vs fp32 | "
          "onnxruntime CPU ms/window | vs fp32 |")
    print("|---|---|---|---|---|---|---|---|---|")
    t32 = statistics.median(times["fp32"])
    for p in PRECISIONS:
        r = rows[p]
        change = max(abs(r[k] / ref[k] - 1.0) for k in ("auc", "ap", "ade", "fde") if ref[k])
        t = statistics.median(times[p])
        print(f"| {p} | {r['auc']:.4f} | {r['ap']:.4f} | {r['p100']:.2f} | {r['ade']:.4f} | {r['fde']:.4f} | "
              f"{100 * change:.2f}% {'(within 1%)' if change <= 0.01 else '(over 1%)'} | {t:.2f} | "
              f"{t / t32:.2f} |")
    print(f"(labels: {int(np.sum(y))} conflict windows of {len(y)})")


if __name__ == "__main__":
    main()
