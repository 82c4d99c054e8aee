"""The FLUID conflict label of real windows: the compiled pair loops against the numpy kernels
they replaced, in the same run; prints figures, asserts nothing.

    python bench/bench_conflict_rule.py [--recording PATH] [--stride 25] [--repeats 5]

Windows: every `--stride`-th start of a recording (10 history + 30 future frames, the agents
present at the last history frame). For each window, `training.conflicts.label_window` (compiled
loops, `risk_labels/pair_kernels.py`) and the same rule over the numpy kernels kept in
`tests/fast_path_reference.py`; both must give the same label, pair, TTC and PET. Prints CPU ms
per window of each (median of `--repeats` passes, alternating) and their ratio.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

DEFAULT_RECORDING = (ROOT.parent / "shared/data/interaction/recorded_trackfiles/DR_USA_Intersection_GL"
                     / "vehicle_tracks_000.csv.gz")
HISTORY, FUTURE = 10, 30


def windows(recording: Path, stride: int) -> list:
    from risk_labels.conflict_rule import WindowTracks
    from risk_labels.recordings import load_recording

    rec = load_recording(recording)
    out = []
    for start in range(0, rec.valid.shape[1] - HISTORY - FUTURE, stride):
        ag = np.flatnonzero(rec.valid[:, start + HISTORY - 1])
        if ag.size < 2:
            continue
        sl = slice(start, start + HISTORY + FUTURE)
        out.append(WindowTracks(
            agent_ids=[str(t) for t in rec.track_ids[ag]], agent_types=list(rec.agent_type[ag]),
            length=rec.length[ag], width=rec.width[ag], x=rec.x[ag, sl], y=rec.y[ag, sl],
            vx=rec.vx[ag, sl], vy=rec.vy[ag, sl], psi=rec.psi[ag, sl], valid=rec.valid[ag, sl],
            n_history=HISTORY, dt=rec.dt,
        ))
    return out


def label_with_numpy_kernels(tracks, cfg):
    """The same rule (`conflict_rule.label_window`) over the numpy kernels."""
    from fast_path_reference import pair_frame_ttc_reference, pair_pet_reference

    from risk_labels.conflict_rule import decide, vehicle_pairs

    i, j = vehicle_pairs(tracks, cfg)
    per_frame = pair_frame_ttc_reference(tracks, i, j, cfg)
    ttc = per_frame.min(axis=1) if per_frame.shape[1] else np.full(i.shape, np.inf)
    return decide(tracks, i, j, ttc, lambda a, b: pair_pet_reference(tracks, a, b), cfg)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--recording", type=Path, default=DEFAULT_RECORDING)
    ap.add_argument("--stride", type=int, default=25, help="frames between window starts")
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()

    from risk_labels.conflict_rule import ConflictConfig, label_window

    cfg = ConflictConfig()
    wins = windows(args.recording, args.stride)
    fast = [label_window(w, cfg) for w in wins]  # also compiles (or loads) the loops
    ref = [label_with_numpy_kernels(w, cfg) for w in wins]
    same = all(a.label == b.label and a.pair == b.pair and a.min_ttc == b.min_ttc and a.pet == b.pet
               for a, b in zip(fast, ref, strict=True))
    times: dict[str, list[float]] = {"compiled": [], "numpy": []}
    for _ in range(args.repeats):
        for name, fn in (("compiled", label_window), ("numpy", label_with_numpy_kernels)):
            t0 = time.process_time()
            for w in wins:
                fn(w, cfg)
            times[name].append(1000 * (time.process_time() - t0) / len(wins))
    agents = [len(w.agent_ids) for w in wins]
    print(f"{args.recording.parent.name}/{args.recording.name}: {len(wins)} windows, "
          f"agents median {statistics.median(agents):.0f} "
          f"(max {max(agents)}), {sum(r.label for r in fast)} conflicts; "
          f"compiled == numpy on every window: {same}")
    c, n = statistics.median(times["compiled"]), statistics.median(times["numpy"])
    print(f"CPU ms per window (median of {args.repeats}): compiled {c:.3f}, numpy {n:.3f}, "
          f"numpy / compiled {n / c:.1f}x")


if __name__ == "__main__":
    main()
