"""The batcher groups segments by agent bucket, cuts batches by estimated cost, counts padding,
and does not hold a lone request back; served results are unchanged by batching."""

from __future__ import annotations

import asyncio
import dataclasses
import time

import numpy as np
import pytest
from service_support import assert_same_results, build_test_model, make_segment

from service.batcher import Batcher, BatchPolicy
from service.config import load_service_config
from service.core import ScoringCore
from service.errors import DeadlineExceeded, QueueFull
from service.metrics import Metrics
from service.runtime import ModelRuntime


class _Recorder:
    def __init__(self):
        self.batches: list[list[str]] = []

    def __call__(self, segments):
        self.batches.append([s.id for s in segments])
        return [{"id": s.id} for s in segments]


class _Seg:
    def __init__(self, i):
        self.id = f"s{i}"


def _once(policy: BatchPolicy, agents: list[int]):
    """One request of len(agents) segments -> (batches the model saw, answers, metrics)."""

    async def main():
        rec, metrics = _Recorder(), Metrics()
        b = Batcher(rec, policy, metrics)
        b.start()
        jobs = b.submit([(_Seg(i), n) for i, n in enumerate(agents)], time.perf_counter() + 10)
        results = await asyncio.gather(*(b.result(j) for j in jobs))
        b.close()
        await b.drained(5)
        return rec.batches, results, metrics

    return asyncio.run(main())


def test_batches_hold_one_agent_bucket_oldest_group_first():
    policy = BatchPolicy(8, 1024, 0.05, 100, agent_buckets=(8, 16, 32))
    batches, results, _ = _once(policy, [2, 20, 3, 30, 9, 7])
    assert [r["id"] for r in results] == [f"s{i}" for i in range(6)]
    assert batches == [["s0", "s2", "s5"], ["s1", "s3"], ["s4"]]  # buckets 8, 32, 16 by first arrival


def test_batches_are_cut_by_estimated_cost_in_agent_rows():
    policy = BatchPolicy(8, 64, 0.05, 100, agent_buckets=(8, 32))
    batches, _, _ = _once(policy, [20] * 5 + [3] * 9)
    # bucket 32: at most 64 // 32 = 2 per batch; bucket 8: at most 8 (max_batch_segments)
    assert [len(b) for b in batches] == [2, 2, 1, 8, 1]
    assert [i for b in batches for i in b] == [f"s{i}" for i in range(14)]


def _backlog_batches(half_backlog: bool, behind: int = 8, cap: int = 8) -> tuple[list, list]:
    """One segment computing for 0.2 s while `behind` more queue behind it: (batches, answers)."""

    async def main():
        rec = _Recorder()
        slow = lambda segs: (time.sleep(0.2), rec(segs))[1]  # noqa: E731
        b = Batcher(slow, BatchPolicy(cap, 1024, 0.0, 100, half_backlog=half_backlog), Metrics())
        b.start()
        jobs = b.submit([(_Seg(0), 1)], time.perf_counter() + 30)
        await asyncio.sleep(0.05)  # s0 is computing: the next 8 queue behind it
        jobs += b.submit([(_Seg(i), 1) for i in range(1, behind + 1)], time.perf_counter() + 30)
        results = await asyncio.gather(*(b.result(j) for j in jobs))
        b.close()
        await b.drained(5)
        return rec.batches, results

    return asyncio.run(main())


def test_a_backlog_is_taken_whole_by_default():
    batches, results = _backlog_batches(half_backlog=False)
    assert [r["id"] for r in results] == [f"s{i}" for i in range(9)]
    assert [len(x) for x in batches] == [1, 8]
    assert [i for x in batches for i in x] == [f"s{i}" for i in range(9)]


def test_a_queue_formed_while_the_model_was_idle_is_taken_half_at_a_time():
    """Everyone's requests at once (all waited on the last batch): two halves, so that the event
    loop answers one while the model computes the other; under 2 x SPLIT_MIN_SEGMENTS, or with
    the policy off, one batch. A backlog that formed while the model was busy stays whole."""
    from service.batcher import SPLIT_MIN_SEGMENTS

    def sizes(n, **kw):
        batches, results, _ = _once(BatchPolicy(64, 1024, 0.05, 100, **kw), [1] * n)
        assert [r["id"] for r in results] == [f"s{i}" for i in range(n)]
        assert [i for x in batches for i in x] == [f"s{i}" for i in range(n)]
        return [len(x) for x in batches]

    assert sizes(32) == [16, 16]
    assert sizes(2 * SPLIT_MIN_SEGMENTS + 1) == [9, 8]
    assert sizes(2 * SPLIT_MIN_SEGMENTS - 1) == [15]
    assert sizes(64, batch_sizes=(1, 2, 4, 8, 16, 32, 64)) == [32, 32]
    assert sizes(24, batch_sizes=(1, 2, 4, 8, 16, 32, 64)) == [8, 16]  # half is 12: cut to the size 8
    assert sizes(32, split_idle_backlog=False) == [32]
    batches, _ = _backlog_batches(half_backlog=False, behind=20, cap=64)
    assert [len(x) for x in batches] == [1, 20]


def test_half_backlog_takes_a_backlog_half_at_a_time():
    batches, results = _backlog_batches(half_backlog=True)
    assert [r["id"] for r in results] == [f"s{i}" for i in range(9)]
    assert [len(x) for x in batches] == [1, 4, 2, 1, 1]  # half of 8, half of 4, half of 2, the last
    assert [i for x in batches for i in x] == [f"s{i}" for i in range(9)]


def test_padding_waste_is_counted():
    policy = BatchPolicy(8, 1024, 0.05, 100, batch_sizes=(1, 2, 4, 8), agent_buckets=(8, 16))
    _, _, metrics = _once(policy, [2, 3, 8, 12])
    real = metrics.batch_agent_rows.labels("real")._value.get()
    padding = metrics.batch_agent_rows.labels("padding")._value.get()
    # batches [s0, s1, s2] (bucket 8, cut to 2 + 1) and [s3] (bucket 16): rows 2*8 + 1*8 + 1*16
    assert real == 25 and padding == 2 * 8 + 8 + 16 - 25


def test_a_lone_slow_client_is_not_held_for_the_queue_delay():
    async def main():
        rec = _Recorder()
        b = Batcher(rec, BatchPolicy(8, 100, max_queue_delay_s=5.0, max_queue_segments=10), Metrics())
        b.start()
        b._gap_s = 60.0  # requests have been coming a minute apart
        job = b.submit([(_Seg(0), 1)], time.perf_counter() + 30)[0]
        result = await asyncio.wait_for(b.result(job), 4.0)  # without the estimate: 5 s in the queue
        b.close()
        await b.drained(5)
        return result

    assert asyncio.run(main())["id"] == "s0"


@pytest.fixture(scope="module")
def core(tmp_path_factory):
    path = build_test_model(tmp_path_factory.mktemp("batching") / "m.onnx")
    cfg = load_service_config(
        overrides={"model": str(path), "agent_buckets": (4, 8), "batch_buckets": (1, 2, 4)}, environ={}
    )
    runtime = ModelRuntime(
        path, providers=("CPUExecutionProvider",), agent_buckets=(4, 8), batch_buckets=(1, 2, 4)
    )
    return ScoringCore(cfg, runtime, Metrics())


def _serve(core, requests: list[list], return_exceptions: bool = False) -> tuple[list, bool]:
    """Every request (prepared segments) through `core.score` at once on its started batcher, then
    the drain: (each request's scored segments, or its exception; whether the drain finished)."""

    async def main():
        core.batcher.start()
        core.ready = True
        deadline = time.perf_counter() + 30
        out = await asyncio.gather(*(core.score(r, deadline) for r in requests),
                                   return_exceptions=return_exceptions)
        core.batcher.close()
        return list(out), await core.batcher.drained(5)

    return asyncio.run(main())


def test_grouped_batches_score_like_one_segment_at_a_time(core):
    segs = [make_segment(f"g{i}", n_agents=n, seed=i) for i, n in enumerate([1, 7, 2, 5, 3, 8, 4])]
    prepared = [core.prepare(s) for s in segs]
    (scored,), _ = _serve(core, [prepared])
    assert core.batcher.batches_run >= 2  # two agent buckets at least
    for s, (seg, _) in zip(scored, prepared, strict=True):
        want = core.runtime.score([seg], core.top_k)[0]
        got = s.result
        assert got["id"] == want["id"]
        np.testing.assert_allclose(got["score"], want["score"], rtol=0, atol=1e-6)
        for a, b in zip(got["agents"], want["agents"], strict=True):
            np.testing.assert_allclose(a["risk"], b["risk"], rtol=1e-6, atol=1e-6)
            np.testing.assert_allclose(a["trajectories"], b["trajectories"], rtol=1e-6, atol=1e-6)


def test_pad_axis_equals_numpy_pad():
    from service.runtime import _pad_axis

    rng = np.random.default_rng(0)
    for a in (rng.normal(size=(2, 3, 4)).astype(np.float32), rng.normal(size=(2, 3)) > 0):
        for axis in range(a.ndim):
            widths = [(0, 0)] * a.ndim
            widths[axis] = (0, 5)
            got = _pad_axis(a, axis, a.shape[axis] + 5)
            assert got.dtype == a.dtype and np.array_equal(got, np.pad(a, widths))



def test_the_model_thread_takes_the_next_batch_while_the_event_loop_is_busy():
    """Batches follow each other on the model thread: a blocked event loop (parsing, answering)
    does not hold the next batch back, as handing each batch over from the loop did."""

    async def main():
        rec = _Recorder()
        slow = lambda segs: (time.sleep(0.05), rec(segs))[1]  # noqa: E731
        b = Batcher(slow, BatchPolicy(1, 100, 0.0, 10), Metrics())
        b.start()
        jobs = b.submit([(_Seg(i), 1) for i in range(3)], time.perf_counter() + 30)
        time.sleep(0.6)  # the event loop runs nothing meanwhile
        computed_while_blocked = list(rec.batches)
        results = await asyncio.gather(*(b.result(j) for j in jobs))
        b.close()
        await b.drained(5)
        return computed_while_blocked, results

    computed, results = asyncio.run(main())
    assert computed == [["s0"], ["s1"], ["s2"]]
    assert [r["id"] for r in results] == ["s0", "s1", "s2"]


def test_work_after_expired_heads_is_computed_and_the_expired_never_are():
    """Every queued job expires while the model waits for company; later work still runs."""

    async def main():
        rec = _Recorder()
        b = Batcher(rec, BatchPolicy(64, 1000, max_queue_delay_s=0.8, max_queue_segments=10), Metrics())
        b.start()
        outcomes = []
        for name, deadline in (("late", 0.1), ("later", 0.2)):
            job = b.submit([(_Seg(name), 1)], time.perf_counter() + deadline)[0]
            outcomes.append(await asyncio.gather(b.result(job), return_exceptions=True))
        while b.depth:
            await asyncio.sleep(0.01)
        job = b.submit([(_Seg("after"), 1)], time.perf_counter() + 10)[0]
        outcomes.append(await asyncio.wait_for(b.result(job), 5))
        b.close()
        await b.drained(5)
        return rec.batches, outcomes

    batches, outcomes = asyncio.run(main())
    assert all(isinstance(o[0], DeadlineExceeded) for o in outcomes[:2])
    assert outcomes[2]["id"] == "safter" and batches == [["safter"]]


def test_concurrent_submits_deadlines_and_cancels_answer_every_job_once():
    """Random arrivals, deadlines and cancellations from the event loop against the model thread:
    every accepted job ends answered, expired or cancelled; none abandoned before it was taken is
    computed; the queue depth returns to 0."""
    rng = np.random.default_rng(7)

    async def main():
        rec = _Recorder()
        slow = lambda segs: (time.sleep(0.002), rec(segs))[1]  # noqa: E731
        b = Batcher(slow, BatchPolicy(4, 1000, 0.001, 1000, batch_sizes=(1, 2, 4)), Metrics())
        b.start()
        tasks, jobs, refused = [], [], 0
        for i in range(300):
            deadline = time.perf_counter() + float(rng.choice([0.001, 0.02, 5.0]))
            try:
                job = b.submit([(_Seg(i), int(rng.integers(1, 9)))], deadline)[0]
            except QueueFull:  # admission: the estimated wait exceeds the deadline
                refused += 1
                continue
            jobs.append(job)
            tasks.append(asyncio.ensure_future(b.result(job)))
            if rng.random() < 0.2:
                tasks[int(rng.integers(0, len(tasks)))].cancel()
            if rng.random() < 0.3:
                await asyncio.sleep(0.001)
        outcomes = await asyncio.gather(*tasks, return_exceptions=True)
        b.close()
        assert await b.drained(10)
        return rec.batches, jobs, outcomes, b.depth, refused

    batches, jobs, outcomes, depth, refused = asyncio.run(main())
    assert len(jobs) + refused == 300
    computed = [i for x in batches for i in x]
    assert len(computed) == len(set(computed))  # nothing computed twice
    assert depth == 0
    for job, outcome in zip(jobs, outcomes, strict=True):
        assert isinstance(outcome, dict | DeadlineExceeded | asyncio.CancelledError)
        if isinstance(outcome, dict):
            assert outcome["id"] == job.segment.id and job.segment.id in computed
        if job.state == "abandoned":  # left before the model took it: never computed
            assert job.segment.id not in computed
    kinds = {type(o) for o in outcomes}
    assert dict in kinds and DeadlineExceeded in kinds


def test_a_batch_whose_bookkeeping_fails_is_still_answered():
    """The model thread posts every computed batch's answers even if recording it raises (a
    request whose job is computing waits for its answer without a deadline)."""

    async def main():
        rec, metrics = _Recorder(), Metrics()

        def broken(*_):
            raise RuntimeError("metrics backend down")

        metrics.batch_segments.observe = broken
        b = Batcher(rec, BatchPolicy(8, 100, 0.0, 10), metrics)
        b.start()
        jobs = b.submit([(_Seg(0), 1), (_Seg(1), 1)], time.perf_counter() + 30)
        results = await asyncio.wait_for(asyncio.gather(*(b.result(j) for j in jobs)), 5)
        b.close()
        await b.drained(5)
        return results

    assert [r["id"] for r in asyncio.run(main())] == ["s0", "s1"]


# --- two-stage scorers (--model-process): the second stage on the finisher thread ---------------


def _two_stage(first, second):
    """A scorer whose call runs `first(segments)` and returns the second stage, `second(segments)`."""

    def score(segments):
        first(segments)
        return lambda: second(segments)

    return score


def test_a_batchs_second_stage_overlaps_the_next_batchs_first():
    """Batch 1's second stage waits until batch 2's first stage has begun: only a batcher that
    runs the stages of consecutive batches at once answers (a serial one would wait forever)."""
    import threading

    second_began = threading.Event()
    first_stages: list[list[str]] = []

    def first(segs):
        first_stages.append([s.id for s in segs])
        if len(first_stages) == 2:
            second_began.set()

    def second(segs):
        if segs[0].id == "s0" and not second_began.wait(5):
            raise RuntimeError("the next batch's first stage never ran during this second stage")
        return [{"id": s.id} for s in segs]

    async def main():
        b = Batcher(_two_stage(first, second), BatchPolicy(1, 1024, 0.0, 100), Metrics())
        b.start()
        jobs = b.submit([(_Seg(0), 1), (_Seg(1), 1)], time.perf_counter() + 30)
        results = await asyncio.gather(*(b.result(j) for j in jobs))
        b.close()
        assert await b.drained(5)
        return results

    assert [r["id"] for r in asyncio.run(main())] == ["s0", "s1"]
    assert first_stages == [["s0"], ["s1"]]


def test_admission_estimates_overlapped_batches_at_the_model_threads_pace():
    """While second stages overlap the next first stages, batches follow each other at the first
    stage's pace: the wait estimate takes that, not both stages' sum (which would refuse work
    the server can do in time)."""
    stage_s = 0.04
    first = lambda segs: time.sleep(stage_s)  # noqa: E731
    second = lambda segs: (time.sleep(stage_s), [{"id": s.id} for s in segs])[1]  # noqa: E731

    async def main():
        b = Batcher(_two_stage(first, second), BatchPolicy(1, 1024, 0.0, 100), Metrics())
        b.start()
        jobs = b.submit([(_Seg(i), 1) for i in range(10)], time.perf_counter() + 30)
        await asyncio.gather(*(b.result(j) for j in jobs))
        b.close()
        assert await b.drained(5)
        return b

    b = asyncio.run(main())
    # nine batches handed over (~1 stage each), the last decoded on the model thread (~2 stages):
    # the EWMA sits near one stage; both stages' sum would put it at 2 x stage_s or more
    assert stage_s * 0.9 < b.wait_estimate.seconds_per_call < stage_s * 1.6
    assert b.wait_estimate.segments_per_s > 0.6 / stage_s
    # and a batch is answered one second stage after the model thread moves on: added to the wait
    assert stage_s * 0.9 < b.wait_estimate.finish_s < stage_s * 1.6
    assert b.wait_estimate.wait_s(0, 1, 0.0) == pytest.approx(
        b.wait_estimate.seconds_per_call + b.wait_estimate.finish_s
    )


def test_a_failing_second_stage_fails_its_batch_only_and_the_drain_waits_for_the_last():
    from service.errors import ComputeFailed

    def second(segs):
        time.sleep(0.05)
        if segs[0].id == "s1":
            raise RuntimeError("decoding failed")
        return [{"id": s.id} for s in segs]

    async def main():
        b = Batcher(_two_stage(lambda segs: None, second), BatchPolicy(1, 1024, 0.0, 100), Metrics())
        b.start()
        jobs = b.submit([(_Seg(i), 1) for i in range(4)], time.perf_counter() + 30)
        b.close()  # closed at once: what was accepted is still answered, second stages included
        outcomes = await asyncio.gather(*(b.result(j) for j in jobs), return_exceptions=True)
        assert await b.drained(5)
        return outcomes, b

    outcomes, b = asyncio.run(main())
    assert [o["id"] if isinstance(o, dict) else type(o).__name__ for o in outcomes] == [
        "s0", "ComputeFailed", "s2", "s3"]
    assert isinstance(outcomes[1], ComputeFailed) and b.depth == 0 and not b._computing
    assert b.batches_run == 4 and b._finisher is not None and not b._finisher.is_alive()


def test_a_lone_batchs_second_stage_runs_on_the_model_thread():
    """Nothing queued behind it: no overlap to win, so no hop to the finisher thread."""
    import threading

    seen: list[str] = []

    def second(segs):
        seen.append(threading.current_thread().name)
        return [{"id": s.id} for s in segs]

    async def main():
        b = Batcher(_two_stage(lambda segs: None, second), BatchPolicy(4, 1024, 0.0, 100), Metrics())
        b.start()
        for i in range(3):  # one at a time, each answered before the next is sent
            (job,) = b.submit([(_Seg(i), 1)], time.perf_counter() + 30)
            assert (await b.result(job))["id"] == f"s{i}"
        b.close()
        assert await b.drained(5)
        return b

    b = asyncio.run(main())
    assert seen == ["riskscreen-model"] * 3 and b._finisher is None


def _split_batches(split: bool, n: int) -> list[list[str]]:
    """n segments queued at once in front of a two-stage scorer: the first stages' batches."""
    firsts: list[list[str]] = []

    def second(segs):
        time.sleep(0.05)
        return [{"id": s.id} for s in segs]

    async def main():
        score = _two_stage(lambda segs: firsts.append([s.id for s in segs]), second)
        sizes = (1, 2, 4, 8, 16, 32, 64)
        policy = BatchPolicy(64, 1024, 0.0, 100, batch_sizes=sizes, split_for_overlap=split,
                             split_idle_backlog=False)  # as ScoringCore sets it for a two-stage scorer
        b = Batcher(score, policy, Metrics())
        b.start()
        jobs = b.submit([(_Seg(i), 1) for i in range(n)], time.perf_counter() + 30)
        results = await asyncio.gather(*(b.result(j) for j in jobs))
        b.close()
        assert await b.drained(5)
        assert [r["id"] for r in results] == [f"s{i}" for i in range(n)]

    asyncio.run(main())
    return firsts


def test_split_for_overlap_leaves_half_for_the_next_batch_while_nothing_is_decoded():
    """Everything fitting one batch: half now, the rest while that half is decoded, not all at once
    (which would leave the model process idle during the decoding); never halves under
    SPLIT_MIN_SEGMENTS, whose batches cost more per segment than the overlap wins."""
    from service.batcher import SPLIT_MIN_SEGMENTS

    assert SPLIT_MIN_SEGMENTS == 8
    assert [len(x) for x in _split_batches(True, 32)] == [16, 16]
    assert [len(x) for x in _split_batches(True, 16)] == [8, 8]
    assert [len(x) for x in _split_batches(True, 20)] == [8, 8, 4]  # half is 10: cut to the bucket 8
    assert [len(x) for x in _split_batches(True, 15)] == [8, 4, 2, 1]  # under 16: as without the option
    assert [len(x) for x in _split_batches(True, 8)] == [8]
    assert [len(x) for x in _split_batches(False, 32)] == [32]  # the option off: all of it
    assert [i for x in _split_batches(True, 32) for i in x] == [f"s{i}" for i in range(32)]


def test_decode_overlap_decodes_on_the_finisher_with_the_same_results(core):
    """--decode-overlap: a batch's decoding runs on the batcher's finisher thread while the next
    batch computes; the results are those of the one-stage call, bit for bit."""
    prepared = [core.prepare(make_segment(f"o{i}", n_agents=3 + i % 4, seed=i)) for i in range(12)]
    segs = [seg for seg, _ in prepared]
    first = core.runtime.score_in_stages(segs[:4], core.top_k)
    second = core.runtime.score_in_stages(segs[4:8], core.top_k)  # computed before the first decodes
    assert callable(first) and callable(second)
    assert_same_results(first(), core.runtime.score(segs[:4], core.top_k))
    assert_same_results(second(), core.runtime.score(segs[4:8], core.top_k))

    def serve(overlap: str):
        cfg = dataclasses.replace(core.cfg, decode_overlap=overlap, max_batch_segments=2)
        other = ScoringCore(cfg, core.runtime, Metrics())
        (scored,), _ = _serve(other, [prepared])
        return other, [s.result for s in scored]

    on, with_overlap = serve("on")
    off, without = serve("off")
    assert on.decode_overlap and not off.decode_overlap
    assert on.batcher._finisher is not None  # batches were queued behind each one: it decoded them
    assert off.batcher._finisher is None
    assert on.batcher.batches_run == off.batcher.batches_run == 6  # batches of 2 either way
    assert_same_results(with_overlap, without)


def test_a_failing_decode_under_overlap_fails_its_batch_only(core, monkeypatch):
    """--decode-overlap with the real runtime: a batch whose decoding raises on the finisher is
    answered ComputeFailed; the batches around it are answered with their results."""
    from service.errors import ComputeFailed

    prepared = [core.prepare(make_segment(f"f{i}", n_agents=3, seed=i)) for i in range(8)]
    real_decode = core.runtime.decode

    def decode(frames, outputs, top_k):
        if any(f.segment_id == "f2" for f in frames):
            raise RuntimeError("decoding failed")
        return real_decode(frames, outputs, top_k)

    monkeypatch.setattr(core.runtime, "decode", decode)
    cfg = dataclasses.replace(core.cfg, decode_overlap="on", max_batch_segments=2)
    other = ScoringCore(cfg, core.runtime, Metrics())
    out, drained = _serve(other, [[p] for p in prepared], return_exceptions=True)
    assert drained
    assert other.batcher._finisher is not None
    failed = {p[0].id for p, o in zip(prepared, out, strict=True) if isinstance(o, ComputeFailed)}
    assert "f2" in failed and len(failed) <= 2  # f2's batch of at most two
    for p, o in zip(prepared, out, strict=True):
        if p[0].id not in failed:
            assert o[0].result["id"] == p[0].id
