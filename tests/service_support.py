"""Helpers for the service tests: a hand-made ONNX model, segments, free ports, server processes.

The hand-made model has the network's exact input/output names and shapes but simple,
padding-independent arithmetic: every agent keeps its last velocity (constant-velocity futures
in its own frame), risk grows with its length and the future step, and the joint mode logits
depend on the sum of the real agents' scene positions. So a mistake in padding, batching,
ordering or decoding shows up as a wrong number. It needs only `onnx` (no torch).
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[1]
NUM_MODES = 6


def build_test_model(
    path: str | Path, *, feature_config: dict[str, Any] | None = None, version: str = "test-1"
) -> Path:
    """Write the hand-made riskscreen-compatible ONNX model to `path` (see module docstring)."""
    import onnx
    from onnx import TensorProto, helper

    from model.features import AGENT_ATTR_DIM, MAP_ATTR_DIM, FeatureConfig, feature_config_dict

    fc = FeatureConfig(**(feature_config or {}))
    H, F, K, P = fc.history, fc.future, NUM_MODES, fc.polyline_points
    A = AGENT_ATTR_DIM
    f32, bl = TensorProto.FLOAT, TensorProto.BOOL
    inputs = [
        helper.make_tensor_value_info("agent_hist", f32, ["B", "N", H, 6]),
        helper.make_tensor_value_info("agent_hist_mask", bl, ["B", "N", H]),
        helper.make_tensor_value_info("agent_pose", f32, ["B", "N", 3]),
        helper.make_tensor_value_info("agent_attr", f32, ["B", "N", A]),
        helper.make_tensor_value_info("agent_mask", bl, ["B", "N"]),
        helper.make_tensor_value_info("map_points", f32, ["B", "M", P, 2]),
        helper.make_tensor_value_info("map_pose", f32, ["B", "M", 3]),
        helper.make_tensor_value_info("map_attr", f32, ["B", "M", MAP_ATTR_DIM]),
        helper.make_tensor_value_info("map_mask", bl, ["B", "M"]),
    ]
    outputs = [
        helper.make_tensor_value_info("traj", f32, ["B", "N", K, F, 2]),
        helper.make_tensor_value_info("risk", f32, ["B", "N", K, F]),
        helper.make_tensor_value_info("mode_logits", f32, ["B", K]),
    ]

    def const(name: str, value: np.ndarray) -> Any:
        arr = np.asarray(value)
        dtype = TensorProto.INT64 if arr.dtype.kind == "i" else f32
        return helper.make_node(
            "Constant",
            [],
            [name],
            value=helper.make_tensor(name + "_t", dtype, arr.shape, arr.ravel().tolist()),
        )

    steps = (np.arange(1, F + 1) * fc.dt)[None, :] * (1.0 + 0.1 * np.arange(K))[:, None]  # [K, F] seconds
    ramp = (np.arange(1, F + 1) / F)[None, :] * (np.arange(1, K + 1) / K)[:, None]  # [K, F]
    nodes = [
        const("c_last", np.array([H - 1], np.int64)),
        const("c_last1", np.array([H], np.int64)),
        const("ax2", np.array([2], np.int64)),
        const("c2", np.array([2], np.int64)),
        const("c4", np.array([4], np.int64)),
        const("ax3", np.array([3], np.int64)),
        const("c0", np.array([0], np.int64)),
        const("c1", np.array([1], np.int64)),
        const("ax1", np.array([1], np.int64)),
        const("ax23", np.array([2, 3], np.int64)),
        const("steps", steps.reshape(1, 1, K, F, 1).astype(np.float32)),
        const("ramp", ramp.reshape(1, 1, K, F).astype(np.float32)),
        const("kvec", (0.01 * (np.arange(K) - 2.5)).reshape(1, K).astype(np.float32)),
        const("kbias", (-0.2 * np.arange(K)).reshape(1, K).astype(np.float32)),
        const("rscale", np.array(0.1, np.float32)),
        # last history step's local velocity (vx, vy) -> [B, N, 2]
        helper.make_node("Slice", ["agent_hist", "c_last", "c_last1", "ax2"], ["h_last"]),  # [B,N,1,6]
        helper.make_node("Slice", ["h_last", "c2", "c4", "ax3"], ["v_last4"]),  # [B,N,1,2]
        helper.make_node("Unsqueeze", ["v_last4", "ax2"], ["v_last5"]),  # [B,N,1,1,2]
        helper.make_node("Mul", ["v_last5", "steps"], ["traj"]),
        # risk = 0.1 * length * ramp
        helper.make_node("Slice", ["agent_attr", "c0", "c1", "ax2"], ["length"]),  # [B,N,1]
        helper.make_node("Unsqueeze", ["length", "ax3"], ["length4"]),  # [B,N,1,1]
        helper.make_node("Mul", ["length4", "ramp"], ["risk_raw"]),
        helper.make_node("Mul", ["risk_raw", "rscale"], ["risk"]),
        # mode logits = kbias + kvec * sum over real agents of scene x
        helper.make_node("Slice", ["agent_pose", "c0", "c1", "ax2"], ["pose_x"]),  # [B,N,1]
        helper.make_node("Cast", ["agent_mask"], ["mask_f"], to=f32),  # [B,N]
        helper.make_node("Unsqueeze", ["mask_f", "ax2"], ["mask_f3"]),
        helper.make_node("Mul", ["pose_x", "mask_f3"], ["pose_x_m"]),
        helper.make_node("ReduceSum", ["pose_x_m", "ax1"], ["sum_x"], keepdims=0),  # [B,1]
        helper.make_node("Mul", ["sum_x", "kvec"], ["lg"]),
        helper.make_node("Add", ["lg", "kbias"], ["mode_logits"]),
    ]
    graph = helper.make_graph(nodes, "riskscreen_test_model", inputs, outputs)
    model = helper.make_model(
        graph, opset_imports=[helper.make_opsetid("", 18)], producer_name="riskscreen-tests"
    )
    model.ir_version = 9
    meta = {
        "preset": "test",
        "feature_config": json.dumps(feature_config_dict(fc), sort_keys=True),
        "model_config": json.dumps({"num_modes": K}),
        "version": version,
    }
    for k, v in meta.items():
        p = model.metadata_props.add()
        p.key, p.value = "riskscreen." + k, v
    onnx.checker.check_model(model)
    path = Path(path)
    onnx.save(model, str(path))
    return path


def direct_results(
    model_path: str | Path, segment_dicts: list[dict[str, Any]], core: Any
) -> list[dict[str, Any]]:
    """The reference answers: model.features + onnxruntime + decode_outputs, one segment at a time,
    unpadded. Segments go through the service core's own parse/to_segment so both see the same input."""
    import onnxruntime as ort

    from model.features import build_features, decode_outputs

    sess = ort.InferenceSession(str(model_path), providers=["CPUExecutionProvider"])
    out = []
    for d in segment_dicts:
        seg, _ = core.to_segment(core.parse(d)[0])
        batch, frames = build_features([seg], core.runtime.feature_config)
        traj, risk, logits = sess.run(["traj", "risk", "mode_logits"], dict(batch))
        out.append(
            decode_outputs(frames, traj, risk, logits, top_k=core.top_k, cfg=core.runtime.feature_config)[0]
        )
    return out


LOOPBACK_KNOBS: dict[str, Any] = dict(
    http_port=0, grpc_port=0, providers=("CPUExecutionProvider",), log_level="warning"
)


def server_handle(model_path: str | Path, **overrides: Any) -> Any:
    """An in-process server (`service.server.ServerHandle`, use it as a context manager) on free
    loopback ports, CPU only; settings from `overrides` alone (environ={}: the host's RISKSCREEN_*
    variables must not change a test)."""
    from service.config import load_service_config
    from service.server import ServerHandle

    knobs = dict(LOOPBACK_KNOBS, model=str(model_path), **overrides)
    return ServerHandle(load_service_config(overrides=knobs, environ={}))


def child_pids(pid: int) -> list[int]:
    """The direct children of `pid` (/proc/<pid>/task/<tid>/children: a child belongs to the
    thread that started it); [] for a process that is gone."""
    try:
        tasks = os.listdir(f"/proc/{pid}/task")
    except OSError:
        return []
    out: list[int] = []
    for tid in tasks:
        try:
            out += [int(c) for c in Path(f"/proc/{pid}/task/{tid}/children").read_text().split()]
        except OSError:  # a thread that ended meanwhile
            continue
    return out


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def make_segment(
    seg_id: str = "s0", n_agents: int = 3, t: int = 10, seed: int = 0, with_map: bool = True, **extra: Any
) -> dict[str, Any]:
    """A plausible JSON segment: agents driving with constant velocity near (1000, 2000)."""
    rng = np.random.default_rng(seed)
    agents = []
    for i in range(n_agents):
        speed, heading = rng.uniform(2, 15), rng.uniform(-np.pi, np.pi)
        x0, y0 = 1000 + rng.uniform(-30, 30), 2000 + rng.uniform(-30, 30)
        ts = (np.arange(t) - (t - 1)) * 0.1
        agents.append(
            {
                "id": f"agent-{i}",
                "type": ["car", "truck", "bicycle"][i % 3],
                "length": float(rng.uniform(3.5, 6.0)),
                "width": float(rng.uniform(1.6, 2.2)),
                "x": (x0 + speed * np.cos(heading) * ts).tolist(),
                "y": (y0 + speed * np.sin(heading) * ts).tolist(),
                "vx": [speed * np.cos(heading)] * t,
                "vy": [speed * np.sin(heading)] * t,
                "heading": [heading] * t,
            }
        )
    seg: dict[str, Any] = {"id": seg_id, "dt": 0.1, "agents": agents}
    if with_map:
        seg["map"] = {
            "polylines": [
                {"type": "centerline", "points": [[960.0, 2000.0], [1040.0, 2000.0]]},
                {"type": "road_border", "points": [[1000.0, 1960.0], [1000.0, 2040.0], [1010.0, 2050.0]]},
            ]
        }
    seg.update(extra)
    return seg


class ServerProcess:
    """`python -m service serve` in a subprocess with JSON logs; ports read from its 'listening' line.

    A reader thread drains the output all the time (a full pipe would block the server)."""

    def __init__(
        self,
        args: list[str],
        env: dict[str, str] | None = None,
        python: str = sys.executable,
        cwd: Path = REPO,
    ) -> None:
        full_env = dict(os.environ)
        full_env.update(env or {})
        full_env.setdefault("PYTHONPATH", str(REPO))
        full_env.setdefault("OMP_NUM_THREADS", "1")
        self.proc = subprocess.Popen(
            [python, "-m", "service", "serve", *args],
            cwd=str(cwd),
            env=full_env,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        self.lines: list[str] = []
        self.events: list[dict[str, Any]] = []
        self._cond = threading.Condition()
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()
        self.http_port = self.grpc_port = 0

    def _read(self) -> None:
        for line in self.proc.stdout:
            with self._cond:
                self.lines.append(line)
                try:
                    rec = json.loads(line)
                    if isinstance(rec, dict):
                        self.events.append(rec)
                except ValueError:
                    pass
                self._cond.notify_all()
        with self._cond:
            self._cond.notify_all()

    def wait_event(self, event: str, timeout_s: float) -> dict[str, Any]:
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while True:
                for rec in self.events:
                    if rec.get("event") == event:
                        return rec
                if not self._reader.is_alive():
                    raise RuntimeError(f"server exited before {event!r}:\n" + "".join(self.lines[-30:]))
                left = deadline - time.monotonic()
                if left <= 0:
                    raise TimeoutError(
                        f"no {event!r} log line within {timeout_s} s:\n" + "".join(self.lines[-30:])
                    )
                self._cond.wait(min(left, 0.5))

    def wait_ready(self, timeout_s: float = 120.0) -> ServerProcess:
        rec = self.wait_event("listening", timeout_s)
        self.http_port, self.grpc_port = rec["http_port"], rec["grpc_port"]
        self.wait_event("ready", timeout_s)
        return self

    @property
    def http_url(self) -> str:
        return f"http://127.0.0.1:{self.http_port}"

    @property
    def grpc_target(self) -> str:
        return f"127.0.0.1:{self.grpc_port}"

    def wait_exit(self, timeout_s: float = 60.0) -> int:
        rc = self.proc.wait(timeout_s)
        self._reader.join(5)
        return rc

    def output(self) -> str:
        with self._cond:
            return "".join(self.lines)

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(10)


def real_segments(recording_path: Path, limit: int, maps_dir: Path | None = None) -> list[dict[str, Any]]:
    """JSON segments cut from a real recording exactly as training windows are (training.windows)."""
    from model.features import FeatureConfig
    from model.maps import find_map, load_map
    from risk_labels.recordings import load_recording
    from service.client import segment_to_json
    from training.windows import windows_from_recording

    rec = load_recording(recording_path)
    map_path = find_map(rec.scenario, recording_path, maps_dir)
    map_data = load_map(map_path) if map_path is not None else None
    labels = {"risk": np.zeros_like(rec.x)}
    windows = windows_from_recording(rec, labels, FeatureConfig(), map_data)
    step = max(1, len(windows) // limit)
    return [segment_to_json(w.segment) for w in windows[::step][:limit]]


class OpenStream:
    """A ScoreStream kept open from a test: `put(segment)` sends a message whenever the test wants,
    `close()` ends the client's side; `collect()` (run it in a thread) reads every result and
    returns (results, final status name: "OK" or the ScoringError's code)."""

    def __init__(self, target: str) -> None:
        import queue

        self.target = target
        self._outbox: queue.Queue = queue.Queue()

    def put(self, segment: Any) -> None:
        self._outbox.put(segment)

    def close(self) -> None:
        self._outbox.put(None)

    def _messages(self):
        while (item := self._outbox.get()) is not None:
            yield item

    def collect(self) -> tuple[list[dict[str, Any]], str]:
        from service.client import GrpcClient, ScoringError

        got: list[dict[str, Any]] = []
        try:
            got.extend(GrpcClient(self.target).stream(self._messages()))
        except ScoringError as exc:
            return got, exc.code
        return got, "OK"


def assert_same_results(got: list, want: list) -> None:
    """Equal bit for bit: every number, array and string of decode_outputs' results."""
    assert len(got) == len(want)

    def same(x, y, where):
        if isinstance(y, dict):
            assert isinstance(x, dict) and x.keys() == y.keys(), where
            for k in y:
                same(x[k], y[k], f"{where}.{k}")
        elif isinstance(y, list | tuple):
            assert len(x) == len(y), where
            for i, (u, v) in enumerate(zip(x, y, strict=True)):
                same(u, v, f"{where}[{i}]")
        elif isinstance(y, np.ndarray):
            assert x.dtype == y.dtype, where
            np.testing.assert_array_equal(x, y, err_msg=where)
        else:
            assert type(x) is type(y) and (x == y or (x != x and y != y)), where

    for i, (g, w) in enumerate(zip(got, want, strict=True)):
        same(g, w, f"result[{i}]")
