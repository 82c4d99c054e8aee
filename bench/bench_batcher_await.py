"""Event-loop CPU per request of waiting for a request's answers from the batcher: the one timer
per deadline and plain awaits of `Batcher.results`, against the form it replaced (asyncio.gather
over `wait_for(shield(future), timeout)` per segment), in the same run; prints figures, asserts
nothing.

    python bench/bench_batcher_await.py [--requests 4000] [--segments 1] [--repeats 5]

A real Batcher with a model that answers at once (the model thread's work is not what is
measured): each request submits its segments and waits for them, one request at a time, and the
event loop's own CPU time (`time.thread_time` of the loop's thread: the model thread's time is
left out) is divided by the requests. The two forms take turns, repeat by repeat; medians.
"""

from __future__ import annotations

import argparse
import asyncio
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from service.batcher import Batcher, BatchPolicy  # noqa: E402
from service.metrics import Metrics  # noqa: E402


class _Segment:
    def __init__(self, i: int) -> None:
        self.id = f"s{i}"


def _answer(segments):
    return [{"id": s.id} for s in segments]


async def _gather_wait_for(batcher: Batcher, jobs) -> list:
    """The replaced form: a task per job, each awaiting wait_for(shield(future))."""
    async def one(job):
        return await asyncio.wait_for(asyncio.shield(job.future), timeout=job.deadline - time.perf_counter())

    return await asyncio.gather(*(one(j) for j in jobs), return_exceptions=True)


async def _measure(wait, requests: int, segments: int) -> float:
    batcher = Batcher(_answer, BatchPolicy(64, 10_000, 0.0, 10_000), Metrics())
    batcher.start()
    items = [(_Segment(i), 1) for i in range(segments)]
    for _ in range(50):  # warm
        await wait(batcher, batcher.submit(items, time.perf_counter() + 30))
    c0 = time.thread_time()
    for _ in range(requests):
        await wait(batcher, batcher.submit(items, time.perf_counter() + 30))
    spent = time.thread_time() - c0
    batcher.close()
    await batcher.drained(5)
    return 1e6 * spent / requests


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--requests", type=int, default=4000)
    ap.add_argument("--segments", type=int, default=1, help="segments per request")
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    forms = {"gather + wait_for(shield) (replaced)": _gather_wait_for, "Batcher.results": Batcher.results}
    spent: dict[str, list[float]] = {name: [] for name in forms}
    for rep in range(args.repeats):
        for name in list(forms) if rep % 2 == 0 else list(forms)[::-1]:
            spent[name].append(asyncio.run(_measure(forms[name], args.requests, args.segments)))
    reference = statistics.median(spent[next(iter(forms))])
    print(f"{args.requests} requests of {args.segments} segment(s), {args.repeats} repeats\n")
    print("| form | event-loop CPU us / request (median) | vs replaced | each repeat |")
    print("|---|---|---|---|")
    for name, values in spent.items():
        m = statistics.median(values)
        print(f"| {name} | {m:.1f} | {m / reference:.2f} | {' '.join(f'{v:.1f}' for v in values)} |")


if __name__ == "__main__":
    main()
