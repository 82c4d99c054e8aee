"""This checkout's server against another tree's, side by side in the same run: segments/s and
server CPU per segment under the same closed loops; prints figures, asserts nothing.

    git worktree add /tmp/rs-base <commit>
    python bench/bench_service_ab.py --reference-src /tmp/rs-base [--model M.onnx] [--clients 1,8]
        [--also "--agent-buckets 8,16,32"] [--server-args=--model-process] [--seconds 3] [--repeats 3]

Servers: the reference tree's `python -m service serve`, this checkout's, and optionally this
checkout's with extra options (`--also`, to tell one change from another), all started at once
and loaded in turn, run by run (the order reversed every other repeat), so that a change in the
machine's speed falls on all alike. Loads: wrk (HTTP) and h2load (gRPC) when installed, sending
the median-sized real segment, else bench_service's Python client over all the segments. Prints
medians over `--repeats` and each server's ratio to the reference: the ratio of the medians, and
"paired", the median of each repeat's ratio to the reference run beside it (steadier where the
machine's speed moves between repeats), with the host's steal during the runs.

With `--restart` every repeat starts fresh server processes (all at once, loaded only once all
are ready) and stops them after it: one server process keeps a speed of its own for minutes
(two of the same code and options differed by 1.06 paired at one client, repeat after repeat),
so pairing within a run cancels the machine's drift but not that; over fresh processes it
averages out, and the spread of the A/A pair (`--reference-src` this checkout) shows how much
of a difference is left to chance.
"""

from __future__ import annotations

import argparse
import asyncio
import shlex
import statistics
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))
sys.path.insert(0, str(HERE.parent / "tests"))
sys.path.insert(0, str(HERE))

import bench_service  # noqa: E402 - after the path set-up


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--reference-src", type=Path, required=True, help="the other tree (a git worktree)")
    ap.add_argument("--model", help="ONNX model (default: the tiny untrained test network)")
    ap.add_argument("--recording", default=str(bench_service.DEFAULT_RECORDING))
    ap.add_argument("--segments", type=int, default=64)
    ap.add_argument("--clients", default="1,8", help="closed-loop client counts")
    ap.add_argument("--protocols", default="grpc,http")
    ap.add_argument("--also", default="", help="a third server: this checkout with these serve options")
    ap.add_argument("--server-args", default="",
                    help="serve options of every server, the reference's too (e.g. --model-process, to "
                    "compare two trees with an option on)")
    ap.add_argument("--seconds", type=float, default=3.0, help="length of each run")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--restart", action="store_true",
                    help="fresh server processes for every repeat (a process's own speed averages out)")
    ap.add_argument("--load-generator", choices=("auto", "native", "python"), default="auto")
    ap.add_argument("--open-rate", type=float, default=0.0,
                    help="also open loops at this many segments/s: Poisson arrivals from this process and, "
                    "with the native tools, h2load's fixed rate (p50 / p99 / p99 over p50)")
    ap.set_defaults(requests=10**9)  # the Python client's runs are bounded by --seconds alone
    args = ap.parse_args()

    from service_support import real_segments

    if not (args.reference_src / "service" / "__main__.py").is_file():
        ap.error(f"--reference-src {args.reference_src}: not a riskscreen tree (no service/__main__.py)")
    model = Path(args.model) if args.model else bench_service.pick_tiny()
    segments = real_segments(Path(args.recording), args.segments)
    load = args.native = bench_service.native_load(args.load_generator, segments)
    common = shlex.split(args.server_args)
    setups = {"reference": (args.reference_src, common), "this checkout": (HERE.parent, common)}
    if args.also:
        setups[f"this checkout {args.also}"] = (HERE.parent, common + shlex.split(args.also))

    bench_service.freeze_client_heap()
    clients = [int(c) for c in args.clients.split(",")]
    protocols = args.protocols.split(",")
    opens = (["Poisson"] + (["fixed rate"] if load is not None else [])) if args.open_rate > 0 else []
    cells = [(protocol, what) for protocol in protocols for what in [*clients, *opens]]

    def run(server: bench_service.Server, cell: tuple[str, int | str]) -> dict[str, float]:
        protocol, what = cell
        if what == "Poisson":
            return asyncio.run(bench_service.run_open(protocol, server, segments, args.open_rate,
                                                      args.requests, args.seconds))
        if what == "fixed rate":
            return load.run_open(protocol, server, args.open_rate, args.seconds)
        return bench_service.closed_loop(args, protocol, server, segments, what)

    print(f"model {model.name}, {'wrk / h2load, the median segment' if load else 'Python client'}, "
          f"{args.repeats} x {args.seconds:g} s per cell"
          f"{', fresh server processes every repeat' if args.restart else ''}; "
          f"start {time.strftime('%H:%M:%S')}", flush=True)
    try:
        turns = bench_service.take_turns(lambda: {
            name: bench_service.Server(model, extra, repo=tree) for name, (tree, extra) in setups.items()},
            args.repeats, run, cells, fresh=args.restart)
    finally:
        if load is not None:
            load.close()
    runs = {(protocol, what, name): rs for (name, (protocol, what)), rs in turns.items()}
    print_table(runs, list(setups), protocols, clients)
    if args.open_rate > 0:
        print_open_table(runs, list(setups), protocols, args.open_rate)


def print_open_table(runs, servers, protocols, rate: float) -> None:
    print(f"\n| protocol | open loop at {rate:g} seg/s | server | p50 ms | p99 ms | p99 / p50 |")
    print("|---|---|---|---|---|---|")
    for protocol in protocols:
        for arrivals in ("Poisson", "fixed rate"):
            for name in servers:
                rs = runs.get((protocol, arrivals, name))
                if rs:
                    p50 = statistics.median(r["p50_ms"] for r in rs)
                    p99 = statistics.median(r["p99_ms"] for r in rs)
                    ratio = statistics.median(r["p99_ms"] / r["p50_ms"] for r in rs)
                    print(f"| {protocol} | {arrivals} | {name} | {p50:.1f} | {p99:.1f} | {ratio:.2f} |")


def print_table(runs, servers, protocols, clients) -> None:
    def med(rs, key):
        return statistics.median(r[key] for r in rs)

    def paired(rs, ref, key):  # each repeat's ratio to the reference's run next to it
        return statistics.median(r[key] / q[key] for r, q in zip(rs, ref, strict=True))

    print("\n| protocol | clients | server | segments/s | vs reference | paired | server CPU ms/seg "
          "| vs reference | paired | p50 ms | mean batch | padding | page faults/seg | host steal |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for protocol in protocols:
        for c in clients:
            ref = runs[(protocol, c, "reference")]
            for name in servers:
                rs = runs[(protocol, c, name)]
                print(f"| {protocol} | {c} | {name} | {med(rs, 'throughput'):.1f} | "
                      f"{med(rs, 'throughput') / med(ref, 'throughput'):.2f} | "
                      f"{paired(rs, ref, 'throughput'):.2f} | {med(rs, 'cpu_ms'):.2f} | "
                      f"{med(rs, 'cpu_ms') / med(ref, 'cpu_ms'):.2f} | {paired(rs, ref, 'cpu_ms'):.2f} | "
                      f"{med(rs, 'p50_ms'):.1f} | {med(rs, 'mean_batch'):.1f} | {med(rs, 'padding'):.0f}% | "
                      f"{med(rs, 'faults'):.1f} | {med(rs, 'steal'):.0f}% |")


if __name__ == "__main__":
    main()
