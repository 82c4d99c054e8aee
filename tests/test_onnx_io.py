"""model.onnx_io: the one way an exported model is opened. The service runtime, the screener and
model.export read a real exported tiny model identically; the unknown-key policy (ignore, warn,
name the keys); a missing or malformed riskscreen.feature_config is an error naming the key."""

from __future__ import annotations

import dataclasses
import json
import logging
from pathlib import Path

import numpy as np
import pytest

from model.features import FeatureConfig, Polyline, Segment, feature_config_dict
from model.onnx_io import (
    OnnxModelError,
    create_session,
    feature_config_from_metadata,
    open_model,
    read_metadata,
    session_metadata,
)


@pytest.fixture(scope="module")
def tiny(tmp_path_factory) -> Path:
    from model.export import export_tiny_for_tests, update_metadata
    from model.fusion import UNFITTED

    path = export_tiny_for_tests(tmp_path_factory.mktemp("onnx_io") / "tiny.onnx", seed=0)
    fitted = dataclasses.replace(UNFITTED, weights=(2.0,), bias=-1.0, fitted_on="test")
    return update_metadata(path, {"combiner": fitted.to_json()}, {})


def _segment(seg_id: str = "s0") -> Segment:
    h, n = 10, 2
    t = (np.arange(h) - (h - 1)) * 0.1
    x = np.stack([10.0 * t, 5.0 + 8.0 * t])
    y = np.stack([np.zeros(h), np.full(h, 3.0)])
    return Segment(
        id=seg_id, dt=0.1, agent_ids=["a", "b"], agent_types=["car", "truck"],
        length=np.array([4.5, 8.0]), width=np.array([1.8, 2.5]), x=x, y=y,
        vx=np.stack([np.full(h, 10.0), np.full(h, 8.0)]), vy=np.zeros((n, h)),
        heading=np.zeros((n, h)), valid=np.ones((n, h), bool),
        polylines=[Polyline("centerline", np.array([[-20.0, 0.0], [20.0, 0.0]]))],
    )


def test_service_screener_and_export_read_the_model_alike(tiny):
    from model.export import onnx_session
    from model.export import read_metadata as export_read_metadata
    from service.runtime import ModelRuntime, dummy_features
    from training.screen import OnnxScreener, ScreenConfig

    runtime = ModelRuntime(tiny, providers=("CPUExecutionProvider",), max_batch_segments=1,
                           batch_buckets=(1,), agent_buckets=(2,), polyline_buckets=(1,))
    screener = OnnxScreener(tiny, ScreenConfig())
    meta = export_read_metadata(tiny)
    assert "feature_config" in meta and "combiner" in meta
    assert runtime.metadata == screener.metadata == meta == read_metadata(tiny)
    assert runtime.feature_config == screener.feature_cfg == feature_config_from_metadata(meta)
    assert runtime.combiner == screener.combiner and runtime.combiner.fitted_on == "test"

    feats = dummy_features(runtime.feature_config, 1, 2, 1)
    names = [o.name for o in runtime.session.get_outputs()]
    ref = runtime.session.run(names, feats)
    for session in (screener.session, onnx_session(tiny)):
        for a, b in zip(ref, session.run(names, feats), strict=True):
            np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)

    served = runtime.score([_segment()], top_k=1)[0]
    screened = screener.results([_segment()], top_k=1)[0]
    assert served["score"] == pytest.approx(screened["score"], rel=1e-5)


def test_unknown_feature_config_keys_are_ignored_with_a_warning(caplog):
    data = {**feature_config_dict(FeatureConfig(history=7)), "from_the_future": 1, "also_new": "x"}
    with caplog.at_level(logging.WARNING, logger="riskscreen.onnx"):
        cfg = feature_config_from_metadata({"feature_config": json.dumps(data)})
    assert cfg == FeatureConfig(history=7)
    warned = [r.getMessage() for r in caplog.records if "unknown_feature_config_keys" in r.getMessage()]
    assert len(warned) == 1 and "also_new" in warned[0] and "from_the_future" in warned[0]
    # keys the file lacks take the defaults
    partial = {"feature_config": json.dumps({"future": 12})}
    assert feature_config_from_metadata(partial) == FeatureConfig(future=12)


def test_unknown_keys_in_a_real_file_are_ignored_by_every_reader(tiny, tmp_path, caplog):
    import shutil

    from model.export import update_metadata
    from service.runtime import ModelRuntime
    from training.screen import OnnxScreener, ScreenConfig

    path = Path(shutil.copyfile(tiny, tmp_path / "newer.onnx"))
    data = {**json.loads(read_metadata(path)["feature_config"]), "from_the_future": 3}
    update_metadata(path, {"feature_config": json.dumps(data)}, {})
    with caplog.at_level(logging.WARNING, logger="riskscreen.onnx"):
        runtime = ModelRuntime(path, providers=("CPUExecutionProvider",))
        screener = OnnxScreener(path, ScreenConfig())
    assert runtime.feature_config == screener.feature_cfg == FeatureConfig()
    assert sum("from_the_future" in r.getMessage() for r in caplog.records) == 2


@pytest.mark.parametrize("meta, match", [
    ({}, r"riskscreen\.feature_config is missing"),
    ({"feature_config": "{not json"}, r"riskscreen\.feature_config is not JSON"),
    ({"feature_config": "[1, 2]"}, r"riskscreen\.feature_config is not a JSON object"),
])
def test_bad_feature_config_metadata_names_the_key(meta, match):
    with pytest.raises(OnnxModelError, match=match):
        feature_config_from_metadata(meta)


def test_a_file_without_metadata_is_refused_by_every_reader_naming_file_and_key(tiny, tmp_path):
    import onnx

    from service.runtime import ModelLoadError, ModelRuntime
    from training.screen import OnnxScreener, ScreenConfig

    proto = onnx.load(str(tiny))
    del proto.metadata_props[:]
    path = tmp_path / "bare.onnx"
    onnx.save(proto, str(path))
    assert session_metadata(create_session(path)) == {}
    key = r"riskscreen\.feature_config is missing"
    with pytest.raises(OnnxModelError, match=rf"bare\.onnx: metadata key {key}"):
        open_model(path)
    with pytest.raises(ModelLoadError, match=key):
        ModelRuntime(path, providers=("CPUExecutionProvider",))
    with pytest.raises(ValueError, match=key):
        OnnxScreener(path, ScreenConfig())


def test_malformed_combiner_names_the_key(tiny, tmp_path):
    import shutil

    from model.export import update_metadata

    path = Path(shutil.copyfile(tiny, tmp_path / "badcomb.onnx"))
    update_metadata(path, {"combiner": "{\"features\": 1}"}, {})
    with pytest.raises(OnnxModelError, match=r"riskscreen\.combiner"):
        open_model(path)


def test_create_session_errors_and_options(tiny, tmp_path):
    with pytest.raises(OnnxModelError, match="does not exist"):
        create_session(tmp_path / "missing.onnx")
    junk = tmp_path / "junk.onnx"
    junk.write_bytes(b"not a model")
    with pytest.raises(OnnxModelError, match="onnxruntime cannot load"):
        create_session(junk)
    with pytest.raises(ValueError, match="optimization"):
        create_session(tiny, optimization="max")
    spin = "session.intra_op.allow_spinning"
    s = create_session(tiny, threads=1, inter_op_threads=1, providers=("NoSuchProvider",),
                       optimization="basic", session_config={spin: "0"})
    assert s.get_providers() == ["CPUExecutionProvider"]
    opts = s.get_session_options()
    assert opts.intra_op_num_threads == 1 and opts.get_session_config_entry(spin) == "0"
    assert str(opts.graph_optimization_level).endswith("ORT_ENABLE_BASIC")
