"""How long a tail random arrivals alone give at half load: the model thread's measured batch
costs, fed Poisson arrivals at half its peak through an ideal batcher; prints figures, asserts
nothing.

    python bench/tail_bound.py [--model M.onnx] [--seconds 1.0] [--requests 400000]

Measures, in this process, the in-process pipeline's wall time per batch (model.features +
onnxruntime + decode_outputs on real segments, bench_service's Reference) at batch sizes
1, 2, 4, 8, 16 and 32, then simulates a single model thread that, whenever it is free, takes
everything queued (up to 32) as one batch costing the measured time for that size (linear
between the measured sizes). No protocol, parsing, GIL or event loop: the best any server with
this model could do. Arrivals come at half the peak rate (32 segments / cost of a batch of 32),
as bench_service's half-load open loop, in two forms: Poisson (independent clients) and evenly
spaced. Prints each one's p50, p99 and p99 / p50 of the time from arrival to answer, beside
the same for a server without batching (every segment alone, M/D/1).

Why: issue 13 asks p99 <= 3 x p50 at half of peak load. For Poisson arrivals the queueing of
random arrivals sets a floor on that ratio, which depends only on how much a batch of k costs
against k batches of one.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))
sys.path.insert(0, str(HERE.parent / "tests"))
sys.path.insert(0, str(HERE))

SIZES = (1, 2, 4, 8, 16, 32)


def batch_costs(model: Path, recording: Path, seconds: float) -> dict[int, float]:
    """Wall ms of one pipeline batch of each size in SIZES (real segments, padded as served)."""
    import bench_service
    from service_support import real_segments

    buckets = bench_service.server_buckets(max(SIZES))
    reference = bench_service.Reference(model, real_segments(recording, 64), buckets)  # threads as the server
    return {k: 1000.0 * k / reference.measure(k, seconds)["pipeline"] for k in SIZES}


def simulate(arrivals: np.ndarray, cost_ms, max_batch: int) -> np.ndarray:
    """Sojourn times (ms) of FIFO arrivals (ms, sorted) through one server that takes everything
    queued, up to `max_batch`, whenever it is free; a batch of k takes cost_ms(k)."""
    n = arrivals.size
    done = np.empty(n)
    i, t = 0, 0.0
    while i < n:
        t = max(t, arrivals[i])
        j = min(int(np.searchsorted(arrivals, t, side="right")), i + max_batch, n)
        j = max(j, i + 1)
        t += cost_ms(j - i)
        done[i:j] = t
        i = j
    return done - arrivals


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", help="ONNX model (default: the tiny untrained test network)")
    ap.add_argument("--recording", default=None, help="real segments (default: bench_service's recording)")
    ap.add_argument("--seconds", type=float, default=1.0, help="measuring time per batch size")
    ap.add_argument("--requests", type=int, default=400_000, help="simulated arrivals")
    ap.add_argument("--rate", type=float, help="arrival rate, segments/s (default: half the pipeline's peak; "
                    "give bench_service's half-load rate to see that run's floor)")
    args = ap.parse_args()

    import bench_service

    model = Path(args.model) if args.model else bench_service.pick_tiny()
    recording = Path(args.recording) if args.recording else bench_service.DEFAULT_RECORDING
    costs = batch_costs(model, recording, args.seconds)
    sizes = np.array(SIZES, dtype=float)
    values = np.array([costs[k] for k in SIZES])

    def cost_ms(k: int) -> float:
        return float(np.interp(k, sizes, values))

    print(f"model {model.name}: pipeline wall ms per batch (ms per segment)")
    print("  " + ", ".join(f"{k}: {costs[k]:.1f} ({costs[k] / k:.2f})" for k in SIZES))
    peak = max(SIZES) / costs[max(SIZES)]  # segments per ms at saturation
    rate = args.rate / 1000 if args.rate else peak / 2
    print(f"  peak {1000 * peak:.1f} segments/s; arrivals {1000 * rate:.1f} segments/s "
          f"({'given' if args.rate else 'half the peak'}), {rate * costs[1]:.2f} of a batch-of-one "
          f"server's capacity")
    rng = np.random.default_rng(0)
    n = args.requests
    poisson = np.cumsum(rng.exponential(1.0 / rate, n))
    even = np.arange(1, n + 1) / rate
    print("\n| arrivals | server | p50 ms | p99 ms | p99 / p50 |")
    print("|---|---|---|---|---|")
    for name, arrivals in (("Poisson", poisson), ("evenly spaced", even)):
        for server, fn, cap in (("batching (takes all queued, up to 32)", cost_ms, max(SIZES)),
                                ("no batching (M/D/1 for Poisson)", lambda k: costs[1], 1)):
            soj = simulate(arrivals, fn, cap)
            p50, p99 = np.percentile(soj, [50, 99])
            print(f"| {name} | {server} | {p50:.1f} | {p99:.1f} | {p99 / p50:.2f} |")


if __name__ == "__main__":
    main()
