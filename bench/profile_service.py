"""Profile the serving path of one segment without the network: what costs CPU besides onnxruntime.

    python bench/profile_service.py                   # tiny untrained network, 64 real segments
    python bench/profile_service.py --model model/bundled/riskscreen-small.onnx --html out.html

Runs, in this process and one thread, what a server does per request: HTTP (body bytes ->
validation, read as service.json_read reads them -> features -> onnxruntime -> decoding ->
result JSON -> orjson) and gRPC (request bytes -> validation, read as service.wire_read reads
them -> ... -> Result bytes, written as service.wire writes them), batch size 1, under
pyinstrument (`pip install pyinstrument`, in the `dev` extra), and prints the profile plus the
mean CPU milliseconds per segment of each stage (process CPU time, so less disturbed by other
load than wall time; taken in a second, unprofiled pass; onnxruntime's threads wind down after
each model call, so the stage after the model is charged a little of their time), then the
reading and validation paths side by side.
"""

from __future__ import annotations

import argparse
import asyncio
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "tests"))

from bench_service import DEFAULT_RECORDING, pick_tiny  # noqa: E402

MODEL_STAGE = "model: features+onnxruntime+decode"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", help="ONNX model (default: the tiny untrained test network)")
    ap.add_argument("--recording", default=str(DEFAULT_RECORDING))
    ap.add_argument("--segments", type=int, default=64)
    ap.add_argument("--rounds", type=int, default=3, help="passes over the segments per protocol")
    ap.add_argument("--html", help="also write pyinstrument's HTML report here")
    args = ap.parse_args()

    import orjson
    from service_support import real_segments

    from service import wire
    from service.client import pb2
    from service.config import load_service_config
    from service.convert import dict_to_segment
    from service.core import ScoredSegment, ScoringCore
    from service.grpc_server import RiskScorer
    from service.http_app import dump_json
    from service.metrics import Metrics
    from service.runtime import ModelRuntime

    model = Path(args.model) if args.model else pick_tiny()
    cfg = load_service_config(overrides={"model": str(model)}, environ={})
    runtime = ModelRuntime(model, providers=("CPUExecutionProvider",))
    segments = real_segments(Path(args.recording), args.segments)
    bodies = [orjson.dumps(s) for s in segments]
    requests_pb = [pb2.ScoreRequest(segments=[dict_to_segment(pb2, s)]).SerializeToString() for s in segments]

    async def build() -> ScoringCore:
        return ScoringCore(cfg, runtime, Metrics())

    core = asyncio.run(build())
    scorer = RiskScorer(core)
    stages: dict[str, float] = {}

    def timed(name: str, fn, *a):  # CPU time of the process (onnxruntime's threads included)
        t0 = time.process_time()
        out = fn(*a)
        stages[name] = stages.get(name, 0.0) + time.process_time() - t0
        return out

    def http_one(body: bytes) -> bytes:
        prepared = timed("http: read + validate (from the bytes)", lambda: core.prepare_body(body)[1])
        results = timed(MODEL_STAGE, runtime.score, [p[0] for p in prepared], core.top_k)
        out = timed("http: result_json", lambda: [core.result_json(ScoredSegment(r, 0, 0)) for r in results])
        return timed("http: orjson.dumps", dump_json, out[0])

    def grpc_one(raw: bytes) -> bytes:
        prepared = timed("grpc: validate + convert (from the bytes)", scorer._prepare_request_bytes, raw)
        assert prepared is not None  # real segments never need protobuf's message path
        results = timed(MODEL_STAGE, runtime.score, [p[0] for p in prepared], core.top_k)
        parts = timed("grpc: result bytes (service.wire)", lambda: [
            wire.result_bytes(ScoredSegment(r, 0.0, 0.0), runtime.version) for r in results])
        return timed("grpc: response bytes", wire.response_bytes, parts)

    for b, w in zip(bodies[:4], requests_pb[:4], strict=True):  # warm the shapes used
        http_one(b)
        grpc_one(w)
    try:
        from pyinstrument import Profiler
    except ImportError:
        Profiler = None  # noqa: N806
        print("pyinstrument not installed: stage times only")
    if Profiler is not None:
        prof = Profiler(interval=0.0005)
        prof.start()
        for _ in range(args.rounds):
            for b, w in zip(bodies, requests_pb, strict=True):
                http_one(b)
                grpc_one(w)
        prof.stop()
        print(prof.output_text(unicode=False, color=False, show_all=False, timeline=False))
        if args.html:
            Path(args.html).write_text(prof.output_html())
    stages.clear()
    n = 0
    for _ in range(args.rounds):
        for b, w in zip(bodies, requests_pb, strict=True):
            http_one(b)
            grpc_one(w)
            n += 1
    print(f"mean CPU ms per segment over {n} segments per protocol ({model.name}):")
    for name, s in sorted(stages.items()):
        share = 2 if name.startswith("model") else 1  # the model stage ran for both protocols
        print(f"  {name:40s} {1000 * s / (n * share):7.2f}")
    requests = [pb2.ScoreRequest.FromString(w) for w in requests_pb]
    compare_validation(core, bodies, requests)


def compare_validation(core, bodies: list[bytes], requests: list) -> None:
    """Fast validation vs the reference path (pydantic + validate_segment), same segments, same run."""
    import timeit

    import orjson

    from service.convert import segment_to_dict
    from service.http_app import _load_json

    payloads = [orjson.loads(b) for b in bodies]
    messages = [r.segments[0] for r in requests]
    variants = {
        "JSON body, parsed (http_app._load_json + validate.py)": lambda: [
            core.prepare_request(_load_json(b)) for b in bodies
        ],
        "JSON body bytes, read directly (json_read.py)": lambda: [core.prepare_body(b) for b in bodies],
        "JSON, reference (pydantic + validate_segment)": lambda: [
            core.to_segment(core.parse(p)[0]) for p in payloads
        ],
        "JSON, fast (service/validate.py)": lambda: [core.prepare(p) for p in payloads],
        "protobuf, reference (to dict + pydantic + ...)": lambda: [
            core.to_segment(core.parse(segment_to_dict(m))[0]) for m in messages
        ],
        "protobuf, fast (service/validate.py)": lambda: [core.prepare_message(m) for m in messages],
        "protobuf bytes, read directly (wire_read.py)": lambda: [core.prepare_wire(b) for b in raw],
    }
    raw = [m.SerializeToString() for m in messages]
    assert all(core.prepare_wire(b) is not None for b in raw)  # none fell back to the message path
    assert all(core.prepare_body(b) is not None for b in bodies)  # nor to the JSON parser
    print("reading and validation, ms per segment (best of 5 x 3 passes):")
    for name, fn in variants.items():
        best = min(timeit.repeat(fn, number=3, repeat=5)) / (3 * len(payloads))
        print(f"  {name:54s} {1000 * best:7.3f}")


if __name__ == "__main__":
    main()
