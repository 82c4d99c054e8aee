"""The batcher groups segments by agent bucket, cuts batches by estimated cost, counts padding,
and does not hold a lone request back; served results are unchanged by batching."""

from __future__ import annotations

import asyncio
import time

import numpy as np
import pytest
from service_support import build_test_model, make_segment

from service.batcher import Batcher, BatchPolicy
from service.config import load_service_config
from service.core import ScoringCore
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
    policy = BatchPolicy(8, 64, 0.05, 100, agent_buckets=(8, 32), double_buffer=False)
    batches, _, _ = _once(policy, [20] * 5 + [3] * 9)
    # bucket 32: at most 64 // 32 = 2 per batch; bucket 8: at most 8 (max_batch_segments)
    assert [len(b) for b in batches] == [2, 2, 1, 8, 1]
    assert [i for b in batches for i in b] == [f"s{i}" for i in range(14)]


def test_a_backlog_is_taken_half_at_a_time_so_the_next_batch_is_ready():
    async def main():
        rec = _Recorder()
        slow = lambda segs: (time.sleep(0.2), rec(segs))[1]  # noqa: E731
        b = Batcher(slow, BatchPolicy(8, 1024, 0.0, 100), Metrics())
        b.start()
        jobs = b.submit([(_Seg(0), 1)], time.perf_counter() + 30)
        await asyncio.sleep(0.05)  # s0 is computing: the next 8 queue behind it
        jobs += b.submit([(_Seg(i), 1) for i in range(1, 9)], time.perf_counter() + 30)
        results = await asyncio.gather(*(b.result(j) for j in jobs))
        b.close()
        await b.drained(5)
        return rec.batches, results

    batches, results = asyncio.run(main())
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


def test_grouped_batches_score_like_one_segment_at_a_time(core):
    segs = [make_segment(f"g{i}", n_agents=n, seed=i) for i, n in enumerate([1, 7, 2, 5, 3, 8, 4])]
    prepared = [core.prepare(s) for s in segs]

    async def main():
        core.batcher.start()
        core.ready = True
        scored = await core.score(prepared, time.perf_counter() + 30)
        core.batcher.close()
        await core.batcher.drained(5)
        return scored

    scored = asyncio.run(main())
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

