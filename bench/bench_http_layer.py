"""CPU per POST /score request in the HTTP layer alone: this checkout against another one, same run.

    git worktree add /tmp/riskscreen-old <commit>    # the reference tree
    python bench/bench_http_layer.py --reference-src /tmp/riskscreen-old

Each source tree builds its FastAPI app over a real ScoringCore (tiny test network) whose
`score` is replaced by answers computed beforehand, then feeds the app real /score bodies straight
through ASGI (no sockets, no uvicorn): what is measured is everything the event loop does for a
request besides the model: middleware, body reading, JSON parsing and its checks, validation,
result formatting, the access log line and metrics. Each tree runs in its own process
(`--worker`), the trees alternate, and the figure is the median over --repeats of the process
CPU milliseconds per request (CPU time, so less disturbed by other load than wall time).
"""

from __future__ import annotations

import argparse
import asyncio
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def worker(model: Path, recording: Path, requests_per_pass: int, passes: int) -> None:
    """Runs inside the tree under test (its path set by the caller): prints CPU ms per request."""
    import logging

    import orjson
    from service_support import real_segments

    from service.config import load_service_config
    from service.core import ScoredSegment, ScoringCore
    from service.http_app import create_app
    from service.metrics import Metrics
    from service.runtime import ModelRuntime

    logging.basicConfig(level=logging.INFO, stream=open(os.devnull, "w"))  # noqa: SIM115 - the access log is part of the cost
    segments = real_segments(recording, requests_per_pass)
    bodies = [orjson.dumps(s) for s in segments]

    async def run() -> float:
        runtime = ModelRuntime(model, providers=("CPUExecutionProvider",))
        cfg = load_service_config(overrides={"model": str(model)}, environ={})
        core = ScoringCore(cfg, runtime, Metrics())
        core.ready = True
        answers = {}
        for s in segments:
            seg = core.prepare(s)[0]
            answers[seg.id] = runtime.score([seg], core.top_k)[0]

        async def stub_score(prepared, deadline):
            return [ScoredSegment(answers[seg.id], 0.1, 0.2) for seg, _ in prepared]

        core.score = stub_score
        app = create_app(core)

        async def one(body: bytes) -> None:
            inbox = [{"type": "http.request", "body": body, "more_body": False}]
            sent: list[dict] = []

            async def receive():
                if inbox:
                    return inbox.pop()
                await asyncio.sleep(3600)  # a client that stays connected

            async def send(message):
                sent.append(message)

            headers = [(b"host", b"bench"), (b"content-type", b"application/json"),
                       (b"content-length", str(len(body)).encode())]
            scope = {"type": "http", "asgi": {"version": "3.0"}, "http_version": "1.1", "method": "POST",
                     "scheme": "http", "path": "/score", "raw_path": b"/score", "root_path": "",
                     "query_string": b"", "headers": headers, "client": ("127.0.0.1", 1),
                     "server": ("127.0.0.1", 2)}
            await app(scope, receive, send)
            if sent[0]["status"] != 200:
                raise RuntimeError(f"POST /score answered {sent[0]['status']}: {sent[1:]}")

        for body in bodies:  # warm-up
            await one(body)
        t0 = time.process_time()
        for _ in range(passes):
            for body in bodies:
                await one(body)
        return 1000 * (time.process_time() - t0) / (passes * len(bodies))

    import service.http_app

    print(service.http_app.__file__)  # the caller checks that the tree under test was measured
    print(f"{asyncio.run(run()):.4f}")


def measure(src: Path, model: Path, recording: Path, requests: int, passes: int) -> float:
    # the worker imports `service` from `src` (first on the path); service_support from either tests/
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(src), str(src / "tests"), str(REPO / "tests")]))
    cmd = [sys.executable, str(Path(__file__).resolve()), "--worker", str(model),
           "--recording", str(recording), "--requests", str(requests), "--passes", str(passes)]
    out = subprocess.run(cmd, cwd=src, env=env, capture_output=True, text=True, check=False)
    if out.returncode != 0:
        raise RuntimeError(f"{src}: {out.stderr[-2000:]}")
    *_, used, figure = out.stdout.strip().splitlines()
    if not Path(used).resolve().is_relative_to(src):
        raise RuntimeError(f"{src}: measured {used} instead")
    return float(figure)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--reference-src", type=Path, required=False, help="the other source tree (a checkout)")
    ap.add_argument("--requests", type=int, default=32, help="distinct real segments, one request each")
    ap.add_argument("--passes", type=int, default=4, help="passes over them per measurement")
    ap.add_argument("--repeats", type=int, default=5, help="measurements per tree (alternating)")
    ap.add_argument("--worker", type=Path, help=argparse.SUPPRESS)  # the model, in a worker process
    ap.add_argument("--recording", type=Path, help="INTERACTION track file (default: bench_service's)")
    args = ap.parse_args()
    if args.worker:  # no import from this checkout before the tree under test is on the path
        worker(args.worker, args.recording, args.requests, args.passes)
        return
    sys.path.insert(0, str(REPO / "bench"))
    from bench_service import DEFAULT_RECORDING, pick_tiny

    model, recording = pick_tiny(), args.recording or DEFAULT_RECORDING
    trees = {"this checkout": REPO}
    if args.reference_src:
        trees = {"reference": args.reference_src.resolve(), **trees}
    runs: dict[str, list[float]] = {name: [] for name in trees}
    for _ in range(args.repeats):
        for name, src in trees.items():
            runs[name].append(measure(src, model, recording, args.requests, args.passes))
    load = os.getloadavg()[0]
    print(f"POST /score through ASGI, model stubbed: CPU ms per request, median of {args.repeats} "
          f"({args.requests} real segments x {args.passes} passes each; load average {load:.1f})")
    base = statistics.median(runs["reference"]) if "reference" in runs else None
    for name, values in runs.items():
        med = statistics.median(values)
        ratio = f"  {med / base:.2f} of the reference" if base else ""
        print(f"  {name:14s} {med:.3f} ms  (runs: {', '.join(f'{v:.3f}' for v in values)}){ratio}")


if __name__ == "__main__":
    main()
