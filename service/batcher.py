"""Dynamic batcher: one bounded queue in front of one model, batched and computed by a model thread.

Each accepted segment is a Job with a future that is always resolved: with its result, or with
one of the errors below. Queued jobs wait in one group per agent bucket (the padded agent count
the runtime will give them), so a batch holds segments of one bucket and is never padded to its
largest segment. The next batch comes from the group whose head job is the oldest (FIFO across
groups); it is cut at max_batch_segments segments, or when its estimated cost, the agent rows the
network computes (segments x padded agents), would pass max_batch_agents, then trimmed to the
largest allowed batch size (the runtime's batch buckets; the rest stay first in line), so batches
are never padded with copies either. An idle model waits up to max_queue_delay_ms after a
batch's first segment for more, but only while arrivals come faster than that (an estimate of the
gap between requests), so a lone client is never delayed. Work that queued while the model was
busy is taken at once, all of it within those limits, or about half of it with half_backlog
(the rest is the next batch; it paid while the event loop handed every batch over to the model,
and lost once the model thread took its own). With a two-stage scorer and split_for_overlap, a
batch collected while no batch is being decoded takes about half of what is queued when that is
at least SPLIT_MIN_SEGMENTS, so that the rest computes while it is decoded (else, with every
client in one batch, the two stages ran in turn). Likewise with one stage, a queue of at least
2 x SPLIT_MIN_SEGMENTS that formed entirely after the last batch ended (every client waiting on
that batch sent its next request at once) is taken about half at a time (split_idle_backlog):
the event loop then answers one half's clients and reads their next requests while the model
computes the other, instead of the two taking turns over one batch of everyone (HTTP at 32 and
64 clients settled in that state, gRPC mostly not). Padded rows are counted
(`riskscreen_batch_agent_rows_total{kind}`) beside the real agents. Jobs whose deadline passed
while queued are answered DeadlineExceeded without being computed. `close()` stops new work; the
model thread still answers everything already queued.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import dataclasses
import logging
import math
import queue
import threading
import time
from collections.abc import Callable, Sequence
from typing import Any

from model.features import Segment
from service.errors import ComputeFailed, DeadlineExceeded, Draining, QueueFull
from service.metrics import Metrics

log = logging.getLogger("riskscreen.service")


QUEUED, RUNNING, DONE, ABANDONED = "queued", "running", "done", "abandoned"


@dataclasses.dataclass(eq=False)
class Job:
    segment: Segment
    agents: int
    bucket: int  # padded agent count (the group it waits in)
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
    agent_buckets: tuple[int, ...] = ()  # padded agent counts (the runtime's buckets); () = unpadded
    half_backlog: bool = False  # work that piled up while the model was busy: take about half
    # a two-stage scorer: while no batch is in its second stage, leave about half of the queue for
    # the next batch, whose first stage then overlaps this one's second
    split_for_overlap: bool = False
    # without split_for_overlap (one stage, or --decode-overlap's in-process stages): a queue that
    # formed entirely while the model was idle is taken about half at a time
    split_idle_backlog: bool = True

    def bucket(self, agents: int) -> int:
        """The padded agent count of a segment with `agents` agents."""
        return next((b for b in self.agent_buckets if b >= agents), agents)

    def batch_rows(self, segments: int) -> int:
        """Padded batch size of a batch of `segments` (what the runtime pads it to)."""
        return next((b for b in self.batch_sizes if b >= segments), segments)


# split_for_overlap leaves halves of at least this many segments: smaller batches cost more per
# segment than the overlap wins (in-process pipeline, tiny network: 7.3 ms per segment alone,
# 4.0 at batch 8, 3.8 at 32; `bench/tail_bound.py`), and below it a closed loop's clients already
# spread over two batches in flight (mean batch 3.6-3.8 at 8 clients either way)
SPLIT_MIN_SEGMENTS = 8
GAP_SMOOTHING = 0.2  # weight of the newest gap in the estimate of the time between requests


# a batch's results, or its second stage (a callable returning them): see Batcher
ComputeFn = Callable[[Sequence[Segment]], Sequence[Any] | Callable[[], Sequence[Any]]]


@dataclasses.dataclass
class WaitEstimate:
    """Measured throughput (EWMAs over model calls) -> the time until `queued` more segments are
    answered. Deliberately pessimistic, the larger of: queued / segments-per-second, and
    (1 + calls needed) x seconds-per-call, plus one batching delay, plus (two-stage scorers) the
    second stage that ends a batch after the model thread has moved on; used for admission."""

    alpha: float = 0.25
    segments_per_s: float | None = None
    seconds_per_call: float | None = None
    finish_s: float | None = None  # second stages run on the finisher (None: none has been)

    def _smooth(self, old: float | None, new: float) -> float:
        return new if old is None else self.alpha * new + (1 - self.alpha) * old

    def observe(self, segments: int, seconds: float) -> None:
        """A batch's time on the model thread."""
        seconds = max(seconds, 1e-6)
        self.segments_per_s = self._smooth(self.segments_per_s, segments / seconds)
        self.seconds_per_call = self._smooth(self.seconds_per_call, seconds)

    def observe_finish(self, seconds: float) -> None:
        """A second stage the finisher ran (the model thread's pace, `observe`, excludes it)."""
        self.finish_s = self._smooth(self.finish_s, seconds)

    def wait_s(self, queued: int, max_batch: int, delay_s: float) -> float | None:
        if self.segments_per_s is None or self.seconds_per_call is None:
            return None  # nothing measured yet: admit
        calls = 1 + -(-queued // max_batch)  # the call in progress, then full batches
        pace = max(queued / self.segments_per_s, calls * self.seconds_per_call)
        return pace + delay_s + (self.finish_s or 0.0)


class Batcher:
    """See module docstring. Create inside the running event loop; call `start()` once.

    Threads: `submit`, `result`, `close` and `drained` run on the event loop; batch collection,
    the model call and the batch's bookkeeping run on the model thread, which takes its next batch
    as soon as the last one ends instead of waiting for the event loop to hand it over (on a
    loaded event loop that hand-over cost milliseconds per batch). A two-stage scorer (one whose
    call returns a callable: `--model-process`, `--decode-overlap`) has its second stage run on a
    finisher thread when more work is queued, so that batch N is decoded while batch N + 1
    computes (at most one second stage waits for it), and on the model thread when nothing is.
    Queued jobs, job states and the counters are shared under one lock; futures are resolved on
    the event loop only."""

    def __init__(self, compute: ComputeFn, policy: BatchPolicy, metrics: Metrics) -> None:
        self._compute = compute
        self.policy = policy
        self.metrics = metrics
        self._lock = threading.Lock()
        self._wake = threading.Condition(self._lock)  # new work, or closed
        self._groups: dict[int, collections.deque[Job]] = {}  # agent bucket -> queued jobs, oldest first
        self._last_submit: float | None = None
        self._gap_s = 0.0  # smoothed time between requests (0 until measured: wait for company)
        self._last_done = -math.inf  # perf_counter when the model last finished a batch
        self._depth = 0  # accepted, not yet computing (queue + batch being collected)
        self._closed = False
        self._abandon_queue = False  # drain timed out: the model thread takes no further batch
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None
        self._finished: asyncio.Future | None = None  # resolved when the model thread has ended
        self._computing: list[Job] = []  # taken off the queue, not answered yet (up to three batches)
        self._handoff: queue.Queue = queue.Queue(maxsize=1)  # second stages waiting (two-stage scorers)
        self._finisher: threading.Thread | None = None
        self.batches_run = 0
        self.segments_computed = 0
        self.wait_estimate = WaitEstimate()

    # -- producer side (event loop) ----------------------------------------------------------

    @property
    def depth(self) -> int:
        return self._depth

    @property
    def closed(self) -> bool:
        return self._closed

    def start(self) -> None:
        self._loop = asyncio.get_running_loop()
        self._finished = self._loop.create_future()
        self._thread = threading.Thread(target=self._run, name="riskscreen-model", daemon=True)
        self._thread.start()

    def submit(self, segments: Sequence[tuple[Segment, int]], deadline: float) -> list[Job]:
        """Queue (segment, n_agents) pairs as one unit: all are accepted or none (QueueFull/Draining)."""
        loop = asyncio.get_running_loop()
        with self._wake:
            if self._closed:
                self.metrics.rejections.labels("draining").inc(len(segments))
                raise Draining("the server is shutting down and accepts no new work")
            if self._depth + len(segments) > self.policy.max_queue_segments:
                self.metrics.rejections.labels("queue_full").inc(len(segments))
                raise QueueFull(
                    f"queue full ({self._depth} of {self.policy.max_queue_segments} segments waiting); retry",
                    self._wait_s(0),
                )
            now = time.perf_counter()
            wait = self._wait_s(len(segments))
            if wait is not None and now + wait > deadline:  # refuse now rather than expire in the queue
                self.metrics.rejections.labels("deadline_unmeetable").inc(len(segments))
                raise QueueFull(
                    f"estimated wait {1000 * wait:.0f} ms exceeds the request's deadline "
                    f"({1000 * max(0.0, deadline - now):.0f} ms); retry later or with a longer deadline",
                    self._wait_s(0),
                )
            if self._last_submit is not None:
                self._gap_s += GAP_SMOOTHING * ((now - self._last_submit) - self._gap_s)
            self._last_submit = now
            bucket = self.policy.bucket
            jobs = [Job(seg, n, bucket(n), now, deadline, loop.create_future()) for seg, n in segments]
            for job in jobs:
                self._groups.setdefault(job.bucket, collections.deque()).append(job)
            self._depth += len(jobs)
            self.metrics.queue_depth.set(self._depth)
            self._wake.notify()
        return jobs

    def estimated_wait_s(self, extra: int) -> float | None:
        """Estimated seconds until what is queued or computing, plus `extra` segments, is answered."""
        with self._lock:
            return self._wait_s(extra)

    def _wait_s(self, extra: int) -> float | None:
        queued = self._depth + len(self._computing) + extra
        policy = self.policy
        return self.wait_estimate.wait_s(queued, policy.max_batch_segments, policy.max_queue_delay_s)

    def _settle(self, job: Job, state: str) -> bool:
        """Move a job the model thread has not taken to `state` (True), or leave it (False)."""
        with self._lock:
            if job.state != QUEUED:
                return False
            job.state = state
            return True

    async def result(self, job: Job) -> dict[str, Any]:
        """Wait for the job; DeadlineExceeded when its deadline passes while it is still queued."""
        (outcome,) = await self.results([job])
        if isinstance(outcome, BaseException):
            raise outcome
        return outcome

    async def results(self, jobs: Sequence[Job]) -> list[Any]:
        """Every job's result or exception, in order. A job still queued when its deadline passes
        is answered DeadlineExceeded and never computed; one being computed by then is waited
        for (moments away). If the caller is cancelled, the jobs not taken yet are abandoned
        (skipped when their batch is cut).

        Why not asyncio.gather over wait_for(shield(future)) per job: that is a task, two more
        futures and a timer per segment, and their callbacks, on the event loop; the one timer
        per deadline and plain awaits here take 0.64-0.67x of its event-loop CPU per request
        (`bench/bench_batcher_await.py`)."""
        loop = asyncio.get_running_loop()
        now = time.perf_counter()
        by_deadline: dict[float, list[Job]] = {}
        for job in jobs:
            by_deadline.setdefault(job.deadline, []).append(job)
        timers = []
        for deadline, due in by_deadline.items():
            if deadline <= now:
                self._expire_waiting(due)
            else:
                timers.append(loop.call_later(deadline - now, self._expire_waiting, due))
        try:
            out: list[Any] = []
            for job in jobs:
                try:
                    out.append(await job.future)  # only this call awaits it (and cancels it below)
                except Exception as exc:  # noqa: BLE001 - the caller takes each job's error
                    out.append(exc)
            return out
        except asyncio.CancelledError:
            for job in jobs:  # the caller went away: do not compute for nobody
                self._settle(job, ABANDONED)
                job.future.cancel()  # also marks an answered one's error read (asyncio logs unread ones)
            raise
        finally:
            for timer in timers:
                timer.cancel()

    def _expire_waiting(self, jobs: Sequence[Job]) -> None:
        """(event loop, at the jobs' deadline) Answer DeadlineExceeded those still queued."""
        for job in jobs:
            if self._settle(job, ABANDONED):
                self.metrics.rejections.labels("deadline").inc()
                if not job.future.done():
                    waited_ms = 1000 * (time.perf_counter() - job.enqueued)
                    job.future.set_exception(
                        DeadlineExceeded(f"deadline passed after {waited_ms:.0f} ms in the queue"))

    def close(self) -> None:
        """Stop accepting; the model thread answers what is queued, then ends (await `drained`)."""
        with self._wake:
            self._closed = True
            self._wake.notify()

    async def drained(self, timeout: float) -> bool:
        """Wait until every accepted job is answered; after `timeout`, answer the rest Draining."""
        if self._finished is None:
            return True
        try:
            await asyncio.wait_for(asyncio.shield(self._finished), timeout)
            return True
        except TimeoutError:
            gone = Draining("the server shut down before this segment was scored")
            with self._wake:
                self._abandon_queue = True
                computing = list(self._computing)
                pending = self._take_all_queued()
                self._wake.notify()
            for job in computing:  # the model call outlived the grace period
                if not job.future.done():
                    job.future.set_exception(gone)
            self._fail(pending, gone)
            return False

    def _take_all_queued(self) -> list[Job]:
        """(lock held) Every queued job, off the queue, marked DONE; those that were still wanted."""
        pending = [job for group in self._groups.values() for job in group if job.state == QUEUED]
        for job in pending:
            job.state = DONE
        self._groups.clear()
        self._depth = 0
        self.metrics.queue_depth.set(0)
        return pending

    @staticmethod
    def _fail(jobs: Sequence[Job], exc: Exception) -> None:
        """(event loop) Answer `jobs` with `exc` (those nobody answered yet)."""
        for job in jobs:
            if not job.future.done():
                job.future.set_exception(exc)

    def _post(self, callback: Callable[..., None], *args: Any) -> None:
        """(model thread) Run `callback(*args)` on the event loop; dropped once the loop is closed."""
        with contextlib.suppress(RuntimeError):  # the loop closed (the process is ending): nobody to answer
            self._loop.call_soon_threadsafe(callback, *args)  # type: ignore[union-attr]

    # -- consumer side (model thread) --------------------------------------------------------

    def _discard_dead_heads(self, now: float) -> None:
        """(lock held) Drop abandoned jobs and answer expired ones at the head of every group."""
        expired = []
        for key in list(self._groups):
            group = self._groups[key]
            while group and (group[0].state != QUEUED or now >= group[0].deadline):
                job = group.popleft()
                self._depth -= 1
                if job.state == QUEUED:  # expired before anyone waited on it
                    job.state = DONE
                    expired.append(job)
            if not group:
                del self._groups[key]
        self.metrics.queue_depth.set(self._depth)
        self._expire(expired)

    def _expire(self, jobs: list[Job]) -> None:
        """(lock held) Count `jobs`, taken off the queue past their deadline (marked DONE), and
        have the event loop answer them DeadlineExceeded."""
        if jobs:
            self.metrics.rejections.labels("deadline").inc(len(jobs))
            self._post(self._fail, jobs, DeadlineExceeded("deadline passed while queued"))

    def _oldest_group(self) -> collections.deque[Job] | None:
        """(lock held)"""
        self._discard_dead_heads(time.perf_counter())
        if not self._groups:
            return None
        return min(self._groups.values(), key=lambda g: g[0].enqueued)

    def _cap(self, group: collections.deque[Job]) -> int:
        """Most jobs of `group` one batch may hold: max_batch_segments, and the estimated cost
        (agent rows = segments x the group's padded agents) within max_batch_agents."""
        p = self.policy
        return max(1, min(p.max_batch_segments, p.max_batch_agents // max(1, group[0].bucket)))

    def _one_batch_would_idle_the_other_side(self, group: collections.deque[Job]) -> bool:
        """(lock held) Whether a batch of everything queued would leave the other side idle, so
        that half of it should go now and the rest overlap it. Two stages (split_for_overlap):
        nothing is being decoded, so the model process would wait while this batch is decoded and
        answered. Otherwise (split_idle_backlog: one stage, or --decode-overlap, where taking
        all of it put every client in one batch and the stages in turn): everything queued
        arrived after the last batch ended (group[0] is the oldest job of all groups), so its
        clients all waited on that batch, and the event loop would wait while the model computes
        them all."""
        p = self.policy
        if p.split_for_overlap:
            return not self._computing
        return p.split_idle_backlog and group[0].enqueued >= self._last_done

    def _collect(self) -> list[Job] | None:
        """(lock held) The next batch (jobs of one agent bucket), waiting for work as the module
        docstring says; None when closed and nothing is queued, or when the drain gave up."""
        p = self.policy
        while True:
            if self._abandon_queue:
                return None
            group = self._oldest_group()
            if group is not None:
                break
            if self._closed:
                return None
            self._wake.wait()
        until = group[0].enqueued + p.max_queue_delay_s
        # the model is idle here: wait for company only while more is likely to come in time
        while not self._closed and len(group) < self._cap(group):
            left = until - time.perf_counter()
            if left <= 0 or self._gap_s > left:
                break
            self._wake.wait(left)
            group = self._oldest_group()
            if group is None:  # everything expired or was abandoned while waiting
                return []
        take = min(len(group), self._cap(group))
        queued = self._depth  # every queued job, all groups (nothing is being collected besides)
        if queued >= 2 * SPLIT_MIN_SEGMENTS and self._one_batch_would_idle_the_other_side(group):
            take = min(take, math.ceil(queued / 2))
        elif p.half_backlog and group[0].enqueued < self._last_done:
            # a backlog that formed while the model was busy: leave about half of it queued, so the
            # next batch is ready when this one ends and the event loop answers this one's clients
            # (and reads their next requests) while the model computes, instead of in turn
            take = min(take, max(1, math.ceil(queued / 2)))
        sizes = p.batch_sizes
        if sizes and take not in sizes:
            take = max((s for s in sizes if s <= take), default=take)  # cut, never pad with copies
        batch = [group.popleft() for _ in range(take)]
        if not group:
            self._groups = {k: g for k, g in self._groups.items() if g}
        return batch

    def _run(self) -> None:
        """The model thread: collect a batch, compute it, post its answers; until closed and empty."""
        try:
            while True:
                try:
                    with self._wake:
                        batch = self._collect()
                        if batch is None:
                            return
                        live = self._begin_batch(batch)
                        self._computing = self._computing + live
                except Exception:  # noqa: BLE001 - a bug here must not stop the model; the jobs
                    # it held are answered DeadlineExceeded when their deadlines pass (result())
                    log.exception("the batcher failed to collect a batch")
                    time.sleep(0.01)
                    continue
                if live:
                    self._compute_batch(live)
        finally:
            if self._finisher is not None:  # its last second stages answered before the end is posted
                self._handoff.put(None)
                self._finisher.join()
            self._post(_resolve, self._finished)

    def _compute_batch(self, live: list[Job]) -> None:
        t0 = time.perf_counter()
        stage = None
        try:
            stage = self._compute([job.segment for job in live])
        except Exception:  # noqa: BLE001 - answered below, like a failing second stage
            log.exception("model call failed for a batch of %d segments", len(live))
        if callable(stage) and self._depth > 0:  # a two-stage scorer with work waiting: the
            self._hand_over(live, stage, time.perf_counter() - t0)  # finisher decodes while the
            busy_s = time.perf_counter() - t0  # next batch computes
        else:
            results, error = self._outcome(live, stage)  # a second stage with nothing to overlap: here
            busy_s = time.perf_counter() - t0
            self._complete(live, results, error, busy_s)
        with self._lock:  # admission's estimate: the model thread's time for the batch (with a
            # handed-over second stage, its first stage and any wait for the finisher), the pace
            # batches follow each other at
            self.wait_estimate.observe(len(live), busy_s)

    @staticmethod
    def _outcome(live: list[Job], stage: Any) -> tuple[Sequence[Any], Exception | None]:
        """(results, error) of a batch from what its scorer returned: the results, a second
        stage to run (a callable), or None when the call raised (already logged)."""
        failed = [None] * len(live), ComputeFailed("scoring failed (the model call raised)")
        if stage is None:
            return failed
        try:
            results = stage() if callable(stage) else stage
            if len(results) != len(live):
                raise RuntimeError(f"model returned {len(results)} results for {len(live)} segments")
        except Exception:  # noqa: BLE001 - every job must still get an answer
            log.exception("model call failed for a batch of %d segments", len(live))
            return failed
        return results, None

    def _hand_over(self, live: list[Job], finish: Callable[[], Sequence[Any]], first_s: float) -> None:
        """(model thread) Queue a batch's second stage for the finisher thread. One may wait there
        while another runs; the model thread then blocks, so at most three batches are past
        their collection (one decoding, one waiting, one whose first stage is done)."""
        if self._finisher is None:
            finisher = threading.Thread(target=self._finish_stages, name="riskscreen-finish", daemon=True)
            finisher.start()
            self._finisher = finisher
        self._handoff.put((live, finish, first_s))

    def _finish_stages(self) -> None:
        """The finisher thread: second stages, in order, until the model thread sends None."""
        while (item := self._handoff.get()) is not None:
            live, finish, first_s = item
            t1 = time.perf_counter()
            results, error = self._outcome(live, finish)
            second_s = time.perf_counter() - t1
            try:  # the batch's time: both stages, not its wait between them
                self._complete(live, results, error, first_s + second_s, finish_s=second_s)
            except Exception:  # noqa: BLE001 - this thread must live on, or the model thread blocks
                log.exception("answering a batch of %d segments failed", len(live))

    def _complete(self, live: list[Job], results: Sequence[Any], error: Exception | None,
                  compute_s: float, finish_s: float | None = None) -> None:
        """`finish_s`: a handed-over second stage's time, for the wait estimate."""
        with self._lock:
            self._end_compute(live)
            try:
                self._record_batch(live, compute_s, finish_s)
            except Exception:  # noqa: BLE001 - the answers below must still be posted
                log.exception("recording a batch of %d segments failed", len(live))
        self._post(self._answer, live, results, error, compute_s)

    def _begin_batch(self, batch: list[Job]) -> list[Job]:
        """(lock held) Take `batch` off the queue: the jobs still wanted and in time (RUNNING,
        returned), the expired ones answered DeadlineExceeded, the abandoned ones dropped."""
        now = time.perf_counter()
        live, expired = [], []
        for job in batch:
            self._depth -= 1
            if job.state == QUEUED and now < job.deadline:
                job.state = RUNNING
                job.queue_s = now - job.enqueued
                live.append(job)
            elif job.state == QUEUED:  # expired before anyone waited on it
                job.state = DONE
                expired.append(job)
        self.metrics.queue_depth.set(self._depth)
        self._expire(expired)
        for job in live:
            self.metrics.queue_seconds.observe(job.queue_s)
        return live

    def _end_compute(self, live: list[Job]) -> None:
        """(lock held) The jobs of `live` are no longer computing; the model finished a batch now."""
        self._last_done = time.perf_counter()
        done = {id(job) for job in live}
        self._computing = [job for job in self._computing if id(job) not in done]

    def _record_batch(self, live: list[Job], compute_s: float, finish_s: float | None = None) -> None:
        """(lock held) Counters, the wait estimate and the batch metrics (real and padded agent rows)."""
        self.batches_run += 1
        self.segments_computed += len(live)
        if finish_s is not None:  # (the model thread's time is observed by _compute_batch)
            self.wait_estimate.observe_finish(finish_s)
        self.metrics.compute_seconds.observe(compute_s)
        self.metrics.batch_segments.observe(len(live))
        real = sum(j.agents for j in live)
        self.metrics.batch_agents.observe(real)
        rows = self.policy.batch_rows(len(live)) * max(j.bucket for j in live)
        self.metrics.batch_agent_rows.labels("real").inc(real)
        self.metrics.batch_agent_rows.labels("padding").inc(rows - real)
        self.metrics.segments_scored.inc(len(live))
        self.metrics.worker_segments.inc(len(live))

    def _answer(self, live: list[Job], results: list[Any], error: Exception | None, compute_s: float) -> None:
        """(event loop) Resolve each computed job's future: the call's error, its own error, or its result."""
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


def _resolve(future: asyncio.Future | None) -> None:
    """(event loop) Mark the model thread ended."""
    if future is not None and not future.done():
        future.set_result(None)
