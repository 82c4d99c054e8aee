"""onnxruntime session options for the bundled model: graph optimisation level and intra-op
threads, on real windows, same run.

    python bench/bench_session_options.py [--model M.onnx] [--repeats 7] [--batches 6]

Real windows of one shard (--shard, default the Roundabout_EP shard in .cache/windows, built by
`riskscreen screen` or `build-cache`), sorted by shape and cut into batches of 32 (and single
windows for batch 1), features built once. Every (level, threads) session runs the same inputs,
the sessions alternating repeat by repeat; prints the median wall ms per window and the ratio
against the default the service and `screen` use (level all; 1 thread per worker process).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", type=Path, default=ROOT / "model/bundled/riskscreen-small.onnx")
    ap.add_argument("--shard", type=Path,
                    default=ROOT / ".cache/windows/DR_USA_Roundabout_EP__vehicle_tracks_000.npz")
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--batches", type=int, default=4, help="batches of 32 per repeat")
    args = ap.parse_args()

    from model.features import build_features
    from model.onnx_io import create_session, open_model
    from training.cache import load_shard
    from training.screen import in_batch_order

    if not args.shard.is_file():
        raise SystemExit(f"{args.shard}: no such shard (run `riskscreen screen` on its recording first)")
    fcfg = open_model(args.model, threads=1).feature_config
    windows = in_batch_order(load_shard(args.shard))[: 32 * args.batches]

    def feed(ws):
        fb, _ = build_features([w.segment for w in ws], fcfg)
        a = fb.as_dict()
        return len(ws), a

    big = [feed(windows[i:i + 32]) for i in range(0, len(windows), 32)]
    one = [feed([w]) for w in windows[:: max(1, len(windows) // 16)][:16]]
    combos = [(level, threads) for level in ("basic", "extended", "all") for threads in (1, 2)]
    sessions = {c: create_session(args.model, threads=c[1], inter_op_threads=1, optimization=c[0],
                                  session_config={"session.intra_op.allow_spinning": "0"}) for c in combos}
    names = [i.name for i in sessions[combos[0]].get_inputs()]
    big, one = ([(n, {k: a[k] for k in names}) for n, a in feeds] for feeds in (big, one))  # filtered once
    times: dict[tuple, dict[str, list[float]]] = {c: {"32": [], "1": []} for c in combos}
    for s in sessions.values():  # warm-up: plan every shape once
        for _, a in big + one:
            s.run(None, a)
    for _ in range(args.repeats):
        for c, s in sessions.items():
            for key, feeds in (("32", big), ("1", one)):
                t0 = time.perf_counter()
                for _, a in feeds:
                    s.run(None, a)
                times[c][key].append(1000 * (time.perf_counter() - t0) / sum(n for n, _ in feeds))
    ref = {k: statistics.median(times[("all", 1)][k]) for k in ("32", "1")}
    print(f"{args.model.name}, {len(windows)} windows of {args.shard.name}; median of {args.repeats}")
    print("| graph optimisation | intra-op threads | ms/window, batch 32 | vs default | "
          "ms/window, batch 1 | vs default |")
    print("|---|---|---|---|---|---|")
    for c in combos:
        m32, m1 = (statistics.median(times[c][k]) for k in ("32", "1"))
        print(f"| {c[0]} | {c[1]} | {m32:.2f} | {m32 / ref['32']:.2f} | {m1:.2f} | {m1 / ref['1']:.2f} |")


if __name__ == "__main__":
    main()
