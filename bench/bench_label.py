"""Benchmark `riskscreen label` on one real recording; prints figures, asserts nothing.

    python bench/bench_label.py [--recording PATH] [--runs 3] [--ref-frames 30]

Prints agent-frames per second per metric (median of --runs full passes over the recording,
through `label_recording`, so batching and curvature are included), the speed-up of the
vectorised kernels over their reference loops on the same frames in the same run (per
agent-frame), and the projected wall time of labelling the corpus on --workers processes.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from risk_labels.config import RiskLabelConfig  # noqa: E402
from risk_labels.pipeline import METRIC_NAMES, _curvature, label_recording  # noqa: E402
from risk_labels.recordings import load_recording, states_at_frames  # noqa: E402

DATA = Path(os.environ.get("RISKSCREEN_DATA", REPO.parent / "shared" / "data" / "interaction"))
DEFAULT_RECORDING = DATA / "recorded_trackfiles" / "DR_USA_Intersection_GL" / "vehicle_tracks_000.csv.gz"


def median_time(fn, runs: int) -> float:
    times = []
    for _ in range(runs):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def reference_pairs():
    """(name, fast, reference) kernels that have a reference loop, taking (states, cfg)."""
    pairs = []
    try:
        from risk_labels import integrated, podar, reference
    except ImportError as exc:
        print(f"references not available: {exc}")
        return pairs
    pairs.append(("risk", integrated.integrated_risk, reference.integrated_risk_reference))
    pairs.append(
        ("podar", lambda s, c: podar.podar(s, c.podar), lambda s, c: reference.podar_reference(s, c.podar))
    )
    return pairs


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--recording", type=Path, default=DEFAULT_RECORDING)
    ap.add_argument("--runs", type=int, default=3, help="timed repetitions (median reported)")
    ap.add_argument(
        "--ref-frames", type=int, default=30, help="frames (spread over the file) for the reference loops"
    )
    ap.add_argument("--ref-runs", type=int, default=3)
    ap.add_argument("--metrics", default=",".join(METRIC_NAMES))
    ap.add_argument("--workers", type=int, default=2, help="workers assumed for the corpus projection")
    ap.add_argument("--corpus-agent-frames", type=float, default=3.9e6)
    args = ap.parse_args()
    if not args.recording.is_file():
        sys.exit(f"recording {args.recording} not found (set RISKSCREEN_DATA)")

    cfg = RiskLabelConfig()
    load_s = median_time(lambda: load_recording(args.recording), args.runs)
    rec = load_recording(args.recording)
    n = int(rec.valid.sum())
    print(f"recording {rec.name}: {rec.num_agents} agents x {rec.num_frames} frames, {n} agent-frames")
    print(f"OMP/MKL threads: {os.environ.get('OMP_NUM_THREADS', 'unset')}, cpus: {os.cpu_count()}")
    print(f"load: {load_s * 1e3:.0f} ms ({n / load_s:,.0f} agent-frames/s)")
    curv_s = median_time(lambda: _curvature(rec, cfg), args.runs)
    print(f"curvature (once per recording, for risk): {curv_s * 1e3:.1f} ms")

    per_af = {}
    print("\nfull-recording labelling, median of", args.runs)
    for m in [m.strip() for m in args.metrics.split(",") if m.strip()]:
        sec = median_time(lambda m=m: label_recording(rec, cfg, (m,)), args.runs)
        per_af[m] = sec / n
        print(f"  {m:6s} {sec:8.2f} s  {n / sec:12,.0f} agent-frames/s")
    total = sum(per_af.values()) + load_s / n
    print(f"  all    {total * n:8.2f} s  {1 / total:12,.0f} agent-frames/s (sum of the above + load)")

    # The references are slow loops: compare on a few frames spread over the recording.
    busy = np.flatnonzero(rec.valid.sum(axis=0) >= 2)
    pick = busy[np.linspace(0, busy.size - 1, min(args.ref_frames, busy.size)).astype(int)]
    curvature = _curvature(rec, cfg)
    print(f"\nvectorised vs reference loop on {pick.size} frames (median of {args.ref_runs}; same states):")
    for name, fast, ref in reference_pairs():
        states, _, _ = states_at_frames(rec, pick, curvature)
        t_fast = median_time(lambda fast=fast, states=states: fast(states, cfg), args.ref_runs)
        t_ref = median_time(lambda ref=ref, states=states: ref(states, cfg), args.ref_runs)
        a, b = fast(states, cfg), ref(states, cfg)
        scale = np.maximum(np.abs(b), 1e-12)
        rel = float(np.max(np.abs(a - b) / scale)) if a.size else 0.0
        print(
            f"  {name:6s} {states.n} agent-frames: vectorised {states.n / t_fast:10,.0f}/s, "
            f"reference {states.n / t_ref:8,.0f}/s, speed-up x{t_ref / t_fast:.1f}, max rel diff {rel:.1e}"
        )

    corpus = args.corpus_agent_frames
    proj = corpus * total / args.workers
    print(
        f"\nprojected corpus ({corpus:,.0f} agent-frames, all metrics above, {args.workers} workers, "
        f"perfect scaling): {proj / 60:.1f} min"
    )


if __name__ == "__main__":
    main()
