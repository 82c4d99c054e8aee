"""`--model-process`: features and onnxruntime in a child process (service.model_process).

The batch codec against the segments it packs; the child's forward pass, decoded here, against
ModelRuntime.score in this process (the same code on the same batches: equal bit for bit); a
child that raises, dies or hangs (its batch fails with an error, the next one is served by a new
child); and a real server on loopback with the option on, against one without it."""

from __future__ import annotations

import dataclasses
import os
import signal
import time

import httpx
import numpy as np
import pytest
from service_support import assert_same_results, build_test_model, child_pids, make_segment, server_handle

from model.features import (
    AGENT_TYPES,
    POLYLINE_TYPES,
    FeatureConfig,
    Polyline,
    Segment,
    ValidatedSegment,
    validate_segment,
)
from service.client import GrpcClient, HttpClient
from service.model_process import ModelProcess, ModelProcessError, pack_request, unpack_request
from service.runtime import ModelRuntime

CFG = FeatureConfig()
OPTIONS = dict(max_batch_segments=8, batch_buckets=(1, 4, 8), agent_buckets=(8,), polyline_buckets=(16,))
ARRAYS = ("length", "width", "x", "y", "vx", "vy", "heading", "valid")


@pytest.fixture(scope="module")
def model_path(tmp_path_factory):
    return build_test_model(tmp_path_factory.mktemp("mp") / "test-model.onnx")


def random_segment(rng: np.random.Generator, sid: str, n: int, n_poly: int) -> Segment:
    h = CFG.history
    heading = rng.uniform(-np.pi, np.pi, n)
    speed = rng.uniform(0.0, 12.0, n)
    t = np.arange(h) * CFG.dt
    start = np.array([1000.0, 980.0]) + rng.uniform(-20, 20, (n, 2))
    valid = rng.random((n, h)) > 0.2
    valid[:, -1] = True
    polylines = [
        Polyline(POLYLINE_TYPES[j % len(POLYLINE_TYPES)],
                 1000.0 + np.cumsum(rng.normal(0.0, 3.0, (int(rng.integers(2, 9)), 2)), axis=0))
        for j in range(n_poly)
    ]
    return Segment(
        id=sid, dt=0.1, agent_ids=[f"{sid}-a{i}" for i in range(n)],
        agent_types=[AGENT_TYPES[i % len(AGENT_TYPES)] for i in range(n)],
        length=rng.uniform(3.5, 5.0, n), width=rng.uniform(1.6, 2.0, n),
        x=start[:, :1] + speed[:, None] * np.cos(heading)[:, None] * t,
        y=start[:, 1:] + speed[:, None] * np.sin(heading)[:, None] * t,
        vx=np.repeat((speed * np.cos(heading))[:, None], h, 1),
        vy=np.repeat((speed * np.sin(heading))[:, None], h, 1),
        heading=np.repeat(heading[:, None], h, 1), valid=valid, polylines=polylines,
    )


def batch(seed: int, size: int) -> list[ValidatedSegment]:
    rng = np.random.default_rng(seed)
    return [validate_segment(random_segment(rng, f"s{seed}-{i}", int(rng.integers(1, 8)),
                                            int(rng.integers(0, 12))), CFG) for i in range(size)]


def assert_same_segment(a: Segment, b: Segment) -> None:
    assert type(a) is type(b)
    assert (a.id, a.dt, a.agent_ids, a.agent_types) == (b.id, b.dt, b.agent_ids, b.agent_types)
    for name in ARRAYS:
        x, y = getattr(a, name), getattr(b, name)
        assert x.dtype == y.dtype and x.shape == y.shape, name
        np.testing.assert_array_equal(x, y, err_msg=name)
    assert [p.type for p in a.polylines] == [p.type for p in b.polylines]
    for p, q in zip(a.polylines, b.polylines, strict=True):
        assert p.points.dtype == q.points.dtype
        np.testing.assert_array_equal(p.points, q.points)


# --- the codec ----------------------------------------------------------------------------------


@pytest.mark.parametrize("seed", range(6))
def test_packed_segments_come_back_equal_and_of_their_class(seed):
    segments = batch(seed, 5)
    rng = np.random.default_rng(100 + seed)
    segments.append(random_segment(rng, "plain", 3, 4))  # not validated: stays a plain Segment
    segments.append(validate_segment(random_segment(rng, "no-map", 2, 0), CFG))
    _, back = unpack_request(pack_request(segments, None))
    for a, b in zip(back, segments, strict=True):
        assert_same_segment(a, b)


def test_an_empty_batch_packs():
    assert unpack_request(pack_request([], None)) == (None, [])


# --- the model process against the model in this process ----------------------------------------


@pytest.fixture(scope="module")
def runtime_options(model_path):
    return dict(path=str(model_path), intra_op_threads=1, **OPTIONS)


@pytest.fixture(scope="module")
def model_process(runtime_options):
    mp = ModelProcess(runtime_options, warm=False)
    mp.start()
    yield mp
    mp.close()


def test_the_child_scores_as_the_model_in_this_process(model_process, runtime_options):
    runtime = ModelRuntime(**runtime_options)
    decoder = ModelRuntime(**runtime_options)
    decoder.release_session()  # without a session every batch goes to the child (none is lone)
    score = model_process.scorer(decoder)
    for seed, size in ((1, 1), (2, 3), (3, 8)):
        segments = batch(seed, size)
        finish = score(segments, 2)  # the child's stage ran; decoding is left
        assert callable(finish)
        assert_same_results(finish(), runtime.score(segments, 2))
    frames, _ = model_process.forward(segments)
    assert all(f.segment is s for f, s in zip(frames, segments, strict=True))  # not copies


def test_a_batch_decoded_in_the_child_is_the_model_in_this_process(model_process, runtime_options):
    runtime = ModelRuntime(**runtime_options)
    for seed, size in ((5, 1), (6, 4), (7, 8)):
        segments = batch(seed, size)
        assert_same_results(model_process.decoded(segments, 2), runtime.score(segments, 2))


def test_the_child_decodes_while_the_worker_is_behind_and_stops_when_it_catches_up(runtime_options):
    """Decodings the finisher has not finished when the next batch's outputs come back move the
    batch after to the child; once the worker's decodings are done it decodes again."""
    runtime = ModelRuntime(**runtime_options)
    decoder = ModelRuntime(**runtime_options)
    decoder.release_session()
    where = []
    mp = ModelProcess(runtime_options, warm=False, on_decoded=where.append)
    mp.start()
    try:
        score = mp.scorer(decoder)
        batches = [batch(20 + i, 2) for i in range(5)]
        first = score(batches[0], 2)  # worker; nothing outstanding before it
        second = score(batches[1], 2)  # worker; the first is still undecoded when it comes back
        assert callable(first) and callable(second)
        third = score(batches[2], 2)  # the worker is behind: decoded in the child, results whole
        assert isinstance(third, list)
        assert_same_results(third, runtime.score(batches[2], 2))
        assert_same_results(first(), runtime.score(batches[0], 2))
        fourth = score(batches[3], 2)  # the second still owed when the third came back: child
        assert isinstance(fourth, list)
        assert_same_results(fourth, runtime.score(batches[3], 2))
        assert_same_results(second(), runtime.score(batches[1], 2))
        fifth = score(batches[4], 2)  # the second was still owed when the fourth came back: child
        assert isinstance(fifth, list)
        sixth = score(batches[0], 2)  # nothing owed when the fifth came back: two stages again
        assert callable(sixth)
        assert_same_results(sixth(), runtime.score(batches[0], 2))
        assert where == ["child", "worker", "child", "worker", "child", "worker"]
    finally:
        mp.close()


def test_a_lone_segment_with_nothing_to_overlap_is_scored_whole_in_the_worker(runtime_options):
    """One segment while no decoding is owed: the worker's own session scores it (no trip to the
    child, which is not even needed then); anything else goes to the child as before."""
    runtime = ModelRuntime(**runtime_options)
    worker = ModelRuntime(**runtime_options)  # the server keeps its session with --model-process
    where = []
    mp = ModelProcess(runtime_options, warm=False, on_decoded=where.append)
    mp.start()
    try:
        score = mp.scorer(worker)
        one, two = batch(30, 1), batch(31, 2)
        alone = score(one, 2)
        assert isinstance(alone, list)
        assert_same_results(alone, runtime.score(one, 2))
        pair = score(two, 2)  # two segments: the child's stage, decoding left
        assert callable(pair)
        owed = score(one, 2)  # one segment, but the pair's decoding is owed: to the child
        assert callable(owed)
        assert_same_results(pair(), runtime.score(two, 2))
        assert_same_results(owed(), runtime.score(one, 2))
        os.kill(mp.pid, signal.SIGKILL)
        mp._proc.join(10)
        assert_same_results(score(one, 2), runtime.score(one, 2))  # the dead child is not needed
        assert mp.restarts == 0
        assert_same_results(score(two, 2)(), runtime.score(two, 2))  # this batch starts it again
        assert mp.restarts == 1
        assert where == ["alone", "worker", "worker", "alone", "worker"]
    finally:
        mp.close()


def score_now(mp, segments, runtime):
    return mp.scorer(runtime)(segments, 2)()


def test_a_batch_the_child_cannot_score_fails_and_the_child_serves_on(model_process):
    good = batch(4, 1)[0]
    broken = dataclasses.replace(good, agent_ids=good.agent_ids[:-1] + ["x", "y"])  # rows != ids
    pid = model_process.pid
    with pytest.raises(ModelProcessError, match="the model process raised: ValueError: "):
        model_process.forward([broken])
    assert len(model_process.forward(batch(4, 2))[0]) == 2
    assert model_process.pid == pid and model_process.restarts == 0


def test_a_killed_child_is_started_again_before_the_next_batch(runtime_options):
    restarts = []
    mp = ModelProcess(runtime_options, warm=False, on_restart=lambda: restarts.append(1))
    mp.start()
    try:
        first = mp.pid
        runtime = ModelRuntime(**runtime_options)
        want = score_now(mp, batch(5, 2), runtime)
        os.kill(first, signal.SIGKILL)
        deadline = time.monotonic() + 10
        while mp._proc.is_alive() and time.monotonic() < deadline:
            time.sleep(0.05)
        assert_same_results(score_now(mp, batch(5, 2), runtime), want)
        assert mp.pid != first and mp.restarts == 1 and restarts == [1]
    finally:
        mp.close()
    assert mp._proc is None


def test_a_hung_child_fails_its_batch_in_time_and_is_replaced(runtime_options):
    mp = ModelProcess(runtime_options, warm=False, reply_timeout_s=1.0)
    mp.start()
    try:
        hung = mp.pid
        os.kill(hung, signal.SIGSTOP)
        t0 = time.monotonic()
        with pytest.raises(ModelProcessError, match="no answer from the model process in 1 s"):
            mp.forward(batch(6, 1))
        assert time.monotonic() - t0 < 15  # the wait, then the stopped child is killed
        with pytest.raises(ProcessLookupError):
            os.kill(hung, 0)
        assert len(mp.forward(batch(6, 1))[0]) == 1 and mp.restarts == 1
    finally:
        mp.close()


def test_a_model_the_child_cannot_open_is_a_clear_start_error(tmp_path):
    bad = tmp_path / "not-a-model.onnx"
    bad.write_bytes(b"not onnx")
    mp = ModelProcess(dict(path=str(bad)), warm=False)
    with pytest.raises(ModelProcessError, match="failed to start: ModelLoadError: .*not-a-model.onnx"):
        mp.start()
    assert mp._proc is None


# --- a real server with --model-process ---------------------------------------------------------


def _children(pid: int) -> set[int]:
    """The spawned processes (model processes) among `pid`'s children; not multiprocessing's
    resource tracker, which the first spawn in a process starts too (when this test runs alone)."""
    return {c for c in child_pids(pid) if b"spawn_main" in _cmdline(c)}


def _cmdline(pid: int) -> bytes:
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as f:
            return f.read()
    except OSError:
        return b""


def test_a_server_with_a_model_process_answers_as_one_without(model_path):
    segments = [make_segment(f"m{i}", n_agents=1 + i % 5, seed=i, with_map=i % 2 == 0) for i in range(6)]
    knobs = dict(OPTIONS, max_queue_delay_ms=5.0)
    with server_handle(model_path, **knobs) as plain, HttpClient(plain.http_url, timeout_s=30) as c:
        want = c.score(segments)
    before = _children(os.getpid())
    with server_handle(model_path, model_process=True, **knobs) as handle:
        kids = _children(os.getpid()) - before
        assert len(kids) == 1  # the model process, started by the server
        with HttpClient(handle.http_url, timeout_s=30) as c, GrpcClient(handle.grpc_target) as g:
            for got in (c.score(segments), g.score(segments)):
                for r, w in zip(got, want, strict=True):
                    assert {k: v for k, v in r.items() if not k.endswith("_ms")} == {
                        k: v for k, v in w.items() if not k.endswith("_ms")}
            os.kill(kids.pop(), signal.SIGKILL)  # the next request's batch starts a new child
            time.sleep(0.5)
            again = c.score(segments[:4])  # one batch of 4 (a lone segment is scored in the worker)
            assert [r["scenario_score"] for r in again] == [w["scenario_score"] for w in want[:4]]
            metrics = httpx.get(f"{handle.http_url}/metrics", timeout=10).text
            assert "riskscreen_model_process_restarts_total 1.0" in metrics
            decoded = [float(line.split()[1]) for line in metrics.splitlines()
                       if line.startswith("riskscreen_model_process_decoded_batches_total{")]
            assert decoded and sum(decoded) >= 2  # both requests' batches, and the one after the kill
            model = httpx.get(f"{handle.http_url}/v2/models/test-model", timeout=10).json()
            assert [t["name"] for t in model["inputs"]][:2] == ["agent_hist", "agent_hist_mask"]
            kids = _children(os.getpid()) - before
    deadline = time.monotonic() + 10
    while any(os.path.exists(f"/proc/{k}") and _is_running(k) for k in kids) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not any(_is_running(k) for k in kids)  # stopping the server stopped its model process


def _is_running(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def test_close_does_not_wait_for_a_hung_batch_and_starts_no_child_after(runtime_options):
    import threading

    mp = ModelProcess(runtime_options, warm=False)  # the default reply timeout: 120 s
    mp.start()
    hung = mp.pid
    os.kill(hung, signal.SIGSTOP)
    failed: list[BaseException] = []

    def batch_call():
        try:
            mp.forward(batch(8, 1))
        except ModelProcessError as exc:
            failed.append(exc)

    caller = threading.Thread(target=batch_call)
    caller.start()
    time.sleep(0.3)  # the batch is waiting for the stopped child
    t0 = time.monotonic()
    mp.close()
    caller.join(20)
    assert time.monotonic() - t0 < 15 and not caller.is_alive() and failed
    assert not _is_running(hung)
    with pytest.raises(ModelProcessError, match="closed"):
        mp.forward(batch(8, 1))
    assert mp._proc is None and mp.restarts == 0


def test_the_child_ignores_sigterm_and_sigint_and_ends_when_the_pipe_closes(model_process):
    pid = model_process.pid
    os.kill(pid, signal.SIGTERM)
    os.kill(pid, signal.SIGINT)
    time.sleep(0.3)
    assert len(model_process.forward(batch(9, 2))[0]) == 2 and model_process.pid == pid
