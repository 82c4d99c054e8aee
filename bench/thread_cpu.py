"""CPU per segment of each thread of a live server (and of its model process) under load; prints
figures, asserts nothing.

    python bench/thread_cpu.py                                   # tiny network, gRPC, 8 clients
    python bench/thread_cpu.py --protocol http --clients 32 --seconds 10
    python bench/thread_cpu.py --server-args=--model-process     # the worker and its model process

One server (`python -m service serve`, batching on) is loaded by a closed loop from wrk (HTTP) or
h2load (gRPC) sending the bench's median real segment, as bench_service's native loads do; the
utime + stime of every thread of the server and of its child processes is read from
/proc/<pid>/task before and after, and divided by the segments answered. This is how the
seventh pass found that one worker's event loop and model thread, sharing one GIL, used about
one core between them (docs/SERVICE.md, "Where a segment's CPU goes"). The worker's main thread
is its event loop; the other threads are the model thread, the finisher (with a model process),
the log flusher and gRPC's own; a process's threads are listed busiest first.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))
sys.path.insert(0, str(HERE.parent / "tests"))
sys.path.insert(0, str(HERE))

import bench_service  # noqa: E402 - after the path set-up


def thread_ticks(pids: list[int]) -> dict[tuple[int, int], tuple[str, int]]:
    """(pid, tid) -> (comm, utime + stime in clock ticks) of every thread of `pids` and of their
    descendants."""
    out = {}
    for pid in bench_service.with_descendants(pids):
        try:
            tids = os.listdir(f"/proc/{pid}/task")
        except OSError:
            continue
        for tid in tids:
            comm, ticks, _faults = bench_service.proc_stat(f"/proc/{pid}/task/{tid}/stat")
            if comm:
                out[(pid, int(tid))] = (comm, ticks)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", help="ONNX model (default: the tiny untrained test network)")
    ap.add_argument("--recording", default=str(bench_service.DEFAULT_RECORDING))
    ap.add_argument("--protocol", choices=("grpc", "http"), default="grpc")
    ap.add_argument("--clients", type=int, default=8, help="closed-loop clients")
    ap.add_argument("--seconds", type=float, default=8.0, help="length of the measured run")
    ap.add_argument("--server-args", default="", help="more serve flags, space-separated")
    args = ap.parse_args()
    if not bench_service.NativeLoad.available():
        raise SystemExit("needs wrk and h2load (Debian: apt-get install wrk nghttp2-client)")
    from service_support import real_segments

    model = Path(args.model).resolve() if args.model else bench_service.pick_tiny()
    segment = bench_service.median_segment(real_segments(Path(args.recording), 64))
    load = bench_service.NativeLoad(segment)
    flags = ["--max-batch-segments", "64", "--max-queue-delay-ms", "2", *args.server_args.split()]
    server = bench_service.Server(model, flags).wait_ready()
    try:
        load.run(args.protocol, server, min(args.clients, 4), 2)  # warm
        before, counted = thread_ticks(server.pids), server.stats()
        r = load.run(args.protocol, server, args.clients, args.seconds)
        after = thread_ticks(server.pids)
        decoded = {k: v - counted[k] for k, v in server.stats().items() if k.startswith("decoded_")}
    finally:
        server.stop()
        load.close()
    segments = r["throughput"] * args.seconds
    tick = os.sysconf("SC_CLK_TCK")
    print(f"model {model.name}, {args.protocol}, {args.clients} clients, {args.seconds:g} s, flags "
          f"{args.server_args or 'none'}: {r['throughput']:.1f} segments/s, mean batch "
          f"{r['mean_batch']:.1f}, server CPU {r['cpu_ms']:.2f} ms/segment")
    if any(decoded.values()):  # --model-process: where its batches were decoded
        print(f"batches decoded in the worker {decoded['decoded_worker']:.0f}, "
              f"in the model process {decoded['decoded_child']:.0f}, "
              f"scored whole in the worker (one segment) {decoded['decoded_alone']:.0f}")
    print("| process | thread | comm | CPU ms/segment | share of the wall |")
    print("|---|---|---|---|---|")
    main_pid = server.pids[0]
    rows = []
    for (pid, tid), (comm, ticks) in after.items():
        spent = (ticks - before.get((pid, tid), (comm, 0))[1]) / tick
        if spent <= 0:
            continue
        process = "worker" if pid == main_pid else f"child {pid}"
        thread = "main (event loop)" if tid == pid and pid == main_pid else str(tid)
        rows.append((process != "worker", -spent, process, thread, comm, spent))
    for *_, process, thread, comm, spent in sorted(rows):
        print(f"| {process} | {thread} | {comm} | {1000 * spent / segments:.3f} | "
              f"{100 * spent / args.seconds:.0f}% |")


if __name__ == "__main__":
    main()
