"""Service units without servers: config precedence, buckets and padding, schema limits, the batcher."""

from __future__ import annotations

import asyncio
import gc
import math
import time

import numpy as np
import pytest
from service_support import build_test_model, make_segment

from model.features import FeatureConfig, Polyline, Segment, build_features, decode_outputs
from risk_labels.config import ConfigError
from service.batcher import Batcher, BatchPolicy, ComputeFailed, DeadlineExceeded, Draining, QueueFull
from service.config import BUNDLED_MODEL_PATH, env_var, knob_names, load_service_config
from service.metrics import Metrics
from service.runtime import ModelRuntime, bucket_sizes, pad_batch, pick_bucket
from service.schemas import InputLimits, build_schemas

# --- config -----------------------------------------------------------------------------------


def test_config_defaults_serve_the_bundled_model():
    cfg = load_service_config(environ={})
    assert cfg.model == str(BUNDLED_MODEL_PATH)
    assert (cfg.http_port, cfg.grpc_port, cfg.max_batch_segments, cfg.max_queue_delay_ms) == (
        8000,
        50051,
        64,
        2.0,
    )


def test_config_precedence_defaults_then_toml_then_env_then_cli(tmp_path):
    toml = tmp_path / "svc.toml"
    toml.write_text("http_port = 9001\ngrpc_port = 9002\nmax_queue_delay_ms = 7.0\n")
    env = {
        env_var("grpc_port"): "9102",
        env_var("max_queue_delay_ms"): "3.5",
        env_var("agent_buckets"): "4, 12",
    }
    cfg = load_service_config(toml, {"max_queue_delay_ms": 1.25, "http_port": None}, environ=env)
    assert cfg.http_port == 9001  # TOML (CLI None = not given)
    assert cfg.grpc_port == 9102  # env beats TOML
    assert cfg.max_queue_delay_ms == 1.25  # CLI beats env
    assert cfg.agent_buckets == (4, 12)


def test_every_knob_has_an_env_var():
    env = {env_var("warmup"): "false", env_var("providers"): "CPUExecutionProvider", env_var("top_k"): "3"}
    cfg = load_service_config(environ=env)
    assert cfg.warmup is False and cfg.providers == ("CPUExecutionProvider",) and cfg.top_k == 3
    assert all(env_var(n).startswith("RISKSCREEN_") for n in knob_names())


@pytest.mark.parametrize(
    "env, needle",
    [
        ({"RISKSCREEN_HTTP_PORT": "eighty"}, "http_port"),
        ({"RISKSCREEN_MAX_BATCH_SEGMENTS": "0"}, "max_batch_segments"),
        ({"RISKSCREEN_GRPC_PORT": "70000"}, "grpc_port"),
        ({"RISKSCREEN_WARMUP": "maybe"}, "warmup"),
        ({"RISKSCREEN_IO_BINDING": "sometimes"}, "io_binding"),
        ({"RISKSCREEN_DECODE_OVERLAP": "yes"}, "decode_overlap"),
    ],
)
def test_bad_config_values_name_the_knob(env, needle):
    with pytest.raises(ConfigError, match=needle):
        load_service_config(environ=env)


# --- buckets and padding ------------------------------------------------------------------------


def test_buckets_always_include_the_maximum_and_pick_the_smallest_fit():
    b = bucket_sizes((16, 4, 64, 200), 32)
    assert b == (4, 16, 32)
    assert [pick_bucket(v, b) for v in (1, 4, 5, 16, 17, 32)] == [4, 4, 16, 16, 32, 32]
    with pytest.raises(ValueError):
        pick_bucket(33, b)


@pytest.fixture(scope="module")
def test_model(tmp_path_factory):
    return build_test_model(tmp_path_factory.mktemp("model") / "test.onnx")


def _segments(n: int):
    cfg = FeatureConfig()
    out = []
    for i in range(n):
        d = make_segment(f"s{i}", n_agents=1 + i % 4, seed=i)
        a = d["agents"]
        out.append(
            Segment(
                id=d["id"],
                dt=0.1,
                agent_ids=[x["id"] for x in a],
                agent_types=[x["type"] for x in a],
                length=np.array([x["length"] for x in a]),
                width=np.array([x["width"] for x in a]),
                x=np.array([x["x"] for x in a]),
                y=np.array([x["y"] for x in a]),
                vx=np.array([x["vx"] for x in a]),
                vy=np.array([x["vy"] for x in a]),
                heading=np.array([x["heading"] for x in a]),
                valid=np.ones((len(a), 10), bool),
                polylines=[Polyline(p["type"], np.array(p["points"])) for p in d["map"]["polylines"]],
            )
        )
    return cfg, out


def test_padded_bucketed_scoring_equals_unpadded_direct_call(test_model):
    """runtime.score pads batch, agents and polylines to buckets; results must not change."""
    rt = ModelRuntime(
        test_model,
        providers=("CPUExecutionProvider",),
        max_batch_segments=8,
        batch_buckets=(8,),
        agent_buckets=(16,),
        polyline_buckets=(8,),
    )
    cfg, segs = _segments(3)
    got = rt.score(segs, top_k=6)
    for seg, res in zip(segs, got, strict=True):
        batch, frames = build_features([seg], cfg)
        out = rt.run(dict(batch))
        want = decode_outputs(frames, out["traj"], out["risk"], out["mode_logits"], top_k=6, cfg=cfg)[0]
        assert res["id"] == want["id"] and res["score"] == pytest.approx(want["score"], rel=1e-6)
        for a, b in zip(res["agents"], want["agents"], strict=True):
            np.testing.assert_allclose(a["trajectories"], b["trajectories"], rtol=1e-6, atol=1e-6)
            np.testing.assert_allclose(a["risk"], b["risk"], rtol=1e-6)
            np.testing.assert_allclose(a["probabilities"], b["probabilities"], rtol=1e-6)


@pytest.mark.parametrize("output,where", [("traj", (1, 0, 2, 5, 1)), ("risk", (1, 1, 0, 3)),
                                          ("mode_logits", (1, 4)), ("traj", (1, 0, 0, 0, 0))])
def test_a_segment_the_network_answers_with_nan_or_inf_is_refused_alone(test_model, output, where):
    """One non-finite value in one segment's outputs makes that segment a NonFiniteOutput (answered
    as an internal error) and leaves the others as they were; padding rows do not count."""
    from service.runtime import NonFiniteOutput

    rt = ModelRuntime(test_model, providers=("CPUExecutionProvider",))
    _, segs = _segments(3)
    frames, outputs = rt.forward(segs)
    clean = rt.decode(frames, {k: v.copy() for k, v in outputs.items()}, 6)
    for value in (np.nan, np.inf):
        spoilt = {k: v.copy() for k, v in outputs.items()}
        spoilt[output][where] = value
        got = rt.decode(frames, spoilt, 6)
        assert isinstance(got[1], NonFiniteOutput) and segs[1].id in str(got[1])
        for i in (0, 2):
            assert got[i]["score"] == clean[i]["score"]
    padded = {k: v.copy() for k, v in outputs.items()}
    padded["traj"][0, frames[0].num_agents:] = np.nan  # rows past the real agents are not answered
    assert all(isinstance(r, dict) for r in rt.decode(frames, padded, 6))


def test_io_binding_gives_the_plain_run_outputs(test_model):
    """The IO-binding path (the default on a GPU provider) returns exactly what session.run returns;
    on the CPU provider `auto` leaves it off. (Checked here on the CPU: no GPU in CI.)"""
    from service.runtime import dummy_features

    plain = ModelRuntime(test_model, providers=("CPUExecutionProvider",))
    bound = ModelRuntime(test_model, providers=("CPUExecutionProvider",), io_binding="on")
    assert not plain.io_binding and bound.io_binding and bound.describe()["io_binding"] is True
    feeds = dummy_features(plain.feature_config, 2, 4, 8)
    feeds["agent_hist"] = np.random.default_rng(1).normal(0, 1, feeds["agent_hist"].shape).astype(np.float32)
    feeds["agent_hist"] = feeds["agent_hist"][:, :, ::-1]  # a non-contiguous view must bind too
    a, b = plain.run(feeds), bound.run(feeds)
    assert list(a) == list(b)
    for name in a:
        np.testing.assert_array_equal(a[name], b[name], err_msg=name)
    _, segs = _segments(3)
    assert [r["score"] for r in plain.score(segs, 2)] == [r["score"] for r in bound.score(segs, 2)]


def test_pad_batch_repeats_row_zero_and_masks_extra_rows(test_model):
    cfg, segs = _segments(2)
    batch, _ = build_features(segs, cfg)
    n, m = batch["agent_mask"].shape[1], batch["map_mask"].shape[1]
    padded = pad_batch(batch, 4, n + 3, m + 2)
    assert padded["agent_hist"].shape[:2] == (4, n + 3) and padded["map_points"].shape[:2] == (4, m + 2)
    assert not padded["agent_mask"][:2, n:].any() and not padded["map_mask"][:2, m:].any()
    np.testing.assert_array_equal(padded["agent_pose"][2], padded["agent_pose"][0])


def test_warm_up_runs_every_bucket_shape(test_model):
    rt = ModelRuntime(
        test_model,
        providers=("CPUExecutionProvider",),
        max_batch_segments=4,
        batch_buckets=(1, 2),
        agent_buckets=(4,),
        polyline_buckets=(8, 16),
    )
    assert (
        rt.buckets.batch == (1, 2, 4) and rt.buckets.agents == (4, 32) and rt.buckets.polylines == (8, 16, 64)
    )
    assert rt.warm_up() == 3 * 2 * 3
    assert rt.num_modes == 6 and rt.provider == "CPUExecutionProvider"


def test_model_without_metadata_is_refused_clearly(tmp_path):
    import onnx

    from service.runtime import ModelLoadError

    path = build_test_model(tmp_path / "m.onnx")
    proto = onnx.load(str(path))
    del proto.metadata_props[:]
    onnx.save(proto, str(path))
    with pytest.raises(ModelLoadError, match="feature_config"):
        ModelRuntime(path, providers=("CPUExecutionProvider",))
    with pytest.raises(ModelLoadError, match="does not exist"):
        ModelRuntime(tmp_path / "missing.onnx")


# --- schemas ------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def schemas():
    return build_schemas(
        InputLimits(
            history=10,
            max_agents=4,
            dt=0.1,
            dt_tolerance=1e-3,
            max_coordinate_m=1e6,
            max_segments_per_request=3,
            max_polylines=5,
            max_points_per_polyline=10,
            max_payload_bytes=1000,
        )
    )


def _first_error(schemas, payload):
    from pydantic import ValidationError

    from service.schemas import error_list

    with pytest.raises(ValidationError) as info:
        schemas.segment_one.validate_python(payload)
    return error_list(info.value)[0]


def _mutated(fn):
    seg = make_segment("m", n_agents=2)
    fn(seg)
    return seg


@pytest.mark.parametrize(
    "mutate, field, words",
    [
        (lambda s: s["agents"][1]["x"].__setitem__(2, float("nan")), "agents[1].x[2]", "finite"),
        (lambda s: s["agents"][0]["vy"].__setitem__(0, float("inf")), "agents[0].vy[0]", "finite"),
        (lambda s: s["agents"][0]["heading"].pop(), "agents[0].heading", "equal length"),
        (lambda s: s["agents"].clear(), "agents", "at least 1"),
        (
            lambda s: s["agents"].extend([dict(s["agents"][0], id=f"x{i}") for i in range(3)]),
            "agents",
            "at most 4",
        ),
        (lambda s: s["agents"][0].__setitem__("type", "spaceship"), "agents[0].type", "unknown agent type"),
        (lambda s: s["agents"][0].__setitem__("length", "long"), "agents[0].length", "number"),
        (lambda s: s["agents"][0].__setitem__("width", -1.0), "agents[0].width", "greater than 0"),
        (lambda s: s.__setitem__("dt", 0.0), "dt", "greater than 0"),
        (lambda s: s.__setitem__("dt", 0.2), "dt", "sampling period"),
        (lambda s: s["agents"][1].__setitem__("id", "agent-0"), "agents", "duplicate"),
        (
            lambda s: [
                a.__setitem__(k, a[k] * 2) for a in s["agents"] for k in ("x", "y", "vx", "vy", "heading")
            ],
            "agents[0].x",
            "at most 10",
        ),
        (lambda s: s["map"]["polylines"][0].__setitem__("type", "river"), "map.polylines[0].type", "unknown"),
        (lambda s: s.__setitem__("colour", "red"), "colour", "Extra inputs"),
        (lambda s: s["agents"][0].__setitem__("valid", [False] * 10), "agents[0]", "no observed frame"),
    ],
)
def test_schema_rejects_bad_segments_naming_field_and_reason(schemas, mutate, field, words):
    err = _first_error(schemas, _mutated(mutate))
    assert err["field"] == field
    assert words in err["msg"]


def test_schema_accepts_short_histories_and_aliases(schemas):
    seg = make_segment("ok", n_agents=2, t=4)
    seg["agents"][0]["type"] = "pedestrian/bicycle"
    parsed = schemas.segment_one.validate_python(seg)
    assert parsed.agents[0].type == "bicycle" and len(parsed.agents[1].x) == 4


# --- batcher ------------------------------------------------------------------------------------


class _Recorder:
    """A fake model: records batch sizes, answers each segment with its id, optionally blocks."""

    def __init__(self, delay_s: float = 0.0):
        self.batches: list[list[str]] = []
        self.delay_s = delay_s

    def __call__(self, segments):
        time.sleep(self.delay_s)
        self.batches.append([s.id for s in segments])
        return [{"id": s.id} for s in segments]


class _Seg:
    def __init__(self, i):
        self.id = f"s{i}"


def _run(coro):
    return asyncio.run(coro)


def _batch_at_once(policy: BatchPolicy, n_segments: int, agents_each: int) -> tuple[list, list]:
    """(batches the model saw, answers in submission order) for one request of `n_segments`."""

    async def main():
        rec = _Recorder()
        b = Batcher(rec, policy, Metrics())
        b.start()
        jobs = b.submit([(_Seg(i), agents_each) for i in range(n_segments)], time.perf_counter() + 10)
        results = await asyncio.gather(*(b.result(j) for j in jobs))
        b.close()
        await b.drained(5)
        return rec.batches, results

    return _run(main())


def test_batcher_cuts_batches_by_segments_and_agents():
    policy = BatchPolicy(
        max_batch_segments=3, max_batch_agents=5, max_queue_delay_s=0.2, max_queue_segments=100
    )
    batches, results = _batch_at_once(policy, 7, 2)
    assert [r["id"] for r in results] == [f"s{i}" for i in range(7)]  # each job gets its own answer
    assert all(len(x) <= 3 and 2 * len(x) <= 5 for x in batches)  # agents cap 5 -> at most 2 per batch
    assert [i for x in batches for i in x] == [f"s{i}" for i in range(7)]  # FIFO, nothing lost


def test_batcher_cuts_batches_to_allowed_sizes_instead_of_padding():
    batches, results = _batch_at_once(BatchPolicy(8, 100, 0.2, 100, batch_sizes=(1, 2, 4, 8)), 7, 1)
    assert [len(x) for x in batches] == [4, 2, 1]  # 7 = 4 + 2 + 1, in arrival order
    assert [i for x in batches for i in x] == [r["id"] for r in results] == [f"s{i}" for i in range(7)]


def test_batcher_waits_max_queue_delay_to_fill_a_batch():
    async def main():
        rec = _Recorder()
        b = Batcher(rec, BatchPolicy(8, 100, max_queue_delay_s=0.3, max_queue_segments=100), Metrics())
        b.start()
        first = b.submit([(_Seg(0), 1)], time.perf_counter() + 10)
        await asyncio.sleep(0.05)
        later = b.submit([(_Seg(1), 1), (_Seg(2), 1)], time.perf_counter() + 10)
        await asyncio.gather(*(b.result(j) for j in first + later))
        b.close()
        await b.drained(5)
        return rec.batches

    assert _run(main()) == [["s0", "s1", "s2"]]


def test_batcher_bounded_queue_refuses_whole_requests_and_draining_refuses_all():
    async def main():
        rec = _Recorder()
        metrics = Metrics()
        b = Batcher(rec, BatchPolicy(8, 100, max_queue_delay_s=0.2, max_queue_segments=3), metrics)
        b.start()
        jobs = b.submit([(_Seg(0), 1), (_Seg(1), 1)], time.perf_counter() + 10)
        with pytest.raises(QueueFull):
            b.submit([(_Seg(2), 1), (_Seg(3), 1)], time.perf_counter() + 10)  # 2 + 2 > 3: none queued
        jobs += b.submit([(_Seg(4), 1)], time.perf_counter() + 10)
        b.close()
        with pytest.raises(Draining):
            b.submit([(_Seg(5), 1)], time.perf_counter() + 10)
        results = await asyncio.gather(*(b.result(j) for j in jobs))
        assert await b.drained(5)
        return rec.batches, results, metrics

    batches, results, metrics = _run(main())
    assert [r["id"] for r in results] == ["s0", "s1", "s4"]  # everything accepted was answered
    assert [i for x in batches for i in x] == ["s0", "s1", "s4"]
    assert metrics.rejections.labels("queue_full")._value.get() == 2
    assert metrics.rejections.labels("draining")._value.get() == 1


def test_batcher_deadline_in_queue_answers_without_computing():
    async def main():
        rec = _Recorder()
        b = Batcher(rec, BatchPolicy(8, 100, max_queue_delay_s=0.4, max_queue_segments=10), Metrics())
        b.start()
        short = b.submit([(_Seg(0), 1)], time.perf_counter() + 0.05)
        long = b.submit([(_Seg(1), 1)], time.perf_counter() + 10)
        with pytest.raises(DeadlineExceeded):
            await b.result(short[0])
        assert (await b.result(long[0]))["id"] == "s1"
        b.close()
        await b.drained(5)
        return rec.batches

    assert _run(main()) == [["s1"]]  # the expired segment never reached the model


def test_batcher_results_of_one_request_expire_the_queued_and_wait_for_the_computing():
    """One request of three segments, batches of one, the model slower than the deadline: the
    segment being computed at the deadline is answered, the two still queued are answered
    DeadlineExceeded in order and never computed."""

    async def main():
        rec = _Recorder(delay_s=0.2)
        b = Batcher(rec, BatchPolicy(1, 100, 0.0, 10), Metrics())
        b.start()
        jobs = b.submit([(_Seg(i), 1) for i in range(3)], time.perf_counter() + 0.1)
        outcomes = await b.results(jobs)
        b.close()
        await b.drained(5)
        return rec.batches, outcomes

    batches, outcomes = _run(main())
    assert outcomes[0] == {"id": "s0"} and batches == [["s0"]]
    assert all(isinstance(o, DeadlineExceeded) and "in the queue" in str(o) for o in outcomes[1:])


def test_batcher_results_cancelled_abandon_what_is_not_taken_and_leave_no_unread_error(caplog):
    """The caller goes away while its first segment computes and after the deadline expired the
    others: none of those is computed, and no future is left holding an error nobody read
    (asyncio would log it when the future is collected)."""

    async def main():
        rec = _Recorder(delay_s=0.3)
        b = Batcher(rec, BatchPolicy(1, 100, 0.0, 10), Metrics())
        b.start()
        jobs = b.submit([(_Seg(i), 1) for i in range(3)], time.perf_counter() + 0.1)
        waiting = asyncio.ensure_future(b.results(jobs))
        await asyncio.sleep(0.15)
        waiting.cancel()
        with pytest.raises(asyncio.CancelledError):
            await waiting
        b.close()
        await b.drained(5)
        return rec.batches, [j.state for j in jobs]

    with caplog.at_level("ERROR", logger="asyncio"):
        batches, states = _run(main())
        gc.collect()
    assert batches == [["s0"]]
    assert states[1:] == ["abandoned", "abandoned"]
    assert not [r for r in caplog.records if "never retrieved" in r.getMessage()]


def test_batcher_compute_failure_answers_every_job():
    def broken(segments):
        raise RuntimeError("boom")

    async def main():
        b = Batcher(broken, BatchPolicy(8, 100, 0.0, 10), Metrics())
        b.start()
        jobs = b.submit([(_Seg(0), 1), (_Seg(1), 1)], time.perf_counter() + 10)
        outcomes = await asyncio.gather(*(b.result(j) for j in jobs), return_exceptions=True)
        b.close()
        await b.drained(5)
        return outcomes

    outcomes = _run(main())
    assert all(isinstance(o, ComputeFailed) and "scoring failed" in str(o) for o in outcomes)
    assert not any("boom" in str(o) for o in outcomes)  # internals go to the log, not the answer


def test_batcher_drain_timeout_answers_leftovers_unavailable():
    async def main():
        rec = _Recorder(delay_s=0.3)
        b = Batcher(rec, BatchPolicy(1, 100, 0.0, 10), Metrics())
        b.start()
        jobs = b.submit([(_Seg(i), 1) for i in range(4)], time.perf_counter() + 10)
        await asyncio.sleep(0.05)
        b.close()
        complete = await b.drained(0.1)
        outcomes = await asyncio.gather(*(b.result(j) for j in jobs), return_exceptions=True)
        return complete, outcomes

    complete, outcomes = _run(main())
    assert complete is False
    assert sum(isinstance(o, Draining) for o in outcomes) >= 2  # queued ones: told, not dropped
    assert all(isinstance(o, dict | Draining | asyncio.CancelledError) for o in outcomes)


def test_before_warm_up_ends_live_is_200_ready_503_and_work_is_refused(test_model):
    import httpx

    from service.config import load_service_config
    from service.core import ScoringCore
    from service.http_app import create_app

    async def main():
        cfg = load_service_config(overrides={"model": str(test_model)}, environ={})
        rt = ModelRuntime(
            test_model, providers=("CPUExecutionProvider",), batch_buckets=(1,), max_batch_segments=1
        )
        core = ScoringCore(cfg, rt, Metrics())
        core.batcher.start()
        transport = httpx.ASGITransport(app=create_app(core))
        async with httpx.AsyncClient(transport=transport, base_url="http://t") as c:
            live = await c.get("/v2/health/live")
            ready = await c.get("/v2/health/ready")
            scored = await c.post("/score", json=make_segment("early"))
            core.ready = True
            ready_after = await c.get("/v2/health/ready")
            ok = await c.post("/score", json=make_segment("later"))
        core.batcher.close()
        await core.batcher.drained(5)
        return live, ready, scored, ready_after, ok

    live, ready, scored, ready_after, ok = _run(main())
    assert live.status_code == 200 and ready.status_code == 503 and ready.json() == {"ready": False}
    assert (
        scored.status_code == 503 and scored.json()["code"] == "UNAVAILABLE" and "warming up" in scored.text
    )
    assert ready_after.status_code == 200 and ok.status_code == 200 and ok.json()["id"] == "later"


def test_post_score_is_answered_by_its_handler_without_the_router(test_model):
    """_RequestContext calls the /score handler itself (the route stays for the OpenAPI document):
    with the route taken out of the router, POST /score still answers, with the same bytes and
    errors; other methods still get the router's 405, and other paths its routes."""
    import httpx

    from service.config import load_service_config
    from service.core import ScoringCore
    from service.http_app import create_app

    async def main():
        cfg = load_service_config(overrides={"model": str(test_model)}, environ={})
        rt = ModelRuntime(
            test_model, providers=("CPUExecutionProvider",), batch_buckets=(1,), max_batch_segments=1
        )
        core = ScoringCore(cfg, rt, Metrics())
        core.ready = True
        core.batcher.start()
        answers = []
        for routed in (True, False):
            app = create_app(core)
            if not routed:
                app.router.routes = [r for r in app.router.routes if getattr(r, "path", "") != "/score"]
            async with httpx.AsyncClient(transport=httpx.ASGITransport(app=app), base_url="http://t") as c:
                answers.append([
                    await c.post("/score", json=make_segment("one")),
                    await c.post("/score", content=b"{", headers={"content-type": "application/json"}),
                    await c.post("/score", content=b"{}", headers={"content-type": "text/plain"}),
                    await c.get("/score"),
                    await c.get("/v2/health/live"),
                ])
        core.batcher.close()
        await core.batcher.drained(5)
        return answers

    routed, direct = _run(main())
    assert [r.status_code for r in direct] == [200, 422, 415, 404, 200]  # GET: no route left
    assert [r.status_code for r in routed] == [200, 422, 415, 405, 200]
    for a, b in zip(routed[:3], direct[:3], strict=True):
        drop = {"request_id", "queue_ms", "compute_ms"}  # timings of each call
        ja, jb = a.json(), b.json()
        if isinstance(ja, dict):
            ja, jb = ({k: v for k, v in j.items() if k not in drop} for j in (ja, jb))
        assert ja == jb and a.headers["content-type"] == b.headers["content-type"]
        assert "x-request-id" in b.headers


def test_the_error_table_gives_every_answered_error_one_http_status_and_one_grpc_code():
    import grpc

    from service import errors
    from service.core import InputError

    table = [c for c in vars(errors).values() if isinstance(c, type) and issubclass(c, errors.ServiceError)]
    table.append(InputError)
    for cls in table:
        assert 400 <= cls.http_status <= 599, cls
        if cls not in (errors.PayloadTooLarge, errors.WrongContentType):  # HTTP-only conditions
            assert cls.code in grpc.StatusCode.__members__, cls
    assert (InputError.http_status, InputError.code) == (422, "INVALID_ARGUMENT")
    assert (errors.QueueFull.http_status, errors.QueueFull.code) == (503, "RESOURCE_EXHAUSTED")
    assert errors.QueueFull("full", 2.5).retry_after_s == 2.5 and errors.Draining("x").retry_after_s is None


def test_request_log_lines_are_written_in_bursts_in_order():
    """BatchedLineHandler: request lines wait for the next burst (one write), any other line is
    written at once after the request lines before it; close() writes what is left."""
    import io
    import json
    import logging

    from service.logs import ACCESS_LOGGER, BatchedLineHandler, JsonFields, JsonLineFormatter

    class CountingStream(io.StringIO):
        writes = 0

        def write(self, text):
            CountingStream.writes += 1
            return super().write(text)

    stream = CountingStream()
    handler = BatchedLineHandler(stream, flush_s=0.05)
    handler.setFormatter(JsonLineFormatter())
    access, events = logging.getLogger(ACCESS_LOGGER), logging.getLogger("riskscreen.service.t")
    saved = [(lg, lg.handlers[:], lg.level, lg.propagate) for lg in (access, events)]
    for lg in (access, events):
        lg.handlers[:] = [handler]
        lg.setLevel(logging.INFO)
        lg.propagate = False
    try:
        for i in range(5):
            access.info(JsonFields({"event": "request", "i": i}))
        assert stream.getvalue() == ""  # held for the burst
        events.info(JsonFields({"event": "draining"}))  # a lifecycle line: written now, after them
        lines = [json.loads(x) for x in stream.getvalue().splitlines()]
        assert [x.get("i", x["event"]) for x in lines] == [0, 1, 2, 3, 4, "draining"]
        assert CountingStream.writes == 1
        access.info(JsonFields({"event": "request", "i": 5}))
        end = time.monotonic() + 5
        while '"i":5' not in stream.getvalue():  # the flushing thread writes it within flush_s
            assert time.monotonic() < end, "a held request line was never written"
            time.sleep(0.01)
        access.info(JsonFields({"event": "request", "i": 6}))
        handler.close()
        assert '"i":6' in stream.getvalue()
        handler.flusher.join(5)
        assert not handler.flusher.is_alive()  # close() ended the flushing thread
    finally:
        for lg, handlers, level, propagate in saved:
            lg.handlers[:], lg.propagate = handlers, propagate
            lg.setLevel(level)


def test_request_log_lines_without_bursts_are_written_each_at_once():
    import io
    import json
    import logging

    from service.logs import ACCESS_LOGGER, BatchedLineHandler, JsonFields, JsonLineFormatter

    stream = io.StringIO()
    handler = BatchedLineHandler(stream, flush_s=0.0)
    handler.setFormatter(JsonLineFormatter())
    fields = JsonFields({"event": "request"})
    record = logging.LogRecord(ACCESS_LOGGER, logging.INFO, __file__, 1, fields, None, None)
    handler.handle(record)
    assert json.loads(stream.getvalue())["event"] == "request"


def test_hand_written_result_bytes_equal_the_protobuf_serialisation(test_model):
    """service.wire writes Result messages without protobuf objects: the bytes must equal
    SerializeToString() of scored_to_result's message, on scored segments and on results with the
    edge cases of proto3's default rule (+0.0 and "" and False left out, -0.0 and NaN written)."""
    import copy

    from service import grpc_stubs, wire
    from service.convert import scored_to_result
    from service.core import ScoredSegment

    pb2, _ = grpc_stubs.load()
    rt = ModelRuntime(test_model, providers=("CPUExecutionProvider",))
    _, segs = _segments(6)
    results = rt.score(segs, top_k=3)
    edge = copy.deepcopy(results[1])
    edge.update(id="ünïcode-id", driver="", counterpart="", peak_t_s=math.nan, score=0.0, calibrated=False,
                risk_peak=-0.0)
    edge["agents"][0].update(valid=False, conflict_probability=0.0, id="")
    edge["agents"][0]["probabilities"] = np.zeros_like(edge["agents"][0]["probabilities"])
    cases = [ScoredSegment(r, 1.5, 7.25) for r in results] + [ScoredSegment(edge, 0.0, -0.0)]
    assert wire._agents_fast(results[1]["agents"]) is not None  # the numpy layout, and
    assert wire._agents_fast(edge["agents"]) is None  # the general path (a +0.0 probability): both met
    for scored in cases:
        want = scored_to_result(pb2, scored, "v-test").SerializeToString()
        assert wire.result_bytes(scored, "v-test") == want
    many = [wire.result_bytes(s, "") for s in cases]
    assert wire.response_bytes(many) == pb2.ScoreResponse(
        results=[scored_to_result(pb2, s, "") for s in cases]).SerializeToString()
    assert wire.serialize(b"raw") == b"raw"
    assert wire.serialize(pb2.Result(id="x")) == pb2.Result(id="x").SerializeToString()


def test_varints_looked_up_or_built_equal_protobufs_encoding():
    """service.wire looks small varints up in a table and builds the rest: both must be protobuf's
    encoding, at the table's edge and at every byte-count boundary."""
    from google.protobuf.internal.encoder import _VarintBytes

    from service import wire

    edges = [0, 1, 127, 128, 255, 300, (1 << 14) - 1, 1 << 14, (1 << 14) + 1, (1 << 21) - 1, 1 << 21,
             (1 << 28) + 5, (1 << 35) + 7]
    for n in edges + list(range(0, 1 << 14, 97)):
        assert wire._varint(n) == _VarintBytes(n), n
    assert wire._key(15, 2) == _VarintBytes(15 << 3 | 2) and wire._key(16, 1) == _VarintBytes(16 << 3 | 1)


def test_default_onnxruntime_threads_leave_a_core_to_the_event_loop():
    from service.config import default_intra_op_threads

    assert default_intra_op_threads(1, cores=2) == 1
    assert default_intra_op_threads(1, cores=16) == 15
    assert default_intra_op_threads(1, cores=1) == 1
    assert default_intra_op_threads(2, cores=2) == 1
    assert default_intra_op_threads(4, cores=16) == 4
    assert default_intra_op_threads(3, cores=2) == 1


def test_usable_cores_are_the_affinity_mask():
    import os

    from service.config import usable_cores

    assert usable_cores() == len(os.sched_getaffinity(0))


def test_decode_overlap_is_on_by_default_only_where_a_worker_has_a_second_core():
    from service.config import decode_overlap_on

    assert decode_overlap_on("auto", 1, cores=2) and decode_overlap_on("auto", 4, cores=16)
    assert not decode_overlap_on("auto", 2, cores=2)  # one core each: nothing to overlap on
    assert not decode_overlap_on("auto", 1, cores=1) and not decode_overlap_on("auto", 3, cores=4)
    assert decode_overlap_on("on", 2, cores=2) and not decode_overlap_on("off", 1, cores=16)


def test_workers_get_their_share_of_the_cores_resolved_by_the_supervisor(monkeypatch):
    import service.config
    from service.config import ServiceConfig
    from service.workers import worker_config

    # (cores, workers) -> (onnxruntime threads, decode overlap) of each worker
    expected = {
        (2, 1): (1, "on"), (2, 2): (1, "off"), (16, 4): (4, "on"), (16, 16): (1, "off"), (4, 3): (1, "off")
    }
    for (cores, workers), want in expected.items():
        monkeypatch.setattr(service.config, "usable_cores", lambda cores=cores: cores)
        cfg = worker_config(ServiceConfig(workers=workers), 8100, 50100)
        assert (cfg.workers, cfg.http_port, cfg.grpc_port) == (1, 8100, 50100)
        assert (cfg.intra_op_threads, cfg.decode_overlap) == want, (cores, workers)
    pinned = worker_config(ServiceConfig(workers=2, decode_overlap="on", intra_op_threads=3), 1, 2)
    assert (pinned.decode_overlap, pinned.intra_op_threads) == ("on", 3)
