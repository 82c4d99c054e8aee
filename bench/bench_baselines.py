"""Throughput of the surrogate safety measures and PODAR on a real recording (one core).

Labels every frame of one recording in batches of whole frames (as risk_labels.pipeline does)
and prints agent-frames per second per metric (median of several runs), plus the speed-up of
the vectorised kernels over their loop references measured on a slice of the same frames
(medians too) and how many of that slice's values equal the reference's.

    python bench/bench_baselines.py [PATH] [--repeats 3] [--reference-frames 20]
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import numpy as np

from risk_labels import podar as podar_mod
from risk_labels import reference, ssm
from risk_labels.config import RiskLabelConfig
from risk_labels.pipeline import frame_batches
from risk_labels.recordings import load_recording, states_at_frames

TRACKS = Path(__file__).resolve().parents[2] / "shared" / "data" / "interaction" / "recorded_trackfiles"
DEFAULT = TRACKS / "DR_USA_Intersection_GL" / "vehicle_tracks_000.csv.gz"


def median_seconds(fn, repeats: int, *args) -> float:
    """Median wall time of `fn(*args)` over `repeats` runs."""
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn(*args)
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def label_all(fast, states_list, section) -> None:
    for st in states_list:
        fast(st, section)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("path", nargs="?", default=str(DEFAULT))
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--agents-per-batch", type=int, default=2048)
    ap.add_argument("--reference-frames", type=int, default=20)
    args = ap.parse_args()
    cfg = RiskLabelConfig()
    rec = load_recording(args.path)
    frames = np.arange(rec.num_frames)
    all_states = [states_at_frames(rec, b)[0]
                  for b in frame_batches(rec, frames, rec.num_frames, args.agents_per_batch)]
    n_total = sum(s.n for s in all_states)
    sizes = rec.valid.sum(axis=0)
    print(f"{rec.name}: {n_total} agent-frames, {rec.num_frames} frames, "
          f"agents per frame mean {sizes.mean():.1f} max {sizes.max()}")
    kernels = {
        "ttc": (ssm.ttc, reference.ttc_reference, cfg.ssm),
        "thw": (ssm.thw, reference.thw_reference, cfg.ssm),
        "drac": (ssm.drac, reference.drac_reference, cfg.ssm),
        "pet": (ssm.pet_predicted, reference.pet_reference, cfg.ssm),
        "podar": (podar_mod.podar, reference.podar_reference, cfg.podar),
    }
    # a slice of busy frames for the reference comparison
    busy = np.argsort(-sizes, kind="stable")[: args.reference_frames]
    ref_states = states_at_frames(rec, np.sort(busy))[0]
    total_time = 0.0
    for name, (fast, ref, section) in kernels.items():
        t_fast = median_seconds(label_all, args.repeats, fast, all_states, section)
        total_time += t_fast
        t_fast_slice = median_seconds(fast, args.repeats, ref_states, section)
        t_ref_slice = median_seconds(ref, args.repeats, ref_states, section)
        got, want = fast(ref_states, section), ref(ref_states, section)
        same = int(np.sum(np.isclose(got, want, rtol=1e-9, atol=1e-12) | (got == want)))
        print(f"{name:6s} {n_total / t_fast:10.0f} agent-frames/s   "
              f"speed-up over reference {t_ref_slice / t_fast_slice:7.1f}x ({ref_states.n} agent-frames, "
              f"{same} equal to the reference to 1e-9)")
    print(f"all five {n_total / total_time:10.0f} agent-frames/s on one core; "
          f"3.9M agent-frames -> {3.9e6 / (n_total / total_time) / 60:.1f} core-minutes")


if __name__ == "__main__":
    main()
