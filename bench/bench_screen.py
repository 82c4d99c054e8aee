"""Batch screening throughput and memory: this checkout's `riskscreen screen` against a reference
checkout (e.g. the commit before the streaming rewrite), same files, warm window caches.

    git worktree add /tmp/riskscreen-old 0d99d02
    python bench/bench_screen.py --reference-src /tmp/riskscreen-old \\
        --reference-model out/old_bundled.onnx [--files 4] [--scale 10] [--repeats 3] [-j 2]

Each run is a fresh `python -m riskscreen.cli screen` process on the first `--files` recording
files of every scenario (sorted), caches built beforehand and reused by both; the two commands
alternate run by run. Prints windows/s of both (median of `--repeats`), their ratio, and the
peak resident memory of the screen process (`/usr/bin/time -f %M`; its worker processes hold one
shard each) for the file set and for `--scale` times as many files (is memory flat in the windows?).
"""

from __future__ import annotations

import argparse
import os
import re
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_DATA = ROOT.parent / "shared/data/interaction/recorded_trackfiles"


def pick(data: Path, per_scenario: int) -> list[Path]:
    files = []
    for scen in sorted(p for p in data.iterdir() if p.is_dir()):
        files += sorted(scen.glob("*.csv*"))[:per_scenario]
    return files


def run_screen(src: Path, model: Path, files: list[Path], cache: Path, out: Path, extra: list[str]):
    """(seconds, windows, peak RSS MB) of one screen process run from checkout `src`."""
    env = dict(os.environ, PYTHONPATH=str(src), OMP_NUM_THREADS="1")
    code = "import sys; from riskscreen.cli import main; sys.argv[0] = 'riskscreen'; main()"
    cmd = ["/usr/bin/time", "-f", "maxrss_kb=%M", sys.executable, "-c", code, "screen", *map(str, files),
           "--model", str(model), "--cache-dir", str(cache), "--out", str(out), *extra]
    t0 = time.perf_counter()
    res = subprocess.run(cmd, cwd=src, env=env, capture_output=True, text=True)
    seconds = time.perf_counter() - t0
    if res.returncode != 0:
        raise SystemExit(f"screen from {src} failed:\n{res.stderr[-2000:]}")
    m = re.search(r"(\d+) windows from", res.stdout)
    rss = re.findall(r"maxrss_kb=(\d+)", res.stderr)
    return seconds, int(m.group(1)) if m else 0, int(rss[-1]) / 1024.0 if rss else float("nan")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("data", nargs="?", type=Path, default=DEFAULT_DATA)
    ap.add_argument("--reference-src", type=Path, required=True, help="checkout of the reference code")
    ap.add_argument("--reference-model", type=Path, required=True, help="model the reference screens with")
    ap.add_argument("--model", type=Path, default=ROOT / "model/bundled/riskscreen-small.onnx")
    ap.add_argument("--files", type=int, default=1, help="recording files per scenario")
    ap.add_argument("--scale", type=int, default=10, help="memory check with this many times the files")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("-j", "--workers", type=int, default=2, help="--workers of the new screen")
    ap.add_argument("--cache-dir", type=Path, default=ROOT / ".cache/windows")
    args = ap.parse_args()

    files = pick(args.data, args.files)
    tmp = Path(tempfile.mkdtemp(prefix="bench_screen_"))
    new_extra = ["-j", str(args.workers)]
    print(f"{len(files)} files; reference {args.reference_src} + {args.reference_model.name}, "
          f"this checkout + {args.model.name} with -j {args.workers}; warm caches in {args.cache_dir}")
    # warm-up: builds any missing shard for both, and loads the files into the page cache
    run_screen(ROOT, args.model, files, args.cache_dir, tmp / "new.parquet", new_extra)
    run_screen(args.reference_src, args.reference_model, files, args.cache_dir, tmp / "old.parquet", [])
    ref, new = [], []
    for _ in range(args.repeats):
        ref.append(run_screen(args.reference_src, args.reference_model, files, args.cache_dir,
                              tmp / "old.parquet", []))
        new.append(run_screen(ROOT, args.model, files, args.cache_dir, tmp / "new.parquet", new_extra))
    w = new[0][1]
    r_rate = statistics.median(n / s for s, n, _ in ref)
    n_rate = statistics.median(n / s for s, n, _ in new)
    ratios = [(nw / ns) / (rw / rs) for (rs, rw, _), (ns, nw, _) in zip(ref, new, strict=True)]
    print(f"reference: {r_rate:.1f} windows/s   this checkout: {n_rate:.1f} windows/s   "
          f"speed-up (median of per-run ratios) {statistics.median(ratios):.2f}x   ({w} windows)")
    big = pick(args.data, args.files * args.scale)
    for name, src, model, extra in (("reference", args.reference_src, args.reference_model, []),
                                    ("this checkout", ROOT, args.model, new_extra)):
        _, w1, m1 = run_screen(src, model, files, args.cache_dir, tmp / "m1.parquet", extra)
        _, w2, m2 = run_screen(src, model, big, args.cache_dir, tmp / "m10.parquet", extra)
        print(f"{name}: peak RSS of the screen process {m1:.0f} MB for {w1} windows, {m2:.0f} MB for "
              f"{w2} windows ({w2 / max(w1, 1):.1f}x the windows)")


if __name__ == "__main__":
    main()
