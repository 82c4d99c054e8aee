"""Load benchmark of the scoring service on loopback: HTTP and gRPC, batching on vs off, 1 vs 2
workers, against onnxruntime alone and the in-process pipeline measured in the same run.

    python bench/bench_service.py                       # bundled model (or a tiny export), real segments
    python bench/bench_service.py --model .cache/bench/tiny.onnx   # the tiny test network
    python bench/bench_service.py --quick               # fewer requests, one repeat (a smoke run)

For each protocol, batching setting and concurrency (closed loop: each of C clients sends one
segment per request and waits for the answer) it reports throughput (segments/s), client-side
p50/p99 latency, the mean batch the server formed and its padding waste (padded agent rows /
all rows computed, from its /metrics), and the server's CPU time per segment (utime + stime of
the server processes from /proc, all threads), with the host's steal during the run (the share
of the machine's CPU time the hypervisor gave to other guests, from /proc/stat: a row's absolute
figures under much steal are the host's, not the code's). References, measured right after each run on the
same segments in batches of that run's mean size padded to the server's buckets, so that each
ratio compares figures taken under the same machine load:

- ceiling: onnxruntime alone on prebuilt features (segments/s, and its CPU ms per segment);
- pipeline: the whole in-process path of the model thread (model.features + onnxruntime +
  decode_outputs).

Serving overhead per segment = server CPU ms per segment - onnxruntime's CPU ms per segment:
everything but the model and the network (HTTP/gRPC framework, JSON/protobuf, validation,
queueing, features, decoding; the kernel's loopback work for the server's sockets is in its
stime too). "server minus pipeline" leaves features and decoding out as well (the protocol and
service layer alone). Also printed: batching on / off per concurrency, p50/p99 at half the peak
load (open loops at half the closed-loop throughput at the highest concurrency, measured right
before each open loop: Poisson arrivals from this process and, with the native tools, h2load's
fixed rate over 16 interleaved connections; bench/tail_bound.py gives the floor that Poisson
arrivals alone set), and 1 vs 2 workers (`--workers 2`, batching on), with the cores each run
kept busy (segments/s x CPU per segment of the server and of the load generator: wrk / h2load
or this process) and so the most a second worker can add on this machine. Figures are medians of
--repeats runs; the servers compared (on / off, 1 / 2 workers) run side by side and take turns
run by run, each repeat on fresh server processes (`--keep-servers`: the same ones throughout).
Closed loops come from wrk (HTTP) and h2load (gRPC) when both are installed
(`apt-get install wrk nghttp2-client`; `--load-generator`), which barely use CPU, each sending
one real segment (the median-sized one) on every request, and the references then use that
segment too; otherwise from this process (asyncio, cycling through the segments), as are the
Poisson open loops. `--map-source map_id` sends segments that name their recording's map
instead of carrying polylines (servers and references load it with `--maps`), the issue's
second way of sending a map. The servers run as separate processes (`python -m service serve`); only loopback
addresses are used, and every level is bounded in requests and seconds.
"""

from __future__ import annotations

import argparse
import asyncio
import gc
import json
import math
import os
import re
import resource
import shutil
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


def workers_in(extra: list[str], workers: int) -> int:
    """The worker count a server started with `--workers workers *extra` runs: the last
    `--workers` wins, as in argparse, so `extra` may name it (bench_service_ab's --server-args).
    A server must wait for every worker's 'ready', or a run measures one still warming up."""
    for i, arg in enumerate(extra):
        if arg == "--workers" and i + 1 < len(extra):
            workers = int(extra[i + 1])
        elif arg.startswith("--workers="):
            workers = int(arg.split("=", 1)[1])
    return workers


class Server:
    """`python -m service serve` with JSON logs in a temp file (ports from its 'listening' or, with
    --workers, 'supervisor' line; ready once every worker logged 'ready')."""

    def __init__(self, model: Path, extra: list[str], workers: int = 1, repo: Path = REPO) -> None:
        """`repo`: the tree whose `service` runs (bench_service_ab.py starts another one's)."""
        self.log = tempfile.NamedTemporaryFile("w+", suffix=".log", delete=False)  # noqa: SIM115 - lives with the server
        env = dict(os.environ, PYTHONPATH=str(repo))
        self.workers = workers_in(extra, workers)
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
                "--workers",
                str(workers),
                *extra,
            ],
            cwd=repo,
            env=env,
            stdout=self.log,
            stderr=subprocess.STDOUT,
        )
        self.http_port = self.grpc_port = 0
        self.pids = [self.proc.pid]

    def wait_ready(self, timeout_s: float = 600.0) -> Server:
        end = time.monotonic() + timeout_s
        ready: set[Any] = set()
        while time.monotonic() < end and len(ready) < self.workers:
            if self.proc.poll() is not None:
                raise RuntimeError("server exited:\n" + Path(self.log.name).read_text()[-3000:])
            for line in Path(self.log.name).read_text().splitlines():
                try:
                    rec = json.loads(line)
                except ValueError:
                    continue
                if rec.get("event") == "supervisor":
                    self.http_port, self.grpc_port = rec["http_port"], rec["grpc_port"]
                    self.pids = rec["pids"]
                elif rec.get("event") == "listening" and self.workers == 1:
                    self.http_port, self.grpc_port = rec["http_port"], rec["grpc_port"]
                if rec.get("event") == "ready":
                    ready.add(rec.get("pid", 0))
            time.sleep(0.2)
        if len(ready) < self.workers:
            raise TimeoutError("server not ready")
        return self

    def snapshot(self) -> dict[str, Any]:
        """What a run's row is the difference of: the server's /metrics counters (`stats`), the
        utime + stime (s) and minor page faults of the serving processes and their children (a
        --model-process worker's model process), all their threads, the host's ticks, and the
        CPU time of the load: this process (the Python client) and its finished children (wrk,
        h2load; the servers are reaped only when stopped)."""
        cpu = faults = 0
        for pid in with_descendants(self.pids):
            _comm, ticks, minflt = proc_stat(f"/proc/{pid}/stat")
            cpu, faults = cpu + ticks, faults + minflt
        return {"stats": self.stats(), "cpu_s": cpu / os.sysconf("SC_CLK_TCK"), "faults": faults,
                "host": host_ticks(), "load_cpu_s": load_cpu_s()}

    def stats(self) -> dict[str, float]:
        """Counters of the server's /metrics (summed over workers): batch sizes, agent rows, and
        with --model-process the batches decoded in the worker, in the child and alone."""
        import httpx

        out = {"batch_sum": 0.0, "batch_count": 0.0, "rows_real": 0.0, "rows_padding": 0.0,
               "failed_http": 0.0, "failed_grpc": 0.0, "decoded_worker": 0.0, "decoded_child": 0.0,
               "decoded_alone": 0.0}
        for line in httpx.get(f"http://127.0.0.1:{self.http_port}/metrics", timeout=10).text.splitlines():
            if line.startswith("riskscreen_requests_total{"):  # failed answers, per protocol
                labels, value = line.rsplit(" ", 1)
                # not failures: 200 / OK, and the calls a load generator leaves in flight when its
                # time is up (the client goes away: 499 / CANCELLED)
                for protocol, fine in (("http", ('"200"', '"499"')), ("grpc", ('"OK"', '"CANCELLED"'))):
                    if f'protocol="{protocol}"' in labels and not any(f"code={c}" in labels for c in fine):
                        out[f"failed_{protocol}"] += float(value)
            if line.startswith("riskscreen_batch_segments_sum"):
                out["batch_sum"] = float(line.split()[1])
            elif line.startswith("riskscreen_batch_segments_count"):
                out["batch_count"] = float(line.split()[1])
            elif line.startswith('riskscreen_batch_agent_rows_total{kind="real"}'):
                out["rows_real"] = float(line.split()[1])
            elif line.startswith('riskscreen_batch_agent_rows_total{kind="padding"}'):
                out["rows_padding"] = float(line.split()[1])
            elif line.startswith('riskscreen_model_process_decoded_batches_total{where="'):
                out[f"decoded_{line.split(chr(34))[1]}"] = float(line.split()[1])
        return out

    def stop(self) -> None:
        self.proc.terminate()
        try:
            self.proc.wait(60)
        except subprocess.TimeoutExpired:
            self.proc.kill()
        Path(self.log.name).unlink(missing_ok=True)


def proc_stat(stat_path: str) -> tuple[str, int, int]:
    """(comm, utime + stime in clock ticks, minor page faults) from a /proc stat file of a process
    or a thread; ("", 0, 0) once it is gone."""
    try:
        stat = Path(stat_path).read_text()
    except OSError:
        return "", 0, 0
    comm, rest = stat.split("(", 1)[1].rsplit(")", 1)
    fields = rest.split()
    return comm, int(fields[11]) + int(fields[12]), int(fields[7])


def host_ticks(stat_text: str | None = None) -> tuple[int, int]:
    """(steal, all) clock ticks of the machine's CPUs so far, from /proc/stat's `cpu` line; (0, 0)
    where it cannot be read. Steal is time the hypervisor gave this VM's runnable CPUs to someone
    else: on a shared host it comes and goes (on 2026-12-21 it went from about 0 to 20% of the
    CPU within minutes, and the in-process references ran 2-3x slower meanwhile), so every row
    carries it and absolute figures (the ms bars) are read against it."""
    try:
        text = Path("/proc/stat").read_text() if stat_text is None else stat_text
    except OSError:
        return 0, 0
    fields = text.split("\n", 1)[0].split()
    if not fields or fields[0] != "cpu" or len(fields) < 9:
        return 0, 0
    ticks = [int(f) for f in fields[1:9]]  # user nice system idle iowait irq softirq steal
    return ticks[7], sum(ticks)


def steal_percent(before: tuple[int, int], after: tuple[int, int]) -> float:
    """Share of the machine's CPU time stolen by the hypervisor between two host_ticks()."""
    spent = after[1] - before[1]
    return 100.0 * (after[0] - before[0]) / spent if spent > 0 else float("nan")


def load_cpu_s() -> float:
    """CPU seconds of this process and of its children that have ended (wrk and h2load runs)."""
    mine, ended = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return mine.ru_utime + mine.ru_stime + ended.ru_utime + ended.ru_stime


def with_descendants(pids: list[int]) -> list[int]:
    """`pids` and every live process below them (/proc/<pid>/task/<tid>/children: a child belongs
    to the thread that started it)."""
    from service_support import child_pids

    out, todo = [], list(pids)
    while todo:
        pid = todo.pop()
        out.append(pid)
        todo += child_pids(pid)
    return out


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


async def _open_loop(send, payloads: list[Any], rate: float, requests: int, max_seconds: float, cap: int):
    """Open loop: requests start at Poisson arrivals of `rate` per second (at most `cap` at once)."""
    rng = np.random.default_rng(0)
    latencies: list[float] = []
    errors = 0
    slots = asyncio.Semaphore(cap)

    async def one(i: int) -> None:
        nonlocal errors
        t0 = time.perf_counter()
        try:
            await send(payloads[i % len(payloads)])
            latencies.append(time.perf_counter() - t0)
        except Exception:  # noqa: BLE001 - counted and reported
            errors += 1
        finally:
            slots.release()

    tasks = []
    start = time.perf_counter()
    due = start
    for i in range(requests):
        due += rng.exponential(1.0 / rate)
        if due - start > max_seconds:
            break
        await asyncio.sleep(max(0.0, due - time.perf_counter()))
        await slots.acquire()
        tasks.append(asyncio.ensure_future(one(i)))
    await asyncio.gather(*tasks)
    return latencies, time.perf_counter() - start, errors


class Client:
    """One protocol's way to send one segment, over `concurrency` connections (HTTP) or a channel."""

    def __init__(self, protocol: str, server: Server, segments: list[dict]) -> None:
        self.protocol, self.server = protocol, server
        if protocol == "http":
            self.payloads: list[Any] = [json.dumps(s).encode() for s in segments]
        else:
            from service.client import pb2
            from service.convert import dict_to_segment

            self.payloads = [pb2.ScoreRequest(segments=[dict_to_segment(pb2, s)]) for s in segments]

    async def __aenter__(self) -> Client:
        if self.protocol == "http":
            self.pool: asyncio.Queue[RawHttpConnection] = asyncio.Queue()
            self.conns: list[RawHttpConnection] = []
        else:
            import grpc

            from service.client import pb2_grpc

            # one channel per client so that, with --workers, connections spread over the workers
            self.channels: list[Any] = []
            self.stubs: asyncio.Queue[Any] = asyncio.Queue()
            self._grpc, self._pb2_grpc = grpc, pb2_grpc
        return self

    async def connections(self, n: int) -> None:
        if self.protocol == "http":
            while len(self.conns) < n:
                conn = await RawHttpConnection.open("127.0.0.1", self.server.http_port)
                self.conns.append(conn)
                self.pool.put_nowait(conn)
        else:
            while len(self.channels) < n:
                ch = self._grpc.aio.insecure_channel(
                    f"127.0.0.1:{self.server.grpc_port}", options=[("grpc.use_local_subchannel_pool", 1)]
                )
                self.channels.append(ch)
                self.stubs.put_nowait(self._pb2_grpc.RiskScorerStub(ch))

    async def send(self, payload: Any) -> None:
        if self.protocol == "http":
            conn = await self.pool.get()
            try:
                status = await conn.post("/score", payload)
            finally:
                self.pool.put_nowait(conn)
            if status != 200:
                raise RuntimeError(f"HTTP {status}")
        else:
            stub = await self.stubs.get()
            try:
                await stub.Score(payload, timeout=60)
            finally:
                self.stubs.put_nowait(stub)

    async def __aexit__(self, *exc: Any) -> None:
        if self.protocol == "http":
            for c in self.conns:
                c.close()
        else:
            for ch in self.channels:
                await ch.close()


def _summary(before: dict, after: dict, lat: list[float], wall: float, errors: int) -> dict[str, float]:
    p50, p99 = (float(np.percentile(lat, q)) if lat else float("nan") for q in (50, 99))
    return _summary_of(before, after, len(lat), wall, p50, p99, errors)


def _summary_of(before: dict, after: dict, done: int, wall: float, p50_s: float, p99_s: float,
                errors: int) -> dict[str, float]:
    """One run's row from the server's snapshots before and after it (Server.snapshot):
    client-side throughput and latency, server-side batches, padding, CPU and minor page faults,
    and the host's steal (% of the machine's CPU time) during the run."""
    b, a = before["stats"], after["stats"]
    batches = a["batch_count"] - b["batch_count"]
    segs = a["batch_sum"] - b["batch_sum"]
    real = a["rows_real"] - b["rows_real"]
    pad = a["rows_padding"] - b["rows_padding"]
    cpu, faults = after["cpu_s"] - before["cpu_s"], after["faults"] - before["faults"]
    return {
        "throughput": done / wall,
        "p50_ms": 1000 * p50_s,
        "p99_ms": 1000 * p99_s,
        "mean_batch": segs / batches if batches else float("nan"),
        "padding": 100.0 * pad / (real + pad) if real + pad else float("nan"),
        "cpu_ms": 1000.0 * cpu / segs if segs else float("nan"),
        "errors": errors,
        "steal": steal_percent(before["host"], after["host"]),
        "faults": faults / segs if segs else float("nan"),
        "load_cpu_ms": 1000.0 * (after["load_cpu_s"] - before["load_cpu_s"]) / done if done else float("nan"),
    }


async def run_level(
    protocol: str, server: Server, segments: list[dict], concurrency: int, requests: int, max_seconds: float
) -> dict[str, float]:
    async with Client(protocol, server, segments) as client:
        await client.connections(concurrency)
        await _drive(client.send, client.payloads, min(concurrency, 4), 8, 10)  # warm the connections
        before = server.snapshot()
        lat, wall, errors = await _drive(client.send, client.payloads, concurrency, requests, max_seconds)
        return _summary(before, server.snapshot(), lat, wall, errors)


async def run_open(
    protocol: str, server: Server, segments: list[dict], rate: float, requests: int, max_seconds: float
) -> dict[str, float]:
    async with Client(protocol, server, segments) as client:
        await client.connections(64)
        await _drive(client.send, client.payloads, 4, 8, 10)
        before = server.snapshot()
        lat, wall, errors = await _open_loop(client.send, client.payloads, rate, requests, max_seconds, 64)
        return _summary(before, server.snapshot(), lat, wall, errors)


NATIVE_TOOLS = {"http": "wrk", "grpc": "h2load"}
OPEN_LOOP_CLIENTS = 16  # connections of the native open loop (each far below one request in flight)
GRPC_SCORE_PATH = "/riskscreen.v1.RiskScorer/Score"


def by_map_id(recording: Path, segments: list[dict]) -> tuple[Path, list[dict]]:
    """The segments naming their recording's map by map_id instead of carrying polylines, and a
    folder holding only that map (for --maps: the server crops the whole map per segment)."""
    from model.maps import MAP_SUFFIX, find_map

    scenario = recording.parent.name
    found = find_map(scenario, recording, None)
    if found is None:
        raise SystemExit(f"--map-source map_id: no map found for {scenario}")
    folder = Path(tempfile.mkdtemp(prefix="bench-maps-"))
    (folder / f"{scenario}{MAP_SUFFIX}").symlink_to(Path(found).resolve())
    return folder, [{**{k: v for k, v in seg.items() if k != "map"}, "map_id": scenario} for seg in segments]


def median_segment(segments: list[dict]) -> dict:
    """The median-sized segment (by agents; the first of equals), which the native loads send."""
    return sorted(segments, key=lambda s: len(s["agents"]))[len(segments) // 2]


def native_load(choice: str, segments: list[dict]) -> NativeLoad | None:
    """--load-generator: wrk + h2load sending the median segment ("native", or "auto" when both are
    installed), or None for this process's asyncio client ("python")."""
    if choice == "python" or (choice == "auto" and not NativeLoad.available()):
        return None
    if not NativeLoad.available():
        raise SystemExit("--load-generator native needs wrk and h2load (Debian: wrk nghttp2-client)")
    return NativeLoad(median_segment(segments))


def server_buckets(max_batch: int) -> dict:
    """The shape buckets a server with default settings pads to (what Reference must pad to)."""
    from service.config import ServiceConfig

    d = ServiceConfig()
    return {"max_batch": max_batch, "batch": d.batch_buckets, "agents": d.agent_buckets,
            "polylines": d.polyline_buckets}


class NativeLoad:
    """Closed loops from load generators written in C that barely use CPU (the issue's ask: on 2
    cores a Python client takes CPU from the server it measures): wrk for HTTP (a Lua script
    POSTs one JSON body) and h2load for gRPC (one length-prefixed ScoreRequest frame over h2c,
    per-request times from its --log-file). Both send the same one segment on every request; h2load
    cannot read gRPC's status, so the server's request counters tell the failures."""

    def __init__(self, segment: dict) -> None:
        from service.client import pb2
        from service.convert import dict_to_segment

        self.dir = Path(tempfile.mkdtemp(prefix="bench-load-"))
        message = pb2.ScoreRequest(segments=[dict_to_segment(pb2, segment)]).SerializeToString()
        (self.dir / "score.grpc").write_bytes(b"\x00" + len(message).to_bytes(4, "big") + message)
        (self.dir / "score.json").write_text(json.dumps(segment))
        (self.dir / "post.lua").write_text(
            'wrk.method = "POST"\nwrk.headers["Content-Type"] = "application/json"\n'
            f'local f = io.open("{self.dir / "score.json"}", "rb")\nwrk.body = f:read("*a")\nf:close()\n'
        )

    def close(self) -> None:
        shutil.rmtree(self.dir, ignore_errors=True)

    @staticmethod
    def available() -> bool:
        return all(shutil.which(tool) for tool in NATIVE_TOOLS.values())

    def _command(self, protocol: str, server: Server, clients: int, seconds: float, log: Path) -> list[str]:
        if protocol == "http":
            return ["wrk", "-t1", f"-c{clients}", f"-d{seconds:g}s", "--latency", "--timeout", "30s",
                    "-s", str(self.dir / "post.lua"), f"http://127.0.0.1:{server.http_port}/score"]
        return ["h2load", f"-c{clients}", "-m1", f"-D{seconds:g}", "-d", str(self.dir / "score.grpc"),
                "-H", "content-type: application/grpc", "-H", "te: trailers", f"--log-file={log}",
                f"http://127.0.0.1:{server.grpc_port}{GRPC_SCORE_PATH}"]

    def _open_command(self, protocol: str, server: Server, rate: float, seconds: float,
                      log: Path) -> list[str]:
        """h2load at a fixed request rate: OPEN_LOOP_CLIENTS connections, each sending rate / clients
        requests per second, opened one every 1 / rate seconds so that their schedules interleave
        (all opened at once, they would send in bursts of OPEN_LOOP_CLIENTS); HTTP/1.1 for HTTP
        (one request in flight per connection with -d), h2c for gRPC. -r excludes -D, so the run is
        bounded by its request count, rate x seconds."""
        per_client = max(rate / OPEN_LOOP_CLIENTS, 0.01)
        requests = max(OPEN_LOOP_CLIENTS, int(rate * seconds))
        stagger_ms = max(1, round(1000.0 / rate))
        common = ["h2load", f"-c{OPEN_LOOP_CLIENTS}", "-m1", f"--rps={per_client:.3f}", f"-n{requests}",
                  "-r1", f"--rate-period={stagger_ms}ms", f"--log-file={log}"]
        if protocol == "http":
            return [*common, "--h1", "-d", str(self.dir / "score.json"),
                    "-H", "content-type: application/json", f"http://127.0.0.1:{server.http_port}/score"]
        return [*common, "-d", str(self.dir / "score.grpc"), "-H", "content-type: application/grpc",
                "-H", "te: trailers", f"http://127.0.0.1:{server.grpc_port}{GRPC_SCORE_PATH}"]

    def run(self, protocol: str, server: Server, clients: int, seconds: float) -> dict[str, float]:
        """A closed loop of `clients` (wrk for HTTP, h2load for gRPC)."""
        return self._measure(protocol, server, clients, seconds, rate=None)

    def run_open(self, protocol: str, server: Server, rate: float, seconds: float) -> dict[str, float]:
        """An open loop at `rate` requests per second (h2load --rps for both protocols)."""
        return self._measure(protocol, server, OPEN_LOOP_CLIENTS, seconds, rate=rate)

    def _measure(self, protocol: str, server: Server, clients: int, seconds: float,
                 rate: float | None) -> dict[str, float]:
        log = self.dir / "h2load.log"
        warm = self._command(protocol, server, min(clients, 4), 1, log)
        subprocess.run(warm, capture_output=True, text=True, check=True, timeout=120)
        log.unlink(missing_ok=True)  # h2load appends to its log
        command = (self._command(protocol, server, clients, seconds, log) if rate is None
                   else self._open_command(protocol, server, rate, seconds, log))
        before = server.snapshot()
        out = subprocess.run(command, capture_output=True, text=True, check=True,
                             timeout=seconds + 120).stdout
        after = server.snapshot()
        failed = after["stats"][f"failed_{protocol}"] - before["stats"][f"failed_{protocol}"]
        if protocol == "http" and rate is None:
            done, wall, p50, p99, errors = _parse_wrk(out)
        else:
            done, wall, p50, p99, errors = _parse_h2load(out, log)
        return _summary_of(before, after, done, wall, p50, p99, max(errors, int(failed)))


_WRK_UNITS = {"us": 1e-6, "ms": 1e-3, "s": 1.0, "m": 60.0}


def _wrk_seconds(text: str) -> float:
    if text == "nan":
        return math.nan
    number = text.rstrip("usm")
    return float(number) * _WRK_UNITS[text[len(number):]]


def _parse_wrk(out: str) -> tuple[int, float, float, float, int]:
    """wrk --latency's report -> (requests, seconds, p50 s, p99 s, errors)."""
    done, wall = re.search(r"(\d+) requests in ([\d.]+\w+),", out).groups()
    pct = dict(re.findall(r"^\s+(50|99)(?:\.0+)?%\s+(\S+)\s*$", out, re.M))
    errors = sum(int(n) for n in re.findall(r"(?:connect|read|write|timeout) (\d+)", out))
    bad = re.search(r"Non-2xx or 3xx responses: (\d+)", out)
    if not {"50", "99"} <= pct.keys():  # seen once: report the run instead of losing the table
        print(f"  wrk printed no latency percentiles; its output:\n{out}", file=sys.stderr, flush=True)
    return (int(done), _wrk_seconds(wall), _wrk_seconds(pct.get("50", "nan")),
            _wrk_seconds(pct.get("99", "nan")), errors + (int(bad.group(1)) if bad else 0))


def _parse_h2load(out: str, log: Path) -> tuple[int, float, float, float, int]:
    """h2load's summary and --log-file (start us, status, duration us per request) -> as _parse_wrk."""
    rows = [line.split("\t") for line in log.read_text().splitlines() if line.strip()]
    durations = [int(r[2]) / 1e6 for r in rows if r[1].startswith("2")]
    starts = [int(r[0]) / 1e6 for r in rows]
    ends = [int(r[0]) / 1e6 + int(r[2]) / 1e6 for r in rows]
    wall = max(ends) - min(starts) if rows else float("nan")
    failed, errored, timeout = (int(v) for v in re.search(
        r"(\d+) failed, (\d+) errored, (\d+) timeout", out).groups())
    p50, p99 = (float(np.percentile(durations, q)) if durations else float("nan") for q in (50, 99))
    return len(durations), wall, p50, p99, failed + errored + timeout + (len(rows) - len(durations))


class Reference:
    """The same work without the server, on batches of a given size padded like the server pads
    (segments grouped by agent bucket, as the batcher groups them): onnxruntime alone on prebuilt
    features, and the whole in-process pipeline (model.features + onnxruntime + decode_outputs,
    what the server's model thread runs)."""

    def __init__(self, model: Path, segments: list[dict], buckets: dict,
                 maps_dir: Path | None = None, intra_op_threads: int | None = None) -> None:
        """`intra_op_threads`: onnxruntime's threads; None = as a one-worker server sets them
        (`service.config.default_intra_op_threads`), 0 = onnxruntime's default."""
        from service.config import load_service_config
        from service.core import ScoringCore, load_maps
        from service.metrics import Metrics
        from service.runtime import ModelRuntime, pick_bucket

        self.rt = ModelRuntime(
            model,
            providers=("CPUExecutionProvider",),
            intra_op_threads=server_threads() if intra_op_threads is None else intra_op_threads,
            max_batch_segments=buckets["max_batch"],
            batch_buckets=buckets["batch"],
            agent_buckets=buckets["agents"],
            polyline_buckets=buckets["polylines"],
        )
        self.core = ScoringCore(
            load_service_config(overrides={"model": str(model)}, environ={}), self.rt, Metrics(),
            maps=load_maps(str(maps_dir)) if maps_dir is not None else None,
        )
        segs = [self.core.prepare(s)[0] for s in segments]
        self.segs = sorted(segs, key=lambda s: pick_bucket(s.num_agents, self.rt.buckets.agents))
        self._feeds: dict[int, list[dict]] = {}

    def groups(self, batch: int) -> list[list[Any]]:
        from service.runtime import pick_bucket

        by_bucket: dict[int, list[Any]] = {}
        for seg in self.segs:
            by_bucket.setdefault(pick_bucket(seg.num_agents, self.rt.buckets.agents), []).append(seg)
        out = []
        for group in by_bucket.values():
            out += [group[i : i + batch] for i in range(0, len(group) - batch + 1, batch)]
        return out or [self.segs[:batch]]

    def feeds(self, batch: int) -> list[dict]:
        from model.features import build_features
        from service.runtime import pad_batch, pick_bucket

        if batch not in self._feeds:
            out = []
            for g in self.groups(batch):
                fb, _ = build_features(g, self.rt.feature_config)
                n = pick_bucket(fb["agent_mask"].shape[1], self.rt.buckets.agents)
                m = pick_bucket(fb["map_mask"].shape[1], self.rt.buckets.polylines)
                out.append(pad_batch(fb, pick_bucket(len(g), self.rt.buckets.batch), n, m))
            for f in out[:2]:
                self.rt.run(f)
            self._feeds[batch] = out
        return self._feeds[batch]

    def measure(self, batch: int, seconds: float) -> dict[str, float]:
        """segments/s and CPU ms per segment of onnxruntime alone and of the in-process pipeline."""
        feeds = self.feeds(batch)
        done, t0, c0 = 0, time.perf_counter(), time.process_time()
        while time.perf_counter() - t0 < seconds:
            for f in feeds:
                self.rt.run(f)
                done += batch
        ort = {"ceiling": done / (time.perf_counter() - t0)}
        ort["ort_cpu_ms"] = 1000 * (time.process_time() - c0) / done
        groups = self.groups(batch)
        done, t0, c0 = 0, time.perf_counter(), time.process_time()
        while time.perf_counter() - t0 < seconds:
            for g in groups:
                self.rt.score(g, self.core.top_k)
                done += len(g)
        ort["pipeline"] = done / (time.perf_counter() - t0)
        ort["pipeline_cpu_ms"] = 1000 * (time.process_time() - c0) / done
        return ort


def server_threads() -> int:
    """onnxruntime threads of a one-worker server of this checkout (imported only when asked for:
    bench_pipeline_ab passes its count to an older tree's Reference, whose service lacks it)."""
    from service.config import default_intra_op_threads

    return default_intra_op_threads(1)


def _with_reference(r: dict[str, float], reference: Reference, seconds: float) -> dict[str, float]:
    b = max(1, int(round(r["mean_batch"]))) if np.isfinite(r["mean_batch"]) else 1
    r.update(reference.measure(b, seconds))
    r["of_ceiling"] = 100.0 * r["throughput"] / r["ceiling"]
    r["of_pipeline"] = 100.0 * r["throughput"] / r["pipeline"]
    r["overhead_ms"] = r["cpu_ms"] - r["ort_cpu_ms"]  # everything but onnxruntime and the network
    r["service_ms"] = r["cpu_ms"] - r["pipeline_cpu_ms"]  # protocol, validation, queueing
    return r


def _median(runs: list[dict[str, float]]) -> dict[str, float]:
    return {k: statistics.median(r[k] for r in runs) for k in runs[0]}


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
    ap.add_argument("--workers-concurrency", type=int, default=32, help="clients of the 1 vs 2 workers runs")
    ap.add_argument("--server-args", default="",
                    help="more flags for every server started, space-separated (e.g. "
                         "--server-args=--model-process)")
    ap.add_argument("--skip", default="", help="leave out (comma list): batching-off, half-load, workers")
    ap.add_argument("--keep-servers", action="store_true",
                    help="one server process per setting for all repeats (default: fresh ones every repeat)")
    ap.add_argument("--map-source", choices=("inline", "map_id"), default="inline",
                    help="segments carry their (prepared) map polylines inline, or name the recording's "
                         "map by map_id (the servers and the references load it with --maps)")
    ap.add_argument("--quick", action="store_true", help="200 requests, 3 s, 1 repeat per level")
    ap.add_argument("--load-generator", choices=("auto", "native", "python"), default="auto",
                    help="closed loops from wrk + h2load (native), this process (python), or native "
                         "when both tools are installed (auto)")
    args = ap.parse_args()
    if args.quick:
        args.requests, args.seconds, args.repeats, args.reference_seconds = 200, 3.0, 1, 1.0
    skip = set(filter(None, args.skip.split(",")))
    levels = [int(c) for c in args.concurrency.split(",")]
    protocols = args.protocols.split(",")
    model = pick_model(args.model)
    args.model = str(model)  # the model actually benchmarked (print_tables and the bars name it)
    from service_support import real_segments

    segments = real_segments(Path(args.recording), args.segments)
    maps_dir = None
    if args.map_source == "map_id":
        maps_dir, segments = by_map_id(Path(args.recording), segments)
    agents = [len(s["agents"]) for s in segments]
    args.native = native_load(args.load_generator, segments)
    if args.native is not None:  # the references and the open loops use its one segment as well
        segments = [median_segment(segments)] * len(segments)
    generator = "wrk (HTTP) and h2load (gRPC), one segment" if args.native else "this process (asyncio)"
    print(
        f"model {model.name}, {len(segments)} real segments from {Path(args.recording).name} "
        f"(agents per segment: median {statistics.median(agents)}, max {max(agents)}), "
        f"cpu cores {os.cpu_count()}, load average at start {os.getloadavg()[0]:.1f}; closed loops from "
        f"{generator}; maps {'by map_id' if maps_dir else 'inline'}; more server flags: "
        f"{args.server_args or 'none'}",
        flush=True,
    )
    buckets = server_buckets(args.max_batch_segments)
    on = ["--max-batch-segments", str(args.max_batch_segments)]
    on += ["--max-queue-delay-ms", str(args.max_queue_delay_ms), *args.server_args.split()]
    off = ["--max-batch-segments", "1", "--max-queue-delay-ms", "0", *args.server_args.split()]
    settings = {"on": on, "off": off}
    if maps_dir is not None:
        on += ["--maps", str(maps_dir)]
        settings["off"] += ["--maps", str(maps_dir)]
    if "batching-off" in skip:
        del settings["off"]
    reference = Reference(model, segments, buckets, maps_dir)  # onnxruntime threads as the server
    rows: list[dict] = []
    half: list[dict] = []
    workers: list[dict] = []
    freeze_client_heap()
    args.host_start = host_ticks()
    try:
        run_phases(
            args, model, segments, reference, settings, on, levels, protocols, skip, rows, half, workers
        )
    except KeyboardInterrupt:  # e.g. `timeout -s INT`: print what was measured so far
        print("interrupted: the tables below hold the levels measured before", flush=True)
    finally:
        if args.native is not None:
            args.native.close()
    print_tables(rows, half, workers, args)


def freeze_client_heap() -> None:
    """Keep this process's start-up objects (numba's, onnxruntime's, the references') out of the
    garbage collector's full scans, as the server does (service.server.freeze_startup_heap): the
    asyncio client's latencies must not include its own 50-100 ms collections."""
    gc.collect()
    gc.freeze()


def run_phases(args, model, segments, reference, settings, on, levels, protocols, skip, rows, half, workers):
    """The measured phases (closed loops, half-load open loops, workers); appends to the lists.

    The servers being compared (batching on and off; 1 and 2 workers) run side by side and take
    turns run by run, so that a drift in the machine's speed (it moves by 1.5x within a day here)
    falls on both alike instead of on whichever was measured later. Repeats are the outer loop
    (every cell once per repeat), and each repeat starts fresh server processes unless
    --keep-servers: one process keeps a speed of its own for minutes (two of the same code
    differed by 1.06 at one client, repeat after repeat), which pairing within a repeat does
    not cancel and fresh processes average out."""
    measured: dict[tuple[str, str, int], dict] = {}
    cells = [(p, c) for p in protocols for c in levels]

    def closed(server, cell):  # each run with its reference measured right after it
        protocol, c = cell
        row = closed_loop(args, protocol, server, segments, c)
        return _with_reference(row, reference, args.reference_seconds)

    runs = take_turns(lambda: {name: Server(model, extra) for name, extra in settings.items()}, args.repeats,
                       closed, cells, fresh=not args.keep_servers)
    for protocol, c in cells:
        for name in settings:
            mine = runs[(name, (protocol, c))]
            row = _median(mine)
            row.update(protocol=protocol, batching=name, concurrency=c)
            measured[(name, protocol, c)] = row
            _print_row(row)
        if "on" in settings and "off" in settings:  # each repeat's two servers ran one after the other
            measured[("on", protocol, c)]["paired_on_off"] = [
                a["throughput"] / b["throughput"]
                for a, b in zip(runs[("on", (protocol, c))], runs[("off", (protocol, c))], strict=True)]
    rows += [measured[(name, p, c)] for name in settings for p in protocols for c in levels]
    if "on" in settings and "half-load" not in skip:
        server = Server(model, settings["on"])
        try:
            server.wait_ready()
            for protocol in protocols:
                for h in _half_load(args, server, protocol, segments, max(levels)):
                    half.append(h)
                    print(f"  {protocol} open loop at {h['rate']:.1f} seg/s (half peak, {h['arrivals']}): "
                          f"p50 {h['p50_ms']:.1f} ms, p99 {h['p99_ms']:.1f} ms", flush=True)
        finally:
            server.stop()
    if "workers" not in skip:
        def pool_run(server, protocol):
            return closed_loop(args, protocol, server, segments, args.workers_concurrency)

        runs_w = take_turns(lambda: {n: Server(model, on, workers=n) for n in (1, 2)}, args.repeats,
                             pool_run, protocols, fresh=not args.keep_servers)
        for protocol in protocols:
            for n in (1, 2):
                w = _median(runs_w[(n, protocol)])
                w.update(protocol=protocol, workers=n)
                workers.append(w)
                print(f"  {protocol} workers={n} c={args.workers_concurrency}: "
                      f"{w['throughput']:.1f} seg/s, p50 {w['p50_ms']:.1f} ms, p99 {w['p99_ms']:.1f} ms",
                      flush=True)


def take_turns(start_servers, repeats: int, run, cells: list, fresh: bool = True) -> dict:
    """{(server name, cell): [run(server, cell) for each repeat]}. Each repeat measures every cell
    on every server, the servers taking turns within each cell, in the reverse order every other
    repeat (as bench_service_ab does), so that going first or second in a pair is no one
    server's lot (with the order fixed, gRPC's batching on / off at one client, where both take
    the same path, read 0.88-0.95 run after run). `start_servers()` -> {name: Server}, started
    for every repeat when `fresh` (else once), all ready before any is loaded, and stopped
    after it."""
    out: dict = {}
    servers: dict = {}
    try:
        for rep in range(repeats):
            if fresh or not servers:
                stop_all(servers)  # (stopping is idempotent: the finally may stop them again)
                servers = start_ready(start_servers)
            names = list(servers) if rep % 2 == 0 else list(servers)[::-1]
            for cell in cells:
                for name in names:
                    out.setdefault((name, cell), []).append(run(servers[name], cell))
            print(f"  repeat {rep + 1} of {repeats} done {time.strftime('%H:%M:%S')}", flush=True)
    finally:
        stop_all(servers)
    return out


def start_ready(start_servers) -> dict:
    """start_servers() with every server ready; all stopped if one fails to start."""
    servers = start_servers()
    try:
        for server in servers.values():
            server.wait_ready()
    except BaseException:
        stop_all(servers)
        raise
    return servers


def stop_all(servers: dict) -> None:
    for server in servers.values():
        server.stop()


ARRIVALS_POISSON = "Poisson, this process"
ARRIVALS_FIXED = f"fixed rate, h2load x {OPEN_LOOP_CLIENTS}"


def _half_load(args, server: Server, protocol: str, segments: list[dict], clients: int) -> list[dict]:
    """p50/p99 of open loops at half the peak, the peak measured right before each open loop (a
    closed loop of `clients`), so that a change in the machine's speed since the closed-loop rows
    cannot put "half" near saturation. Two arrival processes at the same rate, one after the
    other: Poisson arrivals from this process's asyncio client (which shares the server's cores),
    and, with the native load generators, h2load's fixed per-connection rate (little CPU; the
    spread of wrk2-style benchmarks). Medians over --repeats; `rate` is the median rate."""
    runs: dict[str, list[dict]] = {ARRIVALS_POISSON: []}
    if args.native is not None:
        runs[ARRIVALS_FIXED] = []
    rates = []
    for _ in range(args.repeats):
        peak = closed_loop(args, protocol, server, segments, clients)
        rates.append(peak["throughput"] / 2)
        runs[ARRIVALS_POISSON].append(
            asyncio.run(run_open(protocol, server, segments, rates[-1], args.requests, args.seconds)))
        if args.native is not None:
            runs[ARRIVALS_FIXED].append(args.native.run_open(protocol, server, rates[-1], args.seconds))
    out = []
    for arrivals, mine in runs.items():
        h = _median(mine)
        h.update(protocol=protocol, rate=statistics.median(rates), arrivals=arrivals)
        out.append(h)
    return out


def closed_loop(args, protocol: str, server: Server, segments: list[dict], clients: int) -> dict[str, float]:
    """One closed-loop run: wrk / h2load when `args.native` is set, else this process's clients."""
    if args.native is not None:
        return args.native.run(protocol, server, clients, args.seconds)
    return asyncio.run(run_level(protocol, server, segments, clients, args.requests, args.seconds))


def _print_row(row: dict) -> None:
    print(
        f"  {row['protocol']} batching={row['batching']} c={row['concurrency']}: "
        f"{row['throughput']:.1f} seg/s "
        f"({row['of_ceiling']:.0f}% of onnxruntime alone {row['ceiling']:.1f}), "
        f"p50 {row['p50_ms']:.1f} ms, p99 {row['p99_ms']:.1f} ms, "
        f"batch {row['mean_batch']:.1f}, "
        f"padding {row['padding']:.0f}%, server cpu {row['cpu_ms']:.2f} ms/seg, "
        f"overhead {row['overhead_ms']:.2f} ms/seg, errors {row['errors']:.0f}, "
        f"host steal {row['steal']:.0f}%",
        flush=True,
    )


def print_tables(rows: list[dict], half: list[dict], workers: list[dict], args: argparse.Namespace) -> None:
    print()
    print(f"load average at the end: {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores; host steal over "
          f"the whole run {steal_percent(args.host_start, host_ticks()):.1f}% of the CPU time (each row's "
          "own in its last column; rows with more are slowed by the host, not by the code)")
    print(
        "| protocol | batching | clients | segments/s | p50 ms | p99 ms | mean batch | padding | "
        "onnxruntime alone (seg/s) | of that | pipeline in-process (seg/s) | of that | "
        "server CPU ms/seg | onnxruntime CPU ms/seg | overhead ms/seg | pipeline CPU ms/seg | "
        "server minus pipeline ms/seg | host steal |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(
            f"| {r['protocol']} | {r['batching']} | {r['concurrency']} | {r['throughput']:.1f} | "
            f"{r['p50_ms']:.1f} | {r['p99_ms']:.1f} | {r['mean_batch']:.1f} | {r['padding']:.0f}% | "
            f"{r['ceiling']:.1f} | {r['of_ceiling']:.0f}% | {r['pipeline']:.1f} | {r['of_pipeline']:.0f}% | "
            f"{r['cpu_ms']:.2f} | {r['ort_cpu_ms']:.2f} | {r['overhead_ms']:.2f} | "
            f"{r['pipeline_cpu_ms']:.2f} | {r['service_ms']:.2f} | {r['steal']:.0f}% |"
        )
    keyed = {(r["protocol"], r["batching"], r["concurrency"]): r for r in rows}
    pairs = [(p, c) for (p, b, c) in keyed if b == "on" and (p, "off", c) in keyed]
    if pairs:
        print()
        print("| protocol | clients | batching on (seg/s) | off (seg/s) | on / off | "
              "on / off of each repeat |")
        print("|---|---|---|---|---|---|")
        for p, c in pairs:
            a, b = keyed[(p, "on", c)]["throughput"], keyed[(p, "off", c)]["throughput"]
            paired = " ".join(f"{x:.2f}" for x in keyed[(p, "on", c)].get("paired_on_off", []))
            print(f"| {p} | {c} | {a:.1f} | {b:.1f} | {a / b:.2f} | {paired} |")
    if half:
        print()
        print("| protocol | arrivals | open-loop rate (half peak, seg/s) | p50 ms | p99 ms | p99 / p50 |")
        print("|---|---|---|---|---|---|")
        for h in half:
            print(f"| {h['protocol']} | {h['arrivals']} | {h['rate']:.1f} | {h['p50_ms']:.1f} | "
                  f"{h['p99_ms']:.1f} | {h['p99_ms'] / h['p50_ms']:.2f} |")
    if workers:
        print()
        c = args.workers_concurrency
        print(f"| protocol | 1 worker (seg/s) | 2 workers (seg/s) | 2 / 1 | cores busy, 1 worker: server + "
              f"load generator | 2 workers | host steal, 2 workers | most 2 workers gain on {os.cpu_count()} "
              f"cores at 1 worker's CPU per segment | clients {c} |")
        print("|---|---|---|---|---|---|---|---|---|")
        by = {(w["protocol"], w["workers"]): w for w in workers}
        for p in dict.fromkeys(w["protocol"] for w in workers):
            if (p, 1) in by and (p, 2) in by:
                one, two = by[(p, 1)], by[(p, 2)]
                gain = two["throughput"] / one["throughput"]
                print(f"| {p} | {one['throughput']:.1f} | {two['throughput']:.1f} | {gain:.2f} | "
                      f"{_cores_text(one)} | {_cores_text(two)} | {two['steal']:.0f}% | "
                      f"{workers_ceiling(one, steal_percent=two['steal']):.2f} | |")
    print_bars(rows, half, workers, workers_bar=1.7 if "tiny" in Path(args.model).name else 1.4)


def busy_cores(row: dict) -> tuple[float, float]:
    """(server, load generator) cores a run kept busy: segments/s x CPU seconds per segment."""
    return row["throughput"] * row["cpu_ms"] / 1000.0, row["throughput"] * row["load_cpu_ms"] / 1000.0


def workers_ceiling(one_worker: dict, cores: int | None = None, steal_percent: float = 0.0) -> float:
    """The most that more workers can multiply a one-worker run's throughput by on `cores` cores
    (less the share the host steals) at the same CPU per segment, server and load generator: a
    worker whose event loop and model thread run on two cores at once already keeps more than
    one busy, and the rest is all the others can have."""
    server, load = busy_cores(one_worker)
    steal = steal_percent if math.isfinite(steal_percent) else 0.0
    return (cores or os.cpu_count() or 1) * (1.0 - steal / 100.0) / (server + load)


def _cores_text(row: dict) -> str:
    server, load = busy_cores(row)
    return f"{server + load:.2f} = {server:.2f} + {load:.2f}"


def print_bars(rows: list[dict], half: list[dict], workers: list[dict], workers_bar: float) -> None:
    """Issue 13's bars against this run's figures (met / not met / not measured); `workers_bar`:
    the 1 -> 2 workers bar, 1.7x for the tiny test network and 1.4x for the bundled model."""

    def verdict(ok: bool | None) -> str:
        return "not measured" if ok is None else ("met" if ok else "NOT met")

    print()
    print("bars (issue 13):")
    for protocol, bar in (("grpc", 2.0), ("http", 4.0)):
        mine = [r["overhead_ms"] for r in rows if r["protocol"] == protocol and r["batching"] == "on"
                and r["concurrency"] >= 8]
        value = statistics.median(mine) if mine else float("nan")
        print(f"  serving overhead {protocol} <= {bar} ms/segment (median over >= 8 clients, batching on): "
              f"{value:.2f} ms -> {verdict(value <= bar if mine else None)}")
    # the in-process ceiling is the pipeline (features + onnxruntime + decode on the same
    # batches); the share of onnxruntime alone is printed beside it for information
    share = [r["of_pipeline"] for r in rows if r["batching"] == "on" and r["concurrency"] >= 8]
    low = min(share) if share else float("nan")
    ort_share = min((r["of_ceiling"] for r in rows if r["batching"] == "on" and r["concurrency"] >= 8),
                    default=float("nan"))
    print(f"  throughput >= 85% of the in-process pipeline at >= 8 clients (lowest row): {low:.0f}% -> "
          f"{verdict(low >= 85 if share else None)}   (of onnxruntime alone: {ort_share:.0f}%)")
    by = {(w["protocol"], w["workers"]): w for w in workers}
    ratios = {p: by[(p, 2)]["throughput"] / by[(p, 1)]["throughput"]
              for p in ("http", "grpc") if (p, 1) in by and (p, 2) in by}
    low_p = min(ratios, key=ratios.get) if ratios else None
    ceiling = ""
    if low_p:
        most = workers_ceiling(by[(low_p, 1)], steal_percent=by[(low_p, 2)]["steal"])
        ceiling = (f"   (the one-worker run kept {sum(busy_cores(by[(low_p, 1)])):.2f} of {os.cpu_count()} "
                   f"cores busy: at its CPU per segment, two gain at most {most:.2f}x)")
    print(f"  1 -> 2 workers >= {workers_bar}x for this model (lowest protocol): "
          f"{ratios[low_p] if low_p else float('nan'):.2f}x -> "
          f"{verdict(ratios[low_p] >= workers_bar if low_p else None)}{ceiling}")
    keyed = {(r["protocol"], r["batching"], r["concurrency"]): r for r in rows}
    onoff = {
        (p, c): (r["throughput"] / keyed[(p, "off", c)]["throughput"], r.get("paired_on_off", []))
        for (p, b, c), r in keyed.items() if b == "on" and (p, "off", c) in keyed
    }
    worst = min(onoff, key=lambda k: onoff[k][0]) if onoff else None
    low, paired = onoff[worst] if worst else (float("nan"), [])
    # a loss that not every repeat shows is within the spread two servers of the same code show here
    # (docs/SERVICE.md, "Twelfth pass": batching on vs off at one client, three servers side by side)
    every = ""
    if paired:
        where = f"({worst[0]}, {worst[1]} clients)"
        every = (f"; every repeat lost {where}" if max(paired) < 1.0
                 else f"; repeats {min(paired):.2f}-{max(paired):.2f} {where}")
    print(f"  batching on >= off at every concurrency (lowest on/off): "
          f"{low:.2f} -> {verdict(low >= 1.0 if onoff else None)}{every}")
    for arrivals in dict.fromkeys(h["arrivals"] for h in half) or [ARRIVALS_POISSON]:
        tails = [h["p99_ms"] / h["p50_ms"] for h in half if h["arrivals"] == arrivals]
        worst = max(tails) if tails else float("nan")
        print(f"  p99 <= 3 x p50 at half peak load, {arrivals} arrivals (highest protocol): {worst:.2f}x -> "
              f"{verdict(worst <= 3.0 if tails else None)}")


if __name__ == "__main__":
    main()
