"""Reading an exported riskscreen ONNX file: one onnxruntime session helper, the `riskscreen.*`
metadata, and the FeatureConfig / combiner stored in it.

Shared by the service (service/runtime.py), screening (training/screen.py) and export helpers
(model/export.py), so all three read a model the same way. numpy + onnxruntime only: no torch,
no `onnx` package (metadata comes from `session.get_modelmeta().custom_metadata_map`).

Unknown-key policy: `riskscreen.feature_config` keys this version's FeatureConfig does not know
(a model exported by a newer riskscreen) are IGNORED with one logged warning naming them; keys
it lacks take FeatureConfig's defaults. A missing `riskscreen.feature_config`, or one that is not
a JSON object, is an OnnxModelError naming the key.
"""

from __future__ import annotations

import dataclasses
import json
import logging
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from model.features import FeatureConfig
from model.fusion import Combiner, combiner_from_metadata

log = logging.getLogger("riskscreen.onnx")

META_PREFIX = "riskscreen."
FEATURE_CONFIG_KEY = "feature_config"

_OPT_LEVELS = {"disable": "ORT_DISABLE_ALL", "basic": "ORT_ENABLE_BASIC",
               "extended": "ORT_ENABLE_EXTENDED", "all": "ORT_ENABLE_ALL"}


class OnnxModelError(ValueError):
    """The file is missing, onnxruntime cannot load it, or its riskscreen metadata is missing or
    malformed (the message names the file or the metadata key)."""


def choose_providers(preferred: Sequence[str]) -> list[str]:
    """The preferred providers this onnxruntime build has, in order, always ending with the CPU one."""
    import onnxruntime as ort

    available = set(ort.get_available_providers())
    chosen = [p for p in preferred if p in available]
    if "CPUExecutionProvider" not in chosen:
        chosen.append("CPUExecutionProvider")
    return chosen


def create_session(
    path: str | Path,
    *,
    threads: int = 0,
    inter_op_threads: int = 0,
    providers: Sequence[str] = ("CPUExecutionProvider",),
    optimization: str = "all",
    log_severity: int = 3,
    session_config: Mapping[str, str] | None = None,
) -> Any:
    """An onnxruntime InferenceSession over `path`.

    threads / inter_op_threads: intra- / inter-op thread counts (0 = onnxruntime's default);
    providers: preferred execution providers (those not available are skipped, CPU is the fallback);
    optimization: graph optimisation level, one of disable | basic | extended | all;
    session_config: onnxruntime session config entries (e.g. "session.intra_op.allow_spinning": "0").
    """
    import onnxruntime as ort

    path = Path(path)
    if not path.is_file():
        raise OnnxModelError(f"model file {path} does not exist")
    if optimization not in _OPT_LEVELS:
        raise ValueError(f"optimization must be one of {', '.join(_OPT_LEVELS)}, not {optimization!r}")
    opts = ort.SessionOptions()
    if threads > 0:
        opts.intra_op_num_threads = threads
    if inter_op_threads > 0:
        opts.inter_op_num_threads = inter_op_threads
    opts.graph_optimization_level = getattr(ort.GraphOptimizationLevel, _OPT_LEVELS[optimization])
    opts.log_severity_level = log_severity
    for key, value in (session_config or {}).items():
        opts.add_session_config_entry(key, str(value))
    try:
        return ort.InferenceSession(str(path), opts, providers=choose_providers(providers))
    except Exception as exc:  # noqa: BLE001 - onnxruntime raises several unrelated types
        raise OnnxModelError(f"onnxruntime cannot load {path}: {exc}") from None


def session_metadata(session: Any) -> dict[str, str]:
    """The session's `riskscreen.*` custom metadata, prefix stripped (other keys dropped)."""
    meta = session.get_modelmeta().custom_metadata_map
    return {k[len(META_PREFIX):]: v for k, v in meta.items() if k.startswith(META_PREFIX)}


def feature_config_from_metadata(metadata: Mapping[str, str]) -> FeatureConfig:
    """FeatureConfig from prefix-stripped metadata (unknown keys ignored with a warning, see above)."""
    raw = metadata.get(FEATURE_CONFIG_KEY)
    if raw is None:
        raise OnnxModelError(f"metadata key {META_PREFIX}{FEATURE_CONFIG_KEY} is missing "
                             "(not a riskscreen export?)")
    try:
        data = json.loads(raw)
    except json.JSONDecodeError as exc:
        raise OnnxModelError(f"metadata key {META_PREFIX}{FEATURE_CONFIG_KEY} is not JSON: {exc}") from None
    if not isinstance(data, dict):
        raise OnnxModelError(f"metadata key {META_PREFIX}{FEATURE_CONFIG_KEY} is not a JSON object")
    known = {f.name for f in dataclasses.fields(FeatureConfig)}
    unknown = sorted(set(data) - known)
    if unknown:
        log.warning(json.dumps({"event": "unknown_feature_config_keys", "keys": unknown}))
    return FeatureConfig(**{k: v for k, v in data.items() if k in known})


def combiner_from(metadata: Mapping[str, str]) -> Combiner:
    """The model's fused-score combiner (`riskscreen.combiner`; UNFITTED when absent)."""
    try:
        return combiner_from_metadata(metadata)
    except (ValueError, KeyError, TypeError) as exc:
        raise OnnxModelError(f"metadata key {META_PREFIX}combiner is malformed: {exc}") from None


@dataclasses.dataclass
class OnnxModel:
    """One exported model opened for inference, with what its metadata says."""

    path: Path
    session: Any
    metadata: dict[str, str]
    feature_config: FeatureConfig
    combiner: Combiner

    @property
    def version(self) -> str:
        return self.metadata.get("version", "unknown")

    @property
    def training_recordings(self) -> set[str]:
        return set(json.loads(self.metadata.get("training_recordings", "[]")))


def open_model(path: str | Path, **session_kwargs: Any) -> OnnxModel:
    """Session (`create_session` keywords) + metadata + FeatureConfig + combiner of one ONNX file;
    OnnxModelError (naming the file) when any part is missing or malformed."""
    path = Path(path)
    session = create_session(path, **session_kwargs)
    metadata = session_metadata(session)
    try:
        feature_config = feature_config_from_metadata(metadata)
        combiner = combiner_from(metadata)
    except OnnxModelError as exc:
        raise OnnxModelError(f"{path}: {exc}") from None
    return OnnxModel(path, session, metadata, feature_config, combiner)


def read_metadata(path: str | Path) -> dict[str, str]:
    """The `riskscreen.*` metadata of an ONNX file (prefix stripped)."""
    return session_metadata(create_session(path, threads=1, inter_op_threads=1, optimization="disable"))
