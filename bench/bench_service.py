"""Load benchmark of the scoring service on loopback: HTTP and gRPC, batching on vs off, vs onnxruntime.

    python bench/bench_service.py                       # bundled model (or a tiny export), real segments
    python bench/bench_service.py --quick               # fewer requests, one repeat

For each protocol, batching setting and concurrency (closed loop: each of C workers sends one
segment per request and waits for the answer), it reports throughput (segments/s), client-side
p50/p99 latency and the mean batch the server formed (from its /metrics). The ceiling is
onnxruntime called directly in this process on the same segments, in batches of that mean size,
padded to the server's buckets (features prebuilt, so only session.run is timed), measured right
after each run so both see the same machine load; overhead % = 1 - service throughput / ceiling.
A second reference is the whole in-process pipeline on the same batches (model.features +
onnxruntime + decode_outputs, what the worker thread runs), so the last column is what
HTTP/gRPC, validation and queueing cost (negative where the server's two threads, event loop and
model worker, overlap work that the serial in-process loop does in turn). Figures are medians of
--repeats runs. The server runs as a separate process (`python -m service serve`); only loopback
addresses are used, and every level is bounded in requests and seconds.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "tests"))  # service_support: real segments cut as the tests cut them
DEFAULT_RECORDING = (
    REPO.parent
    / "shared"
    / "data"
    / "interaction"
    / "recorded_trackfiles"
    / "DR_USA_Intersection_GL"
    / "vehicle_tracks_000.csv.gz"
)


def pick_tiny() -> Path:
    """The tiny untrained test network (exported once into .cache/bench)."""
    out = REPO / ".cache" / "bench" / "tiny.onnx"
    if not out.is_file():
        from model.export import export_tiny_for_tests

        out.parent.mkdir(parents=True, exist_ok=True)
        export_tiny_for_tests(out)
    return out


def pick_model(path: str | None) -> Path:
    from service.config import BUNDLED_MODEL_PATH

    if path:
        return Path(path)
    if BUNDLED_MODEL_PATH.is_file():
        return BUNDLED_MODEL_PATH
    return pick_tiny()


class Server:
    """`python -m service serve` with JSON logs in a temp file (ports read from its 'listening' line)."""

    def __init__(self, model: Path, extra: list[str]) -> None:
        self.log = tempfile.NamedTemporaryFile("w+", suffix=".log", delete=False)  # noqa: SIM115 - lives with the server
        env = dict(os.environ, PYTHONPATH=str(REPO))
        self.proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "service",
                "serve",
                "--model",
                str(model),
                "--http-port",
                "0",
                "--grpc-port",
                "0",
                *extra,
            ],
            cwd=REPO,
            env=env,
            stdout=self.log,
            stderr=subprocess.STDOUT,
        )
        self.http_port = self.grpc_port = 0

    def wait_ready(self, timeout_s: float = 600.0) -> Server:
        end = time.monotonic() + timeout_s
        ready = False
        while time.monotonic() < end and not ready:
            if self.proc.poll() is not None:
                raise RuntimeError("server exited:\n" + Path(self.log.name).read_text()[-3000:])
            for line in Path(self.log.name).read_text().splitlines():
                try:
                    rec = json.loads(line)
                except ValueError:
                    continue
                if rec.get("event") == "listening":
                    self.http_port, self.grpc_port = rec["http_port"], rec["grpc_port"]
                ready = ready or rec.get("event") == "ready"
            time.sleep(0.2)
        if not ready:
            raise TimeoutError("server not ready")
        return self

    def batch_stats(self) -> tuple[float, float]:
        """(sum, count) of the server's batch-size histogram."""
        import httpx

        s = c = 0.0
        for line in httpx.get(f"http://127.0.0.1:{self.http_port}/metrics", timeout=10).text.splitlines():
            if line.startswith("riskscreen_batch_segments_sum"):
                s = float(line.split()[1])
            elif line.startswith("riskscreen_batch_segments_count"):
                c = float(line.split()[1])
        return s, c

    def stop(self) -> None:
        self.proc.terminate()
        try:
            self.proc.wait(60)
        except subprocess.TimeoutExpired:
            self.proc.kill()
        Path(self.log.name).unlink(missing_ok=True)


class RawHttpConnection:
    """A minimal keep-alive HTTP/1.1 client (asyncio streams): measures the server, not a client
    library (httpx spends more CPU per request than the server does on these 2 cores)."""

    def __init__(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self.reader, self.writer = reader, writer

    @classmethod
    async def open(cls, host: str, port: int) -> RawHttpConnection:
        reader, writer = await asyncio.open_connection(host, port)
        return cls(reader, writer)

    async def post(self, path: str, body: bytes) -> int:
        head = (
            f"POST {path} HTTP/1.1\r\nhost: bench\r\ncontent-type: application/json\r\n"
            f"content-length: {len(body)}\r\n\r\n"
        ).encode()
        self.writer.write(head + body)
        raw = await self.reader.readuntil(b"\r\n\r\n")
        lines = raw.decode("latin-1").split("\r\n")
        length = next(
            int(v) for k, _, v in (ln.partition(":") for ln in lines[1:]) if k.lower() == "content-length"
        )
        await self.reader.readexactly(length)
        return int(lines[0].split()[1])

    def close(self) -> None:
        self.writer.close()


async def _drive(send, payloads: list[Any], concurrency: int, requests: int, max_seconds: float):
    """Closed loop: `concurrency` workers, `requests` in total (or until max_seconds)."""
    latencies: list[float] = []
    counter = iter(range(requests))
    deadline = time.perf_counter() + max_seconds
    errors = 0

    async def worker() -> None:
        nonlocal errors
        for i in counter:
            if time.perf_counter() > deadline:
                return
            t0 = time.perf_counter()
            try:
                await send(payloads[i % len(payloads)])
            except Exception:  # noqa: BLE001 - counted and reported
                errors += 1
                continue
            latencies.append(time.perf_counter() - t0)

    t0 = time.perf_counter()
    await asyncio.gather(*(worker() for _ in range(concurrency)))
    return latencies, time.perf_counter() - t0, errors


async def run_level(
    protocol: str, server: Server, segments: list[dict], concurrency: int, requests: int, max_seconds: float
) -> dict[str, float]:
    if protocol == "http":
        bodies = [json.dumps(s).encode() for s in segments]
        pool: asyncio.Queue[RawHttpConnection] = asyncio.Queue()
        for _ in range(concurrency):
            pool.put_nowait(await RawHttpConnection.open("127.0.0.1", server.http_port))

        async def send(body: bytes) -> None:
            conn = await pool.get()
            try:
                status = await conn.post("/score", body)
            finally:
                pool.put_nowait(conn)
            if status != 200:
                raise RuntimeError(f"HTTP {status}")

        await _drive(send, bodies, min(concurrency, 4), 8, 10)  # warm the connections
        before = server.batch_stats()
        lat, wall, errors = await _drive(send, bodies, concurrency, requests, max_seconds)
        while not pool.empty():
            pool.get_nowait().close()
    else:
        import grpc

        from service.client import pb2, pb2_grpc
        from service.convert import dict_to_segment

        msgs = [pb2.ScoreRequest(segments=[dict_to_segment(pb2, s)]) for s in segments]
        async with grpc.aio.insecure_channel(f"127.0.0.1:{server.grpc_port}") as channel:
            stub = pb2_grpc.RiskScorerStub(channel)

            async def send(msg: Any) -> None:
                await stub.Score(msg, timeout=60)

            await _drive(send, msgs, min(concurrency, 4), 8, 10)
            before = server.batch_stats()
            lat, wall, errors = await _drive(send, msgs, concurrency, requests, max_seconds)
    after = server.batch_stats()
    batches = after[1] - before[1]
    return {
        "throughput": len(lat) / wall,
        "p50_ms": 1000 * float(np.percentile(lat, 50)) if lat else float("nan"),
        "p99_ms": 1000 * float(np.percentile(lat, 99)) if lat else float("nan"),
        "mean_batch": (after[0] - before[0]) / batches if batches else float("nan"),
        "errors": errors,
    }


class Reference:
    """The same work without the server, on batches of a given size padded like the server pads:
    onnxruntime alone on prebuilt features, and the whole in-process pipeline (model.features +
    onnxruntime + decode_outputs, what the server's worker thread runs)."""

    def __init__(self, model: Path, segments: list[dict], buckets: dict) -> None:
        from service.config import load_service_config
        from service.core import ScoringCore
        from service.metrics import Metrics
        from service.runtime import ModelRuntime

        self.rt = ModelRuntime(
            model,
            providers=("CPUExecutionProvider",),
            max_batch_segments=buckets["max_batch"],
            batch_buckets=buckets["batch"],
            agent_buckets=buckets["agents"],
            polyline_buckets=buckets["polylines"],
        )
        self.core = ScoringCore(
            load_service_config(overrides={"model": str(model)}, environ={}), self.rt, Metrics()
        )
        self.segs = [self.core.to_segment(self.core.parse(s)[0])[0] for s in segments]
        self._feeds: dict[int, list[dict]] = {}

    def feeds(self, batch: int) -> list[dict]:
        from model.features import build_features
        from service.runtime import pad_batch, pick_bucket

        if batch not in self._feeds:
            out = []
            for i in range(0, len(self.segs) - batch + 1, batch):
                fb, _ = build_features(self.segs[i : i + batch], self.rt.feature_config)
                n = pick_bucket(fb["agent_mask"].shape[1], self.rt.buckets.agents)
                m = pick_bucket(fb["map_mask"].shape[1], self.rt.buckets.polylines)
                out.append(pad_batch(fb, batch, n, m))  # the server cuts batches to bucket sizes
            for f in out[:2]:
                self.rt.run(f)
            self._feeds[batch] = out
        return self._feeds[batch]

    def measure(self, batch: int, seconds: float) -> tuple[float, float]:
        """(segments/s of onnxruntime alone, segments/s of the in-process pipeline)."""
        feeds = self.feeds(batch)
        done, t0 = 0, time.perf_counter()
        while time.perf_counter() - t0 < seconds:
            for f in feeds:
                self.rt.run(f)
                done += batch
        ort_alone = done / (time.perf_counter() - t0)
        groups = [self.segs[i : i + batch] for i in range(0, len(self.segs) - batch + 1, batch)]
        done, t0 = 0, time.perf_counter()
        while time.perf_counter() - t0 < seconds:
            for g in groups:
                self.rt.score(g, self.core.top_k)
                done += batch
        return ort_alone, done / (time.perf_counter() - t0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", help="ONNX model (default: the bundled one, else a tiny untrained export)")
    ap.add_argument("--recording", default=str(DEFAULT_RECORDING))
    ap.add_argument("--segments", type=int, default=128, help="distinct real segments cycled through")
    ap.add_argument("--concurrency", default="1,8,32,64")
    ap.add_argument("--protocols", default="http,grpc")
    ap.add_argument("--requests", type=int, default=600, help="requests per level (bounded by --seconds)")
    ap.add_argument("--seconds", type=float, default=8.0, help="time bound per level and repeat")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--reference-seconds", type=float, default=1.5, help="time of each reference measurement")
    ap.add_argument("--max-batch-segments", type=int, default=64)
    ap.add_argument("--max-queue-delay-ms", type=float, default=2.0)
    ap.add_argument("--quick", action="store_true", help="200 requests, 3 s, 1 repeat per level")
    args = ap.parse_args()
    if args.quick:
        args.requests, args.seconds, args.repeats, args.reference_seconds = 200, 3.0, 1, 1.0
    levels = [int(c) for c in args.concurrency.split(",")]
    model = pick_model(args.model)
    from service_support import real_segments

    segments = real_segments(Path(args.recording), args.segments)
    agents = [len(s["agents"]) for s in segments]
    print(
        f"model {model.name}, {len(segments)} real segments from {Path(args.recording).name} "
        f"(agents per segment: median {statistics.median(agents)}, max {max(agents)}), "
        f"cpu cores {os.cpu_count()}",
        flush=True,
    )
    from service.config import ServiceConfig

    d = ServiceConfig()  # the server runs with these default buckets too
    buckets = {
        "max_batch": args.max_batch_segments,
        "batch": d.batch_buckets,
        "agents": d.agent_buckets,
        "polylines": d.polyline_buckets,
    }
    settings = {
        "on": [
            "--max-batch-segments",
            str(args.max_batch_segments),
            "--max-queue-delay-ms",
            str(args.max_queue_delay_ms),
        ],
        "off": ["--max-batch-segments", "1", "--max-queue-delay-ms", "0"],
    }
    reference = Reference(model, segments, buckets)
    rows = []
    for name, extra in settings.items():
        server = Server(model, extra).wait_ready()
        try:
            for protocol in args.protocols.split(","):
                for c in levels:
                    runs = []
                    for _ in range(args.repeats):  # each run with its reference measured right after it
                        r = asyncio.run(run_level(protocol, server, segments, c, args.requests, args.seconds))
                        b = max(1, int(round(r["mean_batch"]))) if np.isfinite(r["mean_batch"]) else 1
                        r["ceiling"], r["pipeline"] = reference.measure(b, args.reference_seconds)
                        r["overhead"] = 100.0 * (1.0 - r["throughput"] / r["ceiling"])
                        r["server_overhead"] = 100.0 * (1.0 - r["throughput"] / r["pipeline"])
                        runs.append(r)
                    row = {k: statistics.median(r[k] for r in runs) for k in runs[0]}
                    row.update(protocol=protocol, batching=name, concurrency=c)
                    rows.append(row)
                    print(
                        f"  {protocol} batching={name} c={c}: {row['throughput']:.1f} seg/s, "
                        f"p50 {row['p50_ms']:.1f} ms, p99 {row['p99_ms']:.1f} ms, "
                        f"batch {row['mean_batch']:.1f}, errors {row['errors']:.0f}, "
                        f"onnxruntime {row['ceiling']:.1f}, pipeline {row['pipeline']:.1f} seg/s",
                        flush=True,
                    )
        finally:
            server.stop()
    print()
    print(f"load average during the run: {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores (shared machine)")
    print(
        "| protocol | batching | concurrency | segments/s | p50 ms | p99 ms | mean batch | "
        "onnxruntime alone, same batch (seg/s) | service overhead vs onnxruntime | "
        "features+onnxruntime+decode in-process (seg/s) | overhead vs that |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(
            f"| {r['protocol']} | {r['batching']} | {r['concurrency']} | {r['throughput']:.1f} | "
            f"{r['p50_ms']:.1f} | {r['p99_ms']:.1f} | {r['mean_batch']:.1f} | {r['ceiling']:.1f} | "
            f"{r['overhead']:.0f}% | {r['pipeline']:.1f} | {r['server_overhead']:.0f}% |"
        )


if __name__ == "__main__":
    main()
