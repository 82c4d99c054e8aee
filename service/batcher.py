"""Dynamic batcher: one bounded asyncio queue in front of one model, computed in a worker thread.

Each accepted segment is a Job with a future that is always resolved: with its result, or with
one of the errors below. A batch is cut when it holds max_batch_segments segments, when the next
segment would push it past max_batch_agents, or max_queue_delay_ms after its first segment was
queued; then it is trimmed to the largest allowed batch size (the runtime's batch buckets), the
rest going first into the next batch, so batches are never padded with copies. Jobs whose
deadline passed while queued are answered DeadlineExceeded without being computed. `close()`
stops new work; the worker still answers everything already queued.
"""

from __future__ import annotations

import asyncio
import collections
import concurrent.futures
import dataclasses
import logging
import time
from collections.abc import Callable, Sequence
from typing import Any

from model.features import Segment
from service.metrics import Metrics

log = logging.getLogger("riskscreen.service")


class QueueFull(Exception):
    """The queue cannot take the request's segments now (HTTP 503 / RESOURCE_EXHAUSTED): it is
    full, or its estimated wait is longer than the request's deadline. `retry_after_s`: the
    estimated time until the queue is answered (None before any measurement)."""

    def __init__(self, message: str, retry_after_s: float | None = None) -> None:
        super().__init__(message)
        self.retry_after_s = retry_after_s


class Draining(Exception):
    """The server is shutting down and takes no new work (HTTP 503 / UNAVAILABLE)."""


class DeadlineExceeded(Exception):
    """The request's deadline passed before its segment was computed (HTTP 504 / DEADLINE_EXCEEDED)."""


class ComputeFailed(Exception):
    """The model call for this segment's batch raised (HTTP 500 / INTERNAL); the message says why."""


QUEUED, RUNNING, DONE, ABANDONED = "queued", "running", "done", "abandoned"


@dataclasses.dataclass(eq=False)
class Job:
    segment: Segment
    agents: int
    enqueued: float  # time.perf_counter()
    deadline: float  # time.perf_counter() after which it is not worth computing
    future: asyncio.Future
    state: str = QUEUED
    queue_s: float = 0.0
    compute_s: float = 0.0


@dataclasses.dataclass(frozen=True)
class BatchPolicy:
    max_batch_segments: int
    max_batch_agents: int
    max_queue_delay_s: float
    max_queue_segments: int
    batch_sizes: tuple[int, ...] = ()  # allowed batch sizes (the runtime's buckets); () = any size


ComputeFn = Callable[[Sequence[Segment]], list[dict[str, Any]]]


@dataclasses.dataclass
class WaitEstimate:
    """Measured throughput (EWMAs over model calls) -> the time until `queued` more segments are
    answered. Deliberately pessimistic, the larger of: queued / segments-per-second, and
    (1 + calls needed) x seconds-per-call, plus one batching delay; used for admission."""

    alpha: float = 0.25
    segments_per_s: float | None = None
    seconds_per_call: float | None = None

    def observe(self, segments: int, seconds: float) -> None:
        seconds = max(seconds, 1e-6)
        rate = segments / seconds
        if self.segments_per_s is None or self.seconds_per_call is None:
            self.segments_per_s, self.seconds_per_call = rate, seconds
            return
        a = self.alpha
        self.segments_per_s = a * rate + (1 - a) * self.segments_per_s
        self.seconds_per_call = a * seconds + (1 - a) * self.seconds_per_call

    def wait_s(self, queued: int, max_batch: int, delay_s: float) -> float | None:
        if self.segments_per_s is None or self.seconds_per_call is None:
            return None  # nothing measured yet: admit
        calls = 1 + -(-queued // max_batch)  # the call in progress, then full batches
        return max(queued / self.segments_per_s, calls * self.seconds_per_call) + delay_s


class Batcher:
    """See module docstring. Create inside the running event loop; call `start()` once."""

    def __init__(self, compute: ComputeFn, policy: BatchPolicy, metrics: Metrics) -> None:
        self._compute = compute
        self.policy = policy
        self.metrics = metrics
        self._queue: asyncio.Queue[Job] = asyncio.Queue()
        self._arrived = asyncio.Event()
        self._holdover: collections.deque[Job] = collections.deque()  # jobs first in line, before the queue
        self._depth = 0  # accepted, not yet computing (queue + holdover + batch being collected)
        self._closed = False
        self._executor = concurrent.futures.ThreadPoolExecutor(
            max_workers=1, thread_name_prefix="riskscreen-model"
        )
        self._worker: asyncio.Task | None = None
        self._computing: list[Job] = []
        self.batches_run = 0
        self.segments_computed = 0
        self.wait_estimate = WaitEstimate()

    # -- producer side ---------------------------------------------------------------------

    @property
    def depth(self) -> int:
        return self._depth

    @property
    def closed(self) -> bool:
        return self._closed

    def start(self) -> None:
        self._worker = asyncio.get_running_loop().create_task(self._run(), name="riskscreen-batcher")

    def submit(self, segments: Sequence[tuple[Segment, int]], deadline: float) -> list[Job]:
        """Queue (segment, n_agents) pairs as one unit: all are accepted or none (QueueFull/Draining)."""
        if self._closed:
            self.metrics.rejections.labels("draining").inc(len(segments))
            raise Draining("the server is shutting down and accepts no new work")
        if self._depth + len(segments) > self.policy.max_queue_segments:
            self.metrics.rejections.labels("queue_full").inc(len(segments))
            raise QueueFull(
                f"queue full ({self._depth} of {self.policy.max_queue_segments} segments waiting); retry",
                self.estimated_wait_s(0),
            )
        now = time.perf_counter()
        wait = self.estimated_wait_s(len(segments))
        if wait is not None and now + wait > deadline:  # refuse now rather than expire in the queue
            self.metrics.rejections.labels("deadline_unmeetable").inc(len(segments))
            raise QueueFull(
                f"estimated wait {1000 * wait:.0f} ms exceeds the request's deadline "
                f"({1000 * max(0.0, deadline - now):.0f} ms); retry later or with a longer deadline",
                self.estimated_wait_s(0),
            )
        loop = asyncio.get_running_loop()
        jobs = [Job(seg, n, now, deadline, loop.create_future()) for seg, n in segments]
        for job in jobs:
            self._queue.put_nowait(job)
        self._depth += len(jobs)
        self.metrics.queue_depth.set(self._depth)
        self._arrived.set()
        return jobs

    def estimated_wait_s(self, extra: int) -> float | None:
        """Estimated seconds until what is queued or computing, plus `extra` segments, is answered."""
        queued = self._depth + len(self._computing) + extra
        policy = self.policy
        return self.wait_estimate.wait_s(queued, policy.max_batch_segments, policy.max_queue_delay_s)

    async def result(self, job: Job) -> dict[str, Any]:
        """Wait for the job; DeadlineExceeded when its deadline passes while it is still queued."""
        try:
            remaining = job.deadline - time.perf_counter()
            if remaining <= 0 and job.state == QUEUED:
                raise TimeoutError
            return await asyncio.wait_for(asyncio.shield(job.future), timeout=max(remaining, 0.0))
        except TimeoutError:
            if job.state == QUEUED:
                job.state = ABANDONED
                self.metrics.rejections.labels("deadline").inc()
                raise DeadlineExceeded(
                    f"deadline passed after {1000 * (time.perf_counter() - job.enqueued):.0f} ms in the queue"
                ) from None
            return await job.future  # already being computed: the answer is moments away
        except asyncio.CancelledError:
            if job.state == QUEUED:
                job.state = ABANDONED  # the caller went away: do not compute for nobody
            raise

    # -- consumer side ---------------------------------------------------------------------

    def close(self) -> None:
        """Stop accepting; the worker answers what is queued, then ends (await `drained`)."""
        self._closed = True
        self._arrived.set()

    async def drained(self, timeout: float) -> bool:
        """Wait until every accepted job is answered; after `timeout`, answer the rest Draining."""
        if self._worker is None:
            return True
        try:
            await asyncio.wait_for(asyncio.shield(self._worker), timeout)
            return True
        except TimeoutError:
            self._worker.cancel()
            gone = Draining("the server shut down before this segment was scored")
            for job in self._computing:  # the model call outlived the grace period
                if not job.future.done():
                    job.future.set_exception(gone)
            self._fail_all_queued(gone)
            return False
        finally:
            self._executor.shutdown(wait=False, cancel_futures=True)

    def _fail_all_queued(self, exc: Exception) -> None:
        pending = list(self._holdover)
        self._holdover.clear()
        while not self._queue.empty():
            pending.append(self._queue.get_nowait())
        for job in pending:
            if job.state == QUEUED and not job.future.done():
                job.future.set_exception(exc)
        self._depth = 0
        self.metrics.queue_depth.set(0)

    async def _next_job(self, until: float | None) -> Job | None:
        """The next queued job; None when `until` (perf_counter) passes, or when closed and empty."""
        while True:
            if self._holdover:
                return self._holdover.popleft()
            try:
                return self._queue.get_nowait()
            except asyncio.QueueEmpty:
                pass
            if self._closed and until is None:
                return None
            self._arrived.clear()
            timeout = None if until is None else until - time.perf_counter()
            if timeout is not None and timeout <= 0:
                return None
            try:
                await asyncio.wait_for(self._arrived.wait(), timeout)
            except TimeoutError:
                return None
            if self._closed and until is not None and self._queue.empty():
                return None  # closing: run what we have without waiting out the delay

    async def _collect(self) -> list[Job] | None:
        first = await self._next_job(None)
        if first is None:
            return None
        batch, agents = [first], first.agents
        until = first.enqueued + self.policy.max_queue_delay_s
        while len(batch) < self.policy.max_batch_segments:
            job = await self._next_job(until)
            if job is None:
                break
            if agents + job.agents > self.policy.max_batch_agents:
                self._holdover.append(job)  # first in line for the next batch
                break
            batch.append(job)
            agents += job.agents
        sizes = self.policy.batch_sizes
        if sizes and len(batch) not in sizes:
            # cut to the largest allowed size instead of padding; the rest goes first next time
            keep = max((s for s in sizes if s <= len(batch)), default=len(batch))
            self._holdover.extendleft(reversed(batch[keep:]))
            batch = batch[:keep]
        return batch

    async def _run(self) -> None:
        loop = asyncio.get_running_loop()
        while True:
            batch = await self._collect()
            if batch is None:
                return
            now = time.perf_counter()
            live = []
            for job in batch:
                self._depth -= 1
                if job.state == QUEUED and now < job.deadline:
                    job.state = RUNNING
                    job.queue_s = now - job.enqueued
                    live.append(job)
                elif job.state == QUEUED:  # expired before anyone waited on it
                    job.state = DONE
                    self.metrics.rejections.labels("deadline").inc()
                    job.future.set_exception(DeadlineExceeded("deadline passed while queued"))
            self.metrics.queue_depth.set(self._depth)
            if not live:
                continue
            for job in live:
                self.metrics.queue_seconds.observe(job.queue_s)
            segments = [job.segment for job in live]
            t0 = time.perf_counter()
            self._computing = live
            try:
                results = await loop.run_in_executor(self._executor, self._compute, segments)
                if len(results) != len(live):
                    raise RuntimeError(f"model returned {len(results)} results for {len(live)} segments")
                error = None
            except Exception:  # noqa: BLE001 - every job must still get an answer
                log.exception("model call failed for a batch of %d segments", len(live))
                results, error = [None] * len(live), ComputeFailed("scoring failed (the model call raised)")
            compute_s = time.perf_counter() - t0
            self._computing = []
            self.batches_run += 1
            self.segments_computed += len(live)
            self.wait_estimate.observe(len(live), compute_s)
            self.metrics.compute_seconds.observe(compute_s)
            self.metrics.batch_segments.observe(len(live))
            self.metrics.batch_agents.observe(sum(j.agents for j in live))
            self.metrics.segments_scored.inc(len(live))
            for job, res in zip(live, results, strict=True):
                job.state = DONE
                job.compute_s = compute_s
                if job.future.done():
                    continue
                if error is not None:
                    job.future.set_exception(error)
                elif isinstance(res, Exception):  # this segment alone failed
                    job.future.set_exception(ComputeFailed(f"scoring failed: {res}"))
                else:
                    job.future.set_result(res)
