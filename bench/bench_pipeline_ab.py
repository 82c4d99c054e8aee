"""The model thread's work per segment, this checkout against another tree, in the same run: CPU
ms per segment of feature building, onnxruntime and decoding at several batch sizes; prints
figures, asserts nothing.

    git worktree add /tmp/rs-base <commit>
    python bench/bench_pipeline_ab.py --reference-src /tmp/rs-base [--model M.onnx] [--batches 1,2,8,32]

Each tree runs in its own process (`--worker`, started with that tree first on the path) on the
same real segments: prepared as the server prepares them (validation), then grouped by agent
bucket and cut into batches as the batcher cuts them, and scored as `ModelRuntime.score` scores
them, with a CPU timer (`time.process_time`, so onnxruntime's threads count) around each stage.
The two processes take turns, repeat by repeat, and the table gives medians over `--repeats`,
so a change in the machine's speed falls on both alike. Without `--reference-src` it measures
this checkout alone.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
STAGES = ("features", "onnxruntime", "decode")


def worker(args: argparse.Namespace) -> None:
    """In a tree's own process: every batch size once, `--passes` times over the batches; prints
    one JSON line {batch: {stage: CPU ms per segment}}."""
    import bench_service  # puts this checkout on the path: the measured tree goes before it

    tree = Path.cwd().resolve()
    sys.path[:0] = [str(tree), str(REPO / "tests")]
    from service_support import real_segments

    import model.features
    from model.features import build_features, decode_outputs
    from service.runtime import pad_batch, pick_bucket

    if tree not in Path(model.features.__file__).resolve().parents:
        raise SystemExit(f"worker imported {model.features.__file__}, not the tree {tree}")

    segments = real_segments(Path(args.recording), args.segments)
    if args.one_segment:
        segments = [bench_service.median_segment(segments)] * len(segments)
    ref = bench_service.Reference(Path(args.model), segments, bench_service.server_buckets(64),
                                  intra_op_threads=args.threads)
    rt, core = ref.rt, ref.core
    out: dict[str, dict[str, float]] = {}
    for batch in (int(b) for b in args.batches.split(",")):
        groups = ref.groups(batch)
        for g in groups[:2]:  # shapes and compiled loops warm
            rt.score(g, core.top_k)
        spent = dict.fromkeys(STAGES, 0.0)
        done = 0
        for _ in range(args.passes):
            for g in groups:
                c0 = time.process_time()
                fb, frames = build_features(g, rt.feature_config)
                n = pick_bucket(fb["agent_mask"].shape[1], rt.buckets.agents)
                m = pick_bucket(fb["map_mask"].shape[1], rt.buckets.polylines)
                feeds = pad_batch(fb, pick_bucket(len(g), rt.buckets.batch), n, m)
                c1 = time.process_time()
                outputs = rt.run(feeds)
                c2 = time.process_time()
                for f in frames:
                    f.padded_agents, f.padded_polylines = n, m
                decode_outputs(frames, {k: v[: len(g)] for k, v in outputs.items()}, top_k=core.top_k,
                               cfg=rt.feature_config, combiner=rt.combiner)
                c3 = time.process_time()
                for stage, dt in zip(STAGES, (c1 - c0, c2 - c1, c3 - c2), strict=True):
                    spent[stage] += dt
                done += len(g)
        out[str(batch)] = {stage: 1000.0 * s / done for stage, s in spent.items()}
    print(json.dumps(out), flush=True)


def _run_tree(tree: Path, args: argparse.Namespace) -> dict:
    env = dict(os.environ, PYTHONPATH=f"{tree}{os.pathsep}{HERE}")
    cmd = [sys.executable, str(Path(__file__).resolve()), "--worker", "--model", args.model,
           "--recording", args.recording, "--segments", str(args.segments), "--batches", args.batches,
           "--passes", str(args.passes), "--threads", str(args.threads)] + (
               ["--one-segment"] if args.one_segment else [])
    done = subprocess.run(cmd, cwd=tree, env=env, capture_output=True, text=True, check=False)
    if done.returncode != 0:
        raise SystemExit(f"{tree}: worker failed\n{done.stderr[-3000:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--reference-src", type=Path, help="the other tree (a git worktree)")
    ap.add_argument("--model", help="ONNX model (default: the tiny untrained test network)")
    ap.add_argument("--recording", default=None)
    ap.add_argument("--segments", type=int, default=64)
    ap.add_argument("--one-segment", action="store_true",
                    help="the median-sized segment only, as bench_service's native loads send")
    ap.add_argument("--batches", default="1,2,8,32", help="batch sizes (segments per model call)")
    ap.add_argument("--passes", type=int, default=3, help="passes over the batches per measurement")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--threads", type=int, default=-1,
                    help="onnxruntime intra-op threads in both trees (default: what a one-worker server "
                         "of this checkout uses, service.config.default_intra_op_threads)")
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    sys.path.insert(0, str(HERE))
    import bench_service

    args.recording = args.recording or str(bench_service.DEFAULT_RECORDING)
    if args.worker:
        return worker(args)
    args.model = str(Path(args.model).resolve() if args.model else bench_service.pick_tiny())
    if args.threads < 0:  # this checkout's rule, passed down so that both trees run the same
        args.threads = bench_service.server_threads()
    trees = {"this checkout": REPO}
    if args.reference_src is not None:
        trees = {"reference": args.reference_src.resolve(), **trees}
    print(f"model {Path(args.model).name}, {args.segments} real segments of {Path(args.recording).name}"
          f"{' (the median one)' if args.one_segment else ''}, onnxruntime threads {args.threads}, "
          f"{args.repeats} repeats; start "
          f"{time.strftime('%H:%M:%S')}", flush=True)
    runs: dict[str, list[dict]] = {name: [] for name in trees}
    for r in range(args.repeats):
        order = list(trees) if r % 2 == 0 else list(trees)[::-1]
        for name in order:
            runs[name].append(_run_tree(trees[name], args))
        print(f"  repeat {r + 1} of {args.repeats} done {time.strftime('%H:%M:%S')}", flush=True)
    print("\n| batch | tree | features | onnxruntime | decode | features + decode | vs reference |")
    print("|---|---|---|---|---|---|---|")
    for batch in args.batches.split(","):
        base = None
        for name in trees:
            med = {s: statistics.median(run[batch][s] for run in runs[name]) for s in STAGES}
            glue = med["features"] + med["decode"]
            base = glue if base is None else base
            print(f"| {batch} | {name} | {med['features']:.3f} | {med['onnxruntime']:.3f} "
                  f"| {med['decode']:.3f} | {glue:.3f} | {glue / base:.2f} |")
    print("\nCPU ms per segment, medians over the repeats.")


if __name__ == "__main__":
    main()
