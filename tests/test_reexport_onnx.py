"""tools/reexport_onnx.py: the state_dict read back from an export is the exported one (current
graph: bit for bit; legacy graph: the one folded product to float rounding), and a re-export keeps
the source's metadata and outputs."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest
import torch

from model.export import export_tiny_for_tests, onnx_program, onnx_session, run_onnx
from model.features import FeatureConfig
from model.network import RiskPredictor, preset_for_features
from model.synthetic import synthetic_features

torch.set_num_threads(1)
ROOT = Path(__file__).resolve().parents[1]


def _tool():
    spec = importlib.util.spec_from_file_location("reexport_onnx", ROOT / "tools" / "reexport_onnx.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_state_dict_read_back_from_a_current_export_is_exact(tmp_path: Path) -> None:
    """Exports keep every parameter verbatim (only moved), so all come back bit for bit but the
    cross-attention's key bias, which the graph never reads (softmax ignores it)."""
    path = export_tiny_for_tests(tmp_path / "tiny.onnx", seed=0)  # cached; so is the probe
    model, report = _tool().recover(path)
    torch.manual_seed(0)
    ref = RiskPredictor(preset_for_features("tiny", FeatureConfig())).state_dict()
    got = model.state_dict()
    assert report["graph"] == "current" and report["solved"] == {}
    assert report["unused"] == ["cross_attn.k.bias"] and torch.equal(got["cross_attn.k.bias"],
                                                                       torch.zeros_like(ref["cross_attn.k.bias"]))
    assert got.keys() == ref.keys()
    assert [k for k in ref if k not in report["unused"] and not torch.equal(got[k], ref[k])] == []


@pytest.mark.slow
def test_legacy_export_recovered_and_reexported(tmp_path: Path) -> None:
    """A file made by the decoder before the fold (the bundled model's graph): recovered, re-exported
    with the current graph and the source's metadata, same outputs."""
    import onnx

    tool = _tool()
    torch.manual_seed(5)
    legacy = tool.LegacyRiskPredictor(preset_for_features("tiny", FeatureConfig())).eval()
    with torch.no_grad():
        for p in legacy.parameters():
            p.normal_(0.0, 0.3)
    src = tmp_path / "legacy.onnx"
    proto = onnx_program(legacy, 20, fold_parameters=True).model_proto
    for key, value in [("riskscreen.preset", "tiny"), ("riskscreen.model_config", _cfg_json(legacy)),
                       ("riskscreen.feature_config", '{"history": 10, "polyline_points": 20}'),
                       ("riskscreen.version", "0.0.1"), ("riskscreen.training_data", "x"),
                       ("riskscreen.metrics", "{}"), ("other.key", "kept too")]:
        entry = proto.metadata_props.add()
        entry.key, entry.value = key, value
    onnx.save(proto, str(src))

    model, report = tool.recover(src)
    assert report["graph"] == "legacy" and report["unused"] == []
    assert list(report["solved"]) == ["future_embed_risk"]  # only as future_embed_risk @ W^T in the file
    want, got = legacy.state_dict(), model.state_dict()
    for k in want:
        if k == "future_embed_risk":
            torch.testing.assert_close(got[k], want[k], atol=1e-5, rtol=1e-5)
        else:
            assert torch.equal(got[k], want[k]), k

    out = tool.reexport(model, src, tmp_path / "new.onnx", card=False)
    assert [(p.key, p.value) for p in onnx.load(str(out)).metadata_props] == \
        [(p.key, p.value) for p in proto.metadata_props]
    f = synthetic_features(3, 6, 9, n_valid_agents=[6, 2, 4], n_valid_polylines=[9, 1, 5], seed=8)
    a, b = run_onnx(onnx_session(src), f), run_onnx(onnx_session(out), f)
    m = f["agent_mask"]
    for name in a:
        sel = m.any(1) if name == "mode_logits" else m
        assert np.abs(a[name] - b[name])[sel].max() <= 1e-4, name


def _cfg_json(model) -> str:
    import dataclasses
    import json

    return json.dumps(dataclasses.asdict(model.cfg), sort_keys=True)
