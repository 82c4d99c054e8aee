"""Where a screened window's CPU goes: features, onnxruntime, decoding, the ground-truth label and
the baselines, per window, in one process and one thread (what one `screen` worker does).

    python bench/profile_screen.py                      # first shard in .cache/windows, bundled model
    python bench/profile_screen.py --shard .cache/windows/X.npz --model M.onnx --windows 256

Prints the mean CPU milliseconds per window of each stage (process CPU time; best of
`--repeats` passes over the same windows, so less disturbed by other load than one pass). The
windows are batched as `screen` batches them (shape order), or in file order with --file-order.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--shard", type=Path, help="window shard (default: the first in --cache-dir)")
    ap.add_argument("--cache-dir", type=Path, default=ROOT / ".cache/windows")
    ap.add_argument("--model", type=Path, default=ROOT / "model/bundled/riskscreen-small.onnx")
    ap.add_argument("--windows", type=int, default=256)
    ap.add_argument("--batch-size", type=int, default=32)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--file-order", action="store_true",
                    help="batch the windows in file order instead of screen's shape order")
    args = ap.parse_args()

    from model.features import build_features, decode_outputs
    from training.cache import load_shard
    from training.screen import OnnxScreener, ScreenConfig, baseline_scores, in_batch_order

    shard = args.shard or sorted(args.cache_dir.glob("*.npz"))[0]
    windows = list(load_shard(shard))[: args.windows]
    if not args.file_order:
        windows = in_batch_order(windows)  # as `screen` batches a shard
    cfg = ScreenConfig(batch_size=args.batch_size, threads=1)
    model = OnnxScreener(args.model, cfg)
    batches = [windows[i:i + args.batch_size] for i in range(0, len(windows), args.batch_size)]
    best: dict[str, float] = {}
    for _ in range(args.repeats):
        spent: dict[str, float] = {}

        def timed(name, fn, *a, spent=spent):
            t0 = time.process_time()
            out = fn(*a)
            spent[name] = spent.get(name, 0.0) + time.process_time() - t0
            return out

        for batch in batches:
            segs = [w.segment for w in batch]
            feats, frames = timed("features", build_features, segs, model.feature_cfg)
            arrays = feats.as_dict()
            values = timed("onnxruntime", model.session.run, model.output_names,
                           {n: arrays[n] for n in model.input_names})
            out = dict(zip(model.output_names, values, strict=True))
            res = timed("decode", lambda out=out, frames=frames: decode_outputs(
                frames, out, top_k=1, cfg=model.feature_cfg, combiner=model.combiner))
            timed("columns", lambda res=res: [model.columns(r) for r in res])
            timed("ground-truth label", lambda b=batch: [w.conflict_result(cfg.conflicts) for w in b])
            timed("baselines", lambda b=batch: [baseline_scores(w.hist_labels) for w in b])
        for k, v in spent.items():
            best[k] = min(best.get(k, float("inf")), v)
    n = len(windows)
    agents = sum(w.num_agents for w in windows) / n
    print(f"{n} windows of {shard.name} (mean {agents:.1f} agents), batch {args.batch_size}, "
          f"{args.model.name}")
    total = sum(best.values())
    for k, v in best.items():
        print(f"  {k:<20} {1000 * v / n:7.2f} ms/window  ({100 * v / total:4.1f} %)")
    print(f"  {'total':<20} {1000 * total / n:7.2f} ms/window")


if __name__ == "__main__":
    main()
