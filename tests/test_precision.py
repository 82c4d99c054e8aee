"""Reduced-precision copies (model.precision, `riskscreen precision`): same interface and metadata,
outputs near the float32 model's, clear errors for bad input."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from riskscreen.cli import app

pytest.importorskip("onnx")


@pytest.fixture(scope="module")
def tiny(tmp_path_factory) -> Path:
    from model.export import export_tiny_for_tests

    return Path(export_tiny_for_tests(tmp_path_factory.mktemp("model") / "tiny.onnx"))


@pytest.mark.parametrize("precision", ["fp16", "int8"])
def test_copies_keep_interface_and_metadata_and_stay_close(tiny, tmp_path, precision):
    import onnx

    from model.onnx_io import create_session, read_metadata
    from model.precision import convert
    from service.runtime import dummy_features

    out = convert(tiny, tmp_path / f"m_{precision}.onnx", precision)
    assert read_metadata(out) == read_metadata(tiny)
    ops = {n.op_type for n in onnx.load(str(out)).graph.node}
    if precision == "fp16":  # float32 at the edges, half inside
        assert "Cast" in ops
        inits = onnx.load(str(out)).graph.initializer
        assert any(i.data_type == onnx.TensorProto.FLOAT16 for i in inits)
    else:
        assert ops & {"DynamicQuantizeLinear", "MatMulInteger", "DynamicQuantizeMatMul"}
    ref, low = create_session(tiny, threads=1), create_session(out, threads=1)
    assert [i.name for i in ref.get_inputs()] == [i.name for i in low.get_inputs()]
    assert [o.type for o in ref.get_outputs()] == [o.type for o in low.get_outputs()]
    from model.onnx_io import feature_config_from_metadata

    feeds = dummy_features(feature_config_from_metadata(read_metadata(tiny)), 2, 4, 3)
    rng = np.random.default_rng(0)
    feeds["agent_hist"] = rng.normal(0, 1, feeds["agent_hist"].shape).astype(np.float32)
    feeds["map_points"] = rng.normal(0, 5, feeds["map_points"].shape).astype(np.float32)
    for a, b in zip(ref.run(None, feeds), low.run(None, feeds), strict=True):
        assert a.dtype == b.dtype == np.float32
        assert np.isfinite(b).all()
        if precision == "fp16":
            assert float(np.abs(a - b).max()) <= 0.02 * (float(np.abs(a).max()) + 1e-3)
        # int8: an untrained 16-wide net quantises too coarsely for a useful closeness bound here;
        # its accuracy on the trained model is measured by bench/bench_precision.py


def test_fp32_is_a_copy_and_bad_input_is_refused(tiny, tmp_path):
    from model.precision import convert

    assert convert(tiny, tmp_path / "same.onnx", "fp32").read_bytes() == tiny.read_bytes()
    with pytest.raises(ValueError, match="precision must be one of fp32, fp16, int8"):
        convert(tiny, tmp_path / "x.onnx", "bf16")
    with pytest.raises(FileNotFoundError, match="does not exist"):
        convert(tmp_path / "missing.onnx", tmp_path / "x.onnx", "fp16")
    runner = CliRunner()
    r = runner.invoke(app, ["precision", str(tiny), "--out", str(tmp_path / "h.onnx"), "--precision", "bf16"])
    assert r.exit_code == 2 and "--precision must be one of" in r.output and "Traceback" not in r.output
    r = runner.invoke(app, ["precision", str(tiny), "--out", str(tmp_path / "h.onnx")])
    assert r.exit_code == 0 and "fp16" in r.output and (tmp_path / "h.onnx").is_file()
