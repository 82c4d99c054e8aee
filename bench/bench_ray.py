"""Throughput of `--engine ray` against the local path, with 1 and 2 CPUs, on real recordings.

    python bench/bench_ray.py [--files 4] [--repeats 3] [--cpus 1 2]

Stages: label (agent-frames/s), build-cache from a labels table (windows/s), screen with the
bundled model (windows/s). Local references are measured in the same run: label and build-cache
with 1 and 2 worker processes, screen in one process (its scoring is single-process). Each Ray
figure is the median of --repeats runs on a fresh output folder, with Ray already started
(start-up is printed apart); a run includes Ray's per-run costs (task dispatch, actor start and
model load for screen). Then a projection for 1,000 hours of traffic on N nodes from the measured
per-CPU rates. Figures only: nothing here asserts a time.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

DATA = REPO.parent / "shared" / "data" / "interaction" / "recorded_trackfiles"
MODEL = REPO / "model" / "bundled" / "riskscreen-small.onnx"
# 1,000 h of 10 Hz traffic with ~30 agents (issue 11): agent-frames and windows (one per second).
HOURS_WORK = {"label": 1.1e9, "build-cache": 3.6e6, "screen": 3.6e6}


def timed(fn, repeats: int) -> tuple[float, object]:
    """(median seconds, last result) of `repeats` calls of fn(k)."""
    times, out = [], None
    for k in range(repeats):
        t0 = time.perf_counter()
        out = fn(k)
        times.append(time.perf_counter() - t0)
    return statistics.median(times), out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", type=Path, default=DATA)
    ap.add_argument("--files", type=int, default=4, help="the N smallest recording files")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--cpus", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--model", type=Path, default=MODEL)
    ap.add_argument("--node-cpus", type=int, default=16, help="CPUs per node in the projection")
    args = ap.parse_args()

    import ray

    from risk_labels.pipeline import label_files
    from risk_labels.ray_engine import label_with_ray, quiet_ray_data
    from training.cache import build_cache
    from training.ray_stages import build_cache_with_ray, screen_with_ray
    from training.screen import OnnxScreener, ScreenConfig, iter_shard_windows, screen_windows, window_shards

    files = sorted((p for p in args.data.rglob("*.csv.gz")), key=lambda p: p.stat().st_size)[: args.files]
    files = sorted(files)
    tmp = Path(tempfile.mkdtemp(prefix="bench-ray-"))
    labels = tmp / "labels.parquet"
    cache = tmp / "cache"
    cfg = ScreenConfig()
    model = OnnxScreener(args.model, cfg)
    rows: dict[str, dict[str, float]] = {"label": {}, "build-cache": {}, "screen": {}}
    counts: dict[str, int] = {}

    for j in (1, 2):
        s, summary = timed(lambda k, j=j: label_files(files, tmp / f"l{j}-{k}.parquet", workers=j),
                           args.repeats)
        counts["label"] = summary.rows
        rows["label"][f"local {j} proc"] = summary.rows / s
    label_files(files, labels)
    for j in (1, 2):
        s, res = timed(lambda k, j=j: build_cache(files, tmp / f"c{j}-{k}", labels_parquet=labels, workers=j,
                                                  force=True, progress=False), args.repeats)
        counts["build-cache"] = sum(r.windows for r in res)
        rows["build-cache"][f"local {j} proc"] = counts["build-cache"] / s
    build_cache(files, cache, labels_parquet=labels, progress=False)
    shards = window_shards(files, cache, model.feature_cfg, progress=False)
    s, cols = timed(lambda k: screen_windows(iter_shard_windows(shards), model, cfg=cfg),
                    args.repeats)
    counts["screen"] = len(cols["score"])
    rows["screen"]["local 1 proc"] = counts["screen"] / s

    startup = {}
    for c in args.cpus:
        t0 = time.perf_counter()
        ray.init(num_cpus=c, include_dashboard=False, log_to_driver=False)
        quiet_ray_data()
        startup[c] = time.perf_counter() - t0
        s, _ = timed(lambda k, c=c: label_with_ray(files, tmp / f"rl{c}-{k}", progress=False), args.repeats)
        rows["label"][f"ray {c} CPU"] = counts["label"] / s
        s, _ = timed(lambda k, c=c: build_cache_with_ray(files, tmp / f"rc{c}-{k}", labels_parquet=labels,
                                                         force=True, progress=False), args.repeats)
        rows["build-cache"][f"ray {c} CPU"] = counts["build-cache"] / s
        s, _ = timed(lambda k, c=c: screen_with_ray(files, cache, model, None, cfg, tmp / f"rs{c}-{k}",
                                                    actors=c, progress=False), args.repeats)
        rows["screen"][f"ray {c} CPU"] = counts["screen"] / s
        ray.shutdown()

    cols_order = ["local 1 proc", "local 2 proc"] + [f"ray {c} CPU" for c in args.cpus]
    print(f"\n{len(files)} files ({', '.join(f.parent.name + '/' + f.name for f in files)}); "
          f"{counts['label']:,} agent-frames, {counts['build-cache']:,} windows; "
          f"median of {args.repeats}; Ray start-up: "
          + ", ".join(f"{c} CPU {s:.1f} s" for c, s in startup.items()))
    print("\n| stage | unit | " + " | ".join(cols_order) + " | " +
          " | ".join(f"ray {c} CPU / local 1" for c in args.cpus) + " |")
    print("|---" * (2 + len(cols_order) + len(args.cpus)) + "|")
    for stage, r in rows.items():
        unit = "agent-frames/s" if stage == "label" else "windows/s"
        cells = [f"{r[c]:,.0f}" if c in r else "-" for c in cols_order]
        ratios = [f"{r[f'ray {c} CPU'] / r['local 1 proc']:.2f}" for c in args.cpus]
        print(f"| {stage} | {unit} | " + " | ".join(cells) + " | " + " | ".join(ratios) + " |")

    best = max(args.cpus)
    print(f"\nProjection, 1,000 h of traffic ({HOURS_WORK['label']:.2g} agent-frames, "
          f"{HOURS_WORK['screen']:.2g} windows), {args.node_cpus} CPUs per node, at the measured Ray rate "
          f"per CPU with {best} CPUs (scaling beyond that assumed linear):")
    per_cpu = {st: rows[st][f"ray {best} CPU"] / best for st in rows}
    print("\n| nodes | CPUs | label (h) | build-cache (h) | screen (h) | total (h) |")
    print("|---|---|---|---|---|---|")
    for n in (1, 4, 16, 64):
        cpus = n * args.node_cpus
        hours = {st: HOURS_WORK[st] / (per_cpu[st] * cpus) / 3600 for st in rows}
        print(f"| {n} | {cpus} | {hours['label']:.2f} | {hours['build-cache']:.2f} | {hours['screen']:.2f} | "
              f"{sum(hours.values()):.2f} |")
    cpu_hours = {st: HOURS_WORK[st] / per_cpu[st] / 3600 for st in rows}
    print("\nCPU-hours at that rate: " + ", ".join(f"{st} {h:.0f}" for st, h in cpu_hours.items())
          + f" (total {sum(cpu_hours.values()):.0f})")
    print(f"(outputs left in {tmp})")


if __name__ == "__main__":
    main()
