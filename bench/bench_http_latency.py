"""First-byte vs last-byte latency of HTTP responses on one keep-alive connection (finds
Nagle / delayed-ACK stalls between a response's headers and its body).

    python bench/bench_http_latency.py

An in-process server with the tiny test network; a raw asyncio client sends 30 requests of each
kind one after the other on one connection and prints the median ms to the first response byte
and to the last, for POST /score (real segments) and GET /v2/health/live.
"""

from __future__ import annotations

import asyncio
import json
import statistics
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "tests"))
sys.path.insert(0, str(REPO / "bench"))

from bench_service import DEFAULT_RECORDING, pick_tiny  # noqa: E402
from service_support import real_segments, server_handle  # noqa: E402


async def one_connection(port: int, method: str, path: str, bodies: list[bytes]) -> tuple[float, float]:
    reader, writer = await asyncio.open_connection("127.0.0.1", port)
    first, last = [], []
    for i in range(30):
        body = bodies[i % len(bodies)]
        head = f"{method} {path} HTTP/1.1\r\nhost: bench\r\ncontent-type: application/json\r\n"
        head += f"content-length: {len(body)}\r\n\r\n"
        t0 = time.perf_counter()
        writer.write(head.encode() + body)
        raw = await reader.readuntil(b"\r\n\r\n")
        t1 = time.perf_counter()
        length = next(int(v) for k, _, v in (ln.partition(":") for ln in raw.decode().split("\r\n"))
                      if k.lower() == "content-length")
        await reader.readexactly(length)
        first.append(t1 - t0)
        last.append(time.perf_counter() - t0)
    writer.close()
    return 1000 * statistics.median(first), 1000 * statistics.median(last)


def main() -> None:
    bodies = [json.dumps(s).encode() for s in real_segments(DEFAULT_RECORDING, 12)]
    with server_handle(pick_tiny(), log_level="warning") as server:
        port = int(server.http_url.rsplit(":", 1)[1])
        for method, path, payload in (("POST", "/score", bodies), ("GET", "/v2/health/live", [b""])):
            first, last = asyncio.run(one_connection(port, method, path, payload))
            print(f"{method} {path}: first byte {first:.1f} ms, last byte {last:.1f} ms (medians of 30)")


if __name__ == "__main__":
    main()
