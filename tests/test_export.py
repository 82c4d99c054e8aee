"""ONNX export: onnxruntime matches torch on several (batch, agents, polylines) shapes with padding,
metadata and model card, the "w/o attn" variant, export from a checkpoint."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from model.export import (
    export_checkpoint,
    export_onnx,
    export_tiny_for_tests,
    load_checkpoint,
    onnx_session,
    read_metadata,
    run_onnx,
    sha256_file,
)
from model.network import OUTPUT_NAMES, RiskPredictor, preset_config, preset_for_features
from model.synthetic import synthetic_features

torch.set_num_threads(1)

SHAPES = [  # (batch, agents, polylines, valid agents per scene, valid polylines per scene)
    (1, 1, 1, [1], [0]),
    (2, 5, 7, [5, 2], [7, 3]),
    (4, 13, 9, [13, 1, 6, 0], [9, 0, 2, 5]),
]


@pytest.fixture(scope="module")
def tiny(tmp_path_factory) -> Path:
    return export_tiny_for_tests(tmp_path_factory.mktemp("onnx") / "tiny.onnx", seed=0)


def _torch_model_like_tiny(seed: int = 0) -> RiskPredictor:
    from model.features import FeatureConfig

    fcfg = FeatureConfig()
    torch.manual_seed(seed)
    return RiskPredictor(preset_for_features("tiny", fcfg)).eval()


def _check_parity(model: RiskPredictor, session) -> None:
    for i, (b, n, m, va, vm) in enumerate(SHAPES):
        f = synthetic_features(b, n, m, n_valid_agents=va, n_valid_polylines=vm, seed=20 + i)
        got = run_onnx(session, f)
        with torch.no_grad():
            ref = {k: v.numpy() for k, v in model(**{k: torch.from_numpy(v) for k, v in f.items()}).items()}
        assert set(got) == set(ref)
        for name in ref:
            assert got[name].shape == ref[name].shape, name
            assert np.isfinite(got[name]).all(), name
        mask = f["agent_mask"]
        for name in ("traj", "risk", "conflict_logit"):
            if name not in ref:  # a model without a conflict head
                continue
            err = np.abs(got[name] - ref[name])[mask].max() if mask.any() else 0.0
            assert err <= 1e-4, (name, (b, n, m), err)
        scenes = mask.any(1)
        if scenes.any():
            assert np.abs(got["mode_logits"] - ref["mode_logits"])[scenes].max() <= 1e-4


def test_onnx_matches_torch_with_padding(tiny: Path) -> None:
    assert [o.name for o in onnx_session(tiny).get_outputs()] == list(OUTPUT_NAMES)  # conflict_logit too
    _check_parity(_torch_model_like_tiny(0), onnx_session(tiny))


def test_metadata_and_model_card(tiny: Path) -> None:
    meta = read_metadata(tiny)
    assert set(meta) >= {"preset", "model_config", "feature_config", "version", "training_data", "metrics"}
    assert meta["preset"] == "tiny"
    cfg = json.loads(meta["model_config"])
    assert cfg == dataclasses.asdict(_torch_model_like_tiny().cfg)
    assert json.loads(meta["feature_config"])["history"] == 10
    card = json.loads(tiny.with_name("tiny.card.json").read_text())
    assert card["sha256"] == sha256_file(tiny)
    assert tiny.with_name("tiny.card.md").read_text().count(card["sha256"]) == 1
    import onnx

    proto = onnx.load(str(tiny))
    assert all(op.version <= 22 for op in proto.opset_import if op.domain in ("", "ai.onnx"))
    names = [i.name for i in proto.graph.input]
    assert names[:2] == ["agent_hist", "agent_hist_mask"] and [o.name for o in proto.graph.output] == list(
        OUTPUT_NAMES
    )
    dims = proto.graph.input[0].type.tensor_type.shape.dim
    assert dims[0].dim_param and dims[1].dim_param  # batch and agent axes are symbolic


def test_without_risk_attention_exports_a_smaller_graph(tiny: Path, tmp_path: Path) -> None:
    import onnx

    from model.features import FeatureConfig, feature_config_dict

    torch.manual_seed(1)
    model = RiskPredictor(preset_config("tiny", use_risk_cross_attention=False)).eval()
    path = export_onnx(
        model,
        tmp_path / "noattn.onnx",
        preset="tiny",
        write_card=False,
        feature_config=feature_config_dict(FeatureConfig()),
    )
    assert len(onnx.load(str(path)).graph.node) < len(onnx.load(str(tiny)).graph.node)
    _check_parity(model, onnx_session(path))


def test_export_from_checkpoint_and_bad_checkpoint(tmp_path: Path) -> None:
    model = _torch_model_like_tiny(2)
    ckpt = tmp_path / "c.pt"
    torch.save(
        {
            "model_state": model.state_dict(),
            "model_config": dataclasses.asdict(model.cfg),
            "preset": "tiny",
            "feature_config": {"history": 10},
            "metrics": {"val_minJointFDE": 1.5},
            "training_data": "synthetic",
            "step": 7,
        },
        ckpt,
    )
    loaded, raw = load_checkpoint(ckpt)
    assert raw["step"] == 7
    for a, b in zip(loaded.state_dict().values(), model.state_dict().values(), strict=True):
        assert torch.equal(a, b)
    bad = tmp_path / "bad.pt"
    torch.save({"weights": 1}, bad)
    with pytest.raises(ValueError, match="missing model_state"):
        load_checkpoint(bad)
    with pytest.raises(FileNotFoundError):
        export_checkpoint(tmp_path / "nope.pt", tmp_path / "x.onnx")


def test_evaluation_through_onnx_equals_torch(tiny: Path) -> None:
    from synthetic_windows import synthetic_windows

    from model.features import FeatureConfig
    from training.evaluate import evaluate, onnx_predictor, torch_predictor

    wins = synthetic_windows(6, FeatureConfig(), seed=4)
    a = evaluate(onnx_predictor(tiny, threads=1), wins, FeatureConfig(), batch_size=4, progress=False)
    b = evaluate(
        torch_predictor(_torch_model_like_tiny(0), torch.device("cpu")),
        wins,
        FeatureConfig(),
        batch_size=4,
        progress=False,
    )
    assert a.keys() == b.keys() and a["model"].keys() == b["model"].keys()
    for pred in a:
        for group in a[pred]:
            for metric, value in a[pred][group].items():
                assert value == pytest.approx(b[pred][group][metric], abs=1e-4, nan_ok=True), (
                    pred,
                    group,
                    metric,
                )


def test_without_conflict_head_exports_no_conflict_output(tmp_path: Path) -> None:
    from model.features import FeatureConfig, feature_config_dict

    torch.manual_seed(3)
    model = RiskPredictor(preset_config("tiny", use_conflict_head=False)).eval()
    path = export_onnx(model, tmp_path / "noconflict.onnx", preset="tiny", write_card=True,
                       feature_config=feature_config_dict(FeatureConfig()))
    names = [o.name for o in onnx_session(path).get_outputs()]
    assert names == ["traj", "risk", "mode_logits"]
    assert json.loads((tmp_path / "noconflict.card.json").read_text())["outputs"] == names
    _check_parity(model, onnx_session(path))


def test_combiner_and_training_recordings_travel_in_the_metadata(tiny: Path, tmp_path: Path) -> None:
    import shutil

    from model.export import update_metadata
    from model.fusion import FUSION_FEATURES, Combiner, combiner_from_metadata

    path = tmp_path / "m.onnx"
    shutil.copyfile(tiny, path)
    shutil.copyfile(tiny.with_name("tiny.card.json"), tmp_path / "m.card.json")
    before = sha256_file(path)
    comb = Combiner(features=FUSION_FEATURES, mean=(0.0,) * 5, scale=(1.0,) * 5, weights=(0.5,) * 5,
                    bias=-2.0, fitted_on="test windows")
    update_metadata(path, {"combiner": comb.to_json(), "training_recordings": json.dumps(["S/a", "S/b"])},
                    {"combiner": dataclasses.asdict(comb)})
    meta = read_metadata(path)
    assert combiner_from_metadata(meta) == comb and json.loads(meta["training_recordings"]) == ["S/a", "S/b"]
    card = json.loads((tmp_path / "m.card.json").read_text())
    assert card["sha256"] == sha256_file(path) != before
    assert card["combiner"]["fitted_on"] == "test windows"
    assert "Fused scenario score" in (tmp_path / "m.card.md").read_text()
