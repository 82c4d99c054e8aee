"""The onnxruntime session: provider choice, model metadata, shape buckets, warm-up, batch scoring.

Batches are padded to a few fixed sizes (batch, agents, polylines) so onnxruntime sees a small
set of shapes, all of which are run once at start (`warm_up`) before the server reports ready.
Everything here is synchronous and runs on the batcher's model thread, `decode` also on its
finisher thread (`score_in_stages`, --decode-overlap).
"""

from __future__ import annotations

import dataclasses
import functools
import json
import logging
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from model.checksum import sha256_file
from model.features import (
    AGENT_ATTR_DIM,
    AGENT_HIST_CHANNELS,
    FEATURE_NAMES,
    OUTPUT_NAMES,
    POLYLINE_TYPES,
    REQUIRED_OUTPUT_NAMES,
    FeatureBatch,
    FeatureConfig,
    Segment,
    build_features,
    decode_outputs,
)
from model.future_kernels import warm_up as compile_future_kernels
from model.onnx_io import OnnxModelError, open_model
from model.polyline_kernels import warm_up as compile_map_kernels
from risk_labels.pair_kernels import warm_up as compile_pair_kernels
from service.config import ServiceConfig

log = logging.getLogger("riskscreen.service")

_DEFAULTS = ServiceConfig()


class ModelLoadError(RuntimeError):
    """The model file is missing, unreadable, or lacks what the service needs (message says which)."""


def bucket_sizes(requested: Sequence[int], maximum: int) -> tuple[int, ...]:
    """Sorted sizes <= maximum, with maximum itself always present (so every input fits one)."""
    return tuple(sorted({int(b) for b in requested if 0 < int(b) < maximum} | {int(maximum)}))


def pick_bucket(value: int, buckets: Sequence[int]) -> int:
    """The smallest bucket >= value (buckets sorted; the last one is the maximum)."""
    for b in buckets:
        if b >= value:
            return b
    raise ValueError(f"{value} exceeds the largest bucket {buckets[-1]}")


@dataclasses.dataclass(frozen=True)
class Buckets:
    batch: tuple[int, ...]
    agents: tuple[int, ...]
    polylines: tuple[int, ...]

    def all_shapes(self) -> list[tuple[int, int, int]]:
        return [(b, n, m) for b in self.batch for n in self.agents for m in self.polylines]


def _pad_axis(a: np.ndarray, axis: int, size: int) -> np.ndarray:
    """`a` zero-padded at the end of `axis` to `size` (as np.pad, without its per-call overhead)."""
    if a.shape[axis] == size:
        return a
    shape = list(a.shape)
    shape[axis] = size
    out = np.zeros(shape, dtype=a.dtype)
    out[tuple(slice(0, k) for k in a.shape)] = a
    return out


def pad_batch(batch: FeatureBatch, b: int, n: int, m: int) -> dict[str, np.ndarray]:
    """Pad a feature batch to (b, n, m): extra agents/polylines are zero, all-masked rows (as
    build_features pads); extra batch rows repeat row 0 so they stay numerically ordinary."""
    out = {}
    for name in FEATURE_NAMES:
        a = batch[name]
        a = _pad_axis(a, 1, n if name.startswith("agent") else m)
        if a.shape[0] < b:
            a = np.concatenate([a, np.repeat(a[:1], b - a.shape[0], axis=0)], axis=0)
        out[name] = a
    return out


def dummy_features(cfg: FeatureConfig, b: int, n: int, m: int) -> dict[str, np.ndarray]:
    """Plausible inputs of shape (b, n, m) for warm-up: one moving car per row, one straight polyline."""
    h, p = cfg.history, cfg.polyline_points
    hist = np.zeros((b, n, h, AGENT_HIST_CHANNELS), np.float32)
    t = (np.arange(h) - (h - 1)) * cfg.dt
    hist[..., 0] = 10.0 * t
    hist[..., 2] = 10.0
    hist[..., 4] = 1.0
    agent_attr = np.zeros((b, n, AGENT_ATTR_DIM), np.float32)
    agent_attr[..., 0], agent_attr[..., 1], agent_attr[..., 2] = 4.5, 1.8, 1.0
    map_points = np.zeros((b, m, p, 2), np.float32)
    map_points[..., 0] = np.linspace(-10.0, 10.0, p, dtype=np.float32)
    map_attr = np.zeros((b, m, len(POLYLINE_TYPES)), np.float32)
    map_attr[..., 0] = 1.0
    pose = np.zeros((b, n, 3), np.float32)
    pose[..., 0] = np.arange(n, dtype=np.float32) * 6.0
    return {
        "agent_hist": hist,
        "agent_hist_mask": np.ones((b, n, h), bool),
        "agent_pose": pose,
        "agent_attr": agent_attr,
        "agent_mask": np.ones((b, n), bool),
        "map_points": map_points,
        "map_pose": np.zeros((b, m, 3), np.float32),
        "map_attr": map_attr,
        "map_mask": np.ones((b, m), bool),
    }


@dataclasses.dataclass(frozen=True)
class TensorSpec:
    """A model input or output as onnxruntime describes it (kept after the session is released)."""

    name: str
    type: str  # onnxruntime's form, e.g. "tensor(float)"
    shape: list[Any]  # ints, or names / None for variable sizes


class ModelRuntime:
    """One onnxruntime session over one model file, plus what the service needs to know about it."""

    def __init__(
        self,
        path: str | Path,
        *,
        providers: Sequence[str] = _DEFAULTS.providers,
        intra_op_threads: int = 0,
        intra_op_spinning: bool = False,
        io_binding: str = _DEFAULTS.io_binding,
        max_batch_segments: int = _DEFAULTS.max_batch_segments,
        batch_buckets: Sequence[int] = _DEFAULTS.batch_buckets,
        agent_buckets: Sequence[int] = _DEFAULTS.agent_buckets,
        polyline_buckets: Sequence[int] = _DEFAULTS.polyline_buckets,
        max_agents: int = 0,
    ) -> None:
        self.path = Path(path)
        try:
            # spinning intra-op threads take the CPU the event loop and decoding need on small machines
            spin = {"session.intra_op.allow_spinning": "1" if intra_op_spinning else "0"}
            model = open_model(self.path, threads=intra_op_threads, providers=providers, session_config=spin)
        except OnnxModelError as exc:
            raise ModelLoadError(str(exc)) from None
        self.session = model.session
        self.provider = self.session.get_providers()[0]
        # IO binding lets a GPU provider copy the inputs and outputs once per call without
        # onnxruntime's per-run feed/fetch bookkeeping; on the CPU provider it is the same work
        on_gpu = self.provider != "CPUExecutionProvider"
        self.io_binding = io_binding == "on" or (io_binding == "auto" and on_gpu)
        inputs = {i.name for i in self.session.get_inputs()}
        outputs = [o.name for o in self.session.get_outputs()]
        if inputs != set(FEATURE_NAMES) or set(REQUIRED_OUTPUT_NAMES) - set(outputs):
            raise ModelLoadError(
                f"{self.path}: inputs {sorted(inputs)} / outputs {outputs} are not the riskscreen network's "
                f"({list(FEATURE_NAMES)} -> {list(OUTPUT_NAMES)})"
            )
        self.output_names = [n for n in OUTPUT_NAMES if n in outputs]
        self.tensors = {
            kind: [TensorSpec(t.name, t.type, list(t.shape)) for t in args]
            for kind, args in (("inputs", self.session.get_inputs()), ("outputs", self.session.get_outputs()))
        }
        self.metadata = model.metadata
        self.feature_config = model.feature_config
        self.version = model.version
        self.combiner = model.combiner
        self.name = self.path.stem
        self.sha256 = sha256_file(self.path)
        cfg = self.feature_config
        self.max_agents = min(max_agents, cfg.max_agents) if max_agents > 0 else cfg.max_agents
        self.buckets = Buckets(
            batch=bucket_sizes(batch_buckets, max_batch_segments),
            agents=bucket_sizes(agent_buckets, self.max_agents),
            polylines=bucket_sizes(polyline_buckets, cfg.max_polylines),
        )
        self.num_modes: int | None = None

    def describe(self) -> dict[str, Any]:
        """Identity of the served model (for /v1/model and the start-up log)."""
        return {
            "name": self.name,
            "version": self.version,
            "sha256": self.sha256,
            "path": str(self.path),
            "provider": self.provider,
            "io_binding": self.io_binding,
            "preset": self.metadata.get("preset", ""),
            "modes": self.num_modes,
            "future_steps": self.feature_config.future,
            "buckets": dataclasses.asdict(self.buckets),
        }

    def release_session(self) -> None:
        """Drop the onnxruntime session (a caller whose model runs elsewhere: this one only checked
        the file and read its metadata)."""
        self.session = None

    def run(self, features: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        if self.session is None:
            raise RuntimeError("this ModelRuntime released its session (its model runs elsewhere)")
        if not self.io_binding:
            values = self.session.run(self.output_names, {n: features[n] for n in FEATURE_NAMES})
            return dict(zip(self.output_names, values, strict=True))
        binding = self.session.io_binding()
        for name in FEATURE_NAMES:  # host arrays; the provider copies them to its device
            binding.bind_cpu_input(name, np.ascontiguousarray(features[name]))
        for name in self.output_names:  # the decoder reads the outputs on the host
            binding.bind_output(name, "cpu")
        self.session.run_with_iobinding(binding)
        return dict(zip(self.output_names, binding.copy_outputs_to_cpu(), strict=True))

    def warm_up(self, batch_sizes: Sequence[int] | None = None) -> int:
        """Run every bucket shape once (so none is planned on a live request), or those of
        `batch_sizes` only, and compile the feature builder's map loops and the decoder's track and
        pair loops; returns how many shapes."""
        shapes = [s for s in self.buckets.all_shapes() if batch_sizes is None or s[0] in batch_sizes]
        t0 = time.perf_counter()
        compile_loops()
        for b, n, m in shapes:
            out = self.run(dummy_features(self.feature_config, b, n, m))
            self.num_modes = int(out["mode_logits"].shape[1])
        log.info(
            json.dumps(
                {"event": "warm_up", "shapes": len(shapes), "seconds": round(time.perf_counter() - t0, 3)}
            )
        )
        return len(shapes)

    def score(self, segments: Sequence[Segment], top_k: int) -> list[dict[str, Any]]:
        """Segments (already validated) -> decode_outputs results, padded to the bucket shapes."""
        return self.decode(*self.forward(segments), top_k)

    def score_in_stages(self, segments: Sequence[Segment], top_k: int) -> Callable[[], list[dict[str, Any]]]:
        """`score` in two stages for the batcher (--decode-overlap): features and onnxruntime now,
        and back the decoding, which the batcher runs on its finisher thread while the next batch
        computes (or here, at once, when nothing waits). Same results as `score`."""
        frames, outputs = self.forward(segments)
        return functools.partial(self.decode, frames, outputs, top_k)

    def forward(self, segments: Sequence[Segment]) -> tuple[list[Any], dict[str, np.ndarray]]:
        """Features and onnxruntime: the batch's SceneFrames and its outputs (rows of the real
        segments only), what `decode` takes."""
        batch, frames = build_features(segments, self.feature_config)
        b = pick_bucket(len(segments), self.buckets.batch)
        n = pick_bucket(batch["agent_mask"].shape[1], self.buckets.agents)
        m = pick_bucket(batch["map_mask"].shape[1], self.buckets.polylines)
        out = self.run(pad_batch(batch, b, n, m))
        for f in frames:
            f.padded_agents, f.padded_polylines = n, m
        self.num_modes = int(out["mode_logits"].shape[1])
        k = len(segments)
        return frames, {name: value[:k] for name, value in out.items()}

    def decode(self, frames: list[Any], outputs: dict[str, np.ndarray], top_k: int) -> list[dict[str, Any]]:
        """`forward`'s frames and outputs -> one result per segment (NonFiniteOutput for a segment
        the network answered with NaN / inf)."""
        cfg = self.feature_config
        results = decode_outputs(frames, outputs, top_k=top_k, cfg=cfg, combiner=self.combiner)
        return [
            r if _all_finite(r) else NonFiniteOutput(f"the model produced non-finite outputs for {r['id']!r}")
            for r in results
        ]


def compile_loops() -> None:
    """Compile the feature builder's map loops and the decoder's track and pair loops (a worker
    with a model process decodes, its child builds features: each compiles them once)."""
    compile_map_kernels()
    compile_future_kernels()
    compile_pair_kernels()


class NonFiniteOutput(ValueError):
    """The network returned NaN/inf for a segment: answered as an internal error, never as JSON NaN."""


def _all_finite(result: dict[str, Any]) -> bool:
    """Score, and every agent's risk, trajectories and probabilities finite: one check over all of
    them flattened together (a check per array was a tenth of the decoding at batch 4)."""
    if not np.isfinite(result["score"]):
        return False
    agents = result["agents"]
    if not agents:
        return True
    parts = [a[name] for a in agents for name in ("risk", "trajectories", "probabilities")]
    return bool(np.isfinite(np.concatenate(parts, axis=None)).all())
