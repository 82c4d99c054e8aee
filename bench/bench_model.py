"""Forward time per segment at batch 1 and batch 32: torch eager against onnxruntime, same run.

    python bench/bench_model.py [--preset small] [--agents 16] [--polylines 48] [--repeats 15]
                                [--threads 1] [--onnx PATH] [--reference OLD.onnx]

With --onnx the exported model is timed instead of a fresh untrained export of --preset; with
--reference another exported model (e.g. the previous bundled one: `git show
0d99d02:model/bundled/riskscreen-small.onnx > old.onnx`) is timed on the same inputs in the same
run, alternating repeat by repeat, and the cost ratio new / reference is printed.

Inputs are real-shaped (FeatureConfig H, P; a typical INTERACTION window has ~10-30 agents and
~30-60 map polylines), with padding masks. Prints the median of `repeats` timed runs (after
warm-up) per segment, the onnxruntime/torch ratio, and the peak memory: Python heap (tracemalloc)
of one batch-32 forward of each, and the process's peak resident set (resource).
"""

from __future__ import annotations

import argparse
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from model.export import export_onnx, onnx_session, run_onnx
from model.features import FeatureConfig, feature_config_dict
from model.network import RiskPredictor
from model.synthetic import synthetic_features
from training.train import TrainConfig, model_config_for


def median_seconds(fn, repeats: int, warmup: int = 3) -> float:
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def _peak_rss_mb() -> float:
    """Peak resident set of this process: VmHWM (reset by exec, unlike ru_maxrss, which a spawned
    child inherits from its parent on Linux), else ru_maxrss."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return float(line.split()[1]) / 1024.0
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _batch32(args, fcfg: FeatureConfig) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(0)
    va = list(rng.integers(max(1, args.agents // 2), args.agents + 1, 32))
    vm = list(rng.integers(args.polylines // 2, args.polylines + 1, 32))
    return synthetic_features(
        32,
        args.agents,
        args.polylines,
        n_valid_agents=va,
        n_valid_polylines=vm,
        points=fcfg.polyline_points,
        seed=32,
    )


def memory_child(args) -> None:
    """Runs in a fresh process: baseline RSS after loading, then the peak after one forward."""
    fcfg = FeatureConfig()
    f = _batch32(args, fcfg)
    if args.memory_child == "torch":
        torch.set_num_threads(args.threads)
        torch.manual_seed(0)
        model = RiskPredictor(model_config_for(TrainConfig(preset=args.preset), fcfg)).eval()
        tf = {k: torch.from_numpy(v) for k, v in f.items()}
        base = _peak_rss_mb()
        with torch.inference_mode():
            model(**tf)
    else:
        session = onnx_session(args.onnx_file, threads=args.threads)
        base = _peak_rss_mb()
        run_onnx(session, f)
    print(f"peak {_peak_rss_mb():.0f} MB (+{_peak_rss_mb() - base:.0f} MB over the loaded process)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", default="small")
    ap.add_argument("--agents", type=int, default=16, help="padded agent axis N")
    ap.add_argument("--polylines", type=int, default=48, help="padded polyline axis M")
    ap.add_argument("--repeats", type=int, default=15)
    ap.add_argument("--threads", type=int, default=1, help="torch and onnxruntime intra-op threads")
    ap.add_argument("--onnx", type=Path, help="time this exported model (default: export --preset)")
    ap.add_argument("--reference", type=Path, help="another exported model timed on the same inputs")
    ap.add_argument("--memory-child", choices=("torch", "onnxruntime"), help=argparse.SUPPRESS)
    ap.add_argument("--onnx-file", type=Path, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.memory_child:
        return memory_child(args)

    torch.set_num_threads(args.threads)
    fcfg = FeatureConfig()
    torch.manual_seed(0)
    model = RiskPredictor(model_config_for(TrainConfig(preset=args.preset), fcfg)).eval()
    tmp = tempfile.TemporaryDirectory()
    if args.onnx is not None:  # (the torch rows still time an untrained model of --preset)
        path = args.onnx
    else:
        t0 = time.perf_counter()
        path = export_onnx(
            model,
            Path(tmp.name) / "bench.onnx",
            preset=args.preset,
            feature_config=feature_config_dict(fcfg),
            write_card=False,
        )
        print(f"export: {time.perf_counter() - t0:.1f} s, {path.stat().st_size / 1e6:.2f} MB")
    session = onnx_session(path, threads=args.threads)
    reference = onnx_session(args.reference, threads=args.threads) if args.reference else None
    n_params = sum(p.numel() for p in model.parameters())
    print(
        f"preset {args.preset} ({n_params / 1e3:.0f} k parameters), N={args.agents}, M={args.polylines}, "
        f"P={fcfg.polyline_points}, threads={args.threads}, median of {args.repeats}"
    )
    print(f"{'batch':>5} | {'torch ms/seg':>12} | {'onnxrt ms/seg':>13} | {'ort/torch':>9}")
    rng = np.random.default_rng(0)
    for batch in (1, 32):
        va = list(rng.integers(max(1, args.agents // 2), args.agents + 1, batch))
        vm = list(rng.integers(args.polylines // 2, args.polylines + 1, batch))
        f = synthetic_features(
            batch,
            args.agents,
            args.polylines,
            n_valid_agents=va,
            n_valid_polylines=vm,
            points=fcfg.polyline_points,
            seed=batch,
        )
        tf = {k: torch.from_numpy(v) for k, v in f.items()}

        def run_torch(tf=tf):
            with torch.inference_mode():
                model(**tf)

        def run_ort(f=f):
            run_onnx(session, f)

        t_torch = median_seconds(run_torch, args.repeats) / batch
        t_ort = median_seconds(run_ort, args.repeats) / batch
        print(f"{batch:>5} | {t_torch * 1e3:>12.3f} | {t_ort * 1e3:>13.3f} | {t_ort / t_torch:>9.2f}")
        if reference is not None:
            ratios, ref_times, new_times = [], [], []
            for _ in range(3):
                run_onnx(reference, f), run_onnx(session, f)
            for _ in range(args.repeats):
                t0 = time.perf_counter()
                run_onnx(reference, f)
                t1 = time.perf_counter()
                run_onnx(session, f)
                t2 = time.perf_counter()
                ref_times.append(t1 - t0)
                new_times.append(t2 - t1)
                ratios.append((t2 - t1) / (t1 - t0))
            print(f"      reference {args.reference.name}: {statistics.median(ref_times) / batch * 1e3:.3f} "
                  f"ms/seg, this model {statistics.median(new_times) / batch * 1e3:.3f} ms/seg, "
                  f"cost ratio (median of per-repeat ratios) {statistics.median(ratios):.2f}")
    print("peak resident memory of a fresh process that runs one batch-32 forward (VmHWM):")
    for backend in ("torch", "onnxruntime"):
        cmd = [
            sys.executable,
            __file__,
            "--memory-child",
            backend,
            "--onnx-file",
            str(path),
            "--preset",
            args.preset,
            "--agents",
            str(args.agents),
            "--polylines",
            str(args.polylines),
            "--threads",
            str(args.threads),
        ]
        out = subprocess.run(cmd, capture_output=True, text=True, check=True).stdout.strip().splitlines()
        print(f"  {backend:>11}: {out[-1]}")
    tmp.cleanup()


if __name__ == "__main__":
    main()
