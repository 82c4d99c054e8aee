"""ONNX export of a trained predictor, with its metadata and a model card next to it.

The service reads everything it needs from the ONNX file itself (`riskscreen.*` metadata_props:
preset, model and feature config JSON, version, training data, metrics), so a model file is
self-describing. The dynamo exporter is used (no silent fallback to TorchScript): if it fails the
model has to be fixed. Batch, agent and polyline axes are dynamic.

Checkpoint format (written by `training.train`, read here): `model.checkpoint` (the one schema).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from model.checksum import sha256_file
from model.features import OUTPUT_NAMES
from model.network import INPUT_NAMES, ModelConfig, RiskPredictor, preset_for_features
from model.onnx_io import META_PREFIX
from model.synthetic import synthetic_features

OPSET = 18  # <= 22; LayerNormalization needs >= 17
METADATA_PREFIX = META_PREFIX


class _TupleOutputs(torch.nn.Module):
    """Positional inputs in INPUT_NAMES order, outputs as a tuple in OUTPUT_NAMES order."""

    def __init__(self, model: RiskPredictor) -> None:
        super().__init__()
        self.model = model

    def forward(
        self,
        agent_hist,
        agent_hist_mask,
        agent_pose,
        agent_attr,
        agent_mask,
        map_points,
        map_pose,
        map_attr,
        map_mask,
    ):
        out = self.model(
            agent_hist,
            agent_hist_mask,
            agent_pose,
            agent_attr,
            agent_mask,
            map_points,
            map_pose,
            map_attr,
            map_mask,
        )
        return tuple(out[n] for n in OUTPUT_NAMES if n in out)


def output_names(cfg: ModelConfig) -> list[str]:
    """The ONNX outputs of a model of this config (no `conflict_logit` without a conflict head)."""
    return [n for n in OUTPUT_NAMES if n != "conflict_logit" or cfg.use_conflict_head]


def example_inputs(
    cfg: ModelConfig, batch: int = 2, agents: int = 5, polylines: int = 7, points: int = 20
) -> tuple[torch.Tensor, ...]:
    """Tracing inputs with distinct axis sizes (> 1, so the exporter keeps them symbolic)."""
    f = synthetic_features(
        batch,
        agents,
        polylines,
        n_valid_agents=[agents - 1] + [agents] * (batch - 1),
        n_valid_polylines=[polylines] * batch,
        history_steps=cfg.history_steps,
        points=points,
        agent_attr_dim=cfg.agent_attr_dim,
        map_attr_dim=cfg.map_attr_dim,
    )
    return tuple(torch.from_numpy(f[n]) for n in INPUT_NAMES)


def _dynamic_shapes() -> dict[str, dict[int, Any]]:
    b = torch.export.Dim("batch", min=1, max=4096)
    n = torch.export.Dim("agents", min=1, max=1024)
    m = torch.export.Dim("polylines", min=1, max=4096)
    agent = {0: b, 1: n}
    poly = {0: b, 1: m}
    return {
        "agent_hist": agent,
        "agent_hist_mask": agent,
        "agent_pose": agent,
        "agent_attr": agent,
        "agent_mask": agent,
        "map_points": poly,
        "map_pose": poly,
        "map_attr": poly,
        "map_mask": poly,
    }


# ops that only move values: folding them into an initializer keeps a parameter's numbers as they are
_MOVE_OPS = frozenset({"Transpose", "Reshape", "Squeeze", "Unsqueeze", "Flatten", "Slice", "Gather",
                       "Concat", "Split", "Expand", "Identity", "Shape", "Size"})


def _fold_only_moves(parameter_names: set[str]):
    """`should_fold` for onnxscript's constant folder: a node that reads a parameter is folded only
    when it moves values, so every initializer of the file is one parameter (or a slice of one),
    transposed or reshaped at most, and a state_dict can be read back exactly
    (tools/reexport_onnx.py). Products and sums of parameters stay nodes; onnxruntime folds them
    when it loads the model, so they cost nothing per run."""
    from onnxscript.optimizer import FOLDED_FROM_KEY

    def should_fold(node) -> bool | None:
        if node.domain in ("", "ai.onnx") and node.op_type in _MOVE_OPS:
            return None  # the default rules
        for value in node.inputs:
            if value is not None and (value.name in parameter_names
                                      or parameter_names & set(value.meta.get(FOLDED_FROM_KEY, ()))):
                return False
        return None

    return should_fold


def onnx_program(model: RiskPredictor, points: int = 20, *, fold_parameters: bool = False):
    """The dynamo export of `model` (eval mode) as a torch ONNXProgram (not saved, no metadata).

    fold_parameters=False keeps every parameter verbatim in the file (`_fold_only_moves`);
    True is the exporter's default optimisation, which also folds products of parameters into
    one initializer (how exports before the decoder fold were made; tools/reexport_onnx.py
    rebuilds those graphs with it)."""
    import onnxscript.optimizer
    from onnxscript.rewriter import onnx_fusions

    cfg = model.cfg
    wrapped = _TupleOutputs(model.eval()).eval()
    program = torch.onnx.export(
        wrapped,
        example_inputs(cfg, points=points),
        dynamo=True,
        opset_version=OPSET,
        input_names=list(INPUT_NAMES),
        output_names=output_names(cfg),
        dynamic_shapes=_dynamic_shapes(),
        external_data=False,
        verbose=False,
        optimize=fold_parameters,
    )
    if program is None:  # pragma: no cover - dynamo=True always returns an ONNXProgram
        raise RuntimeError("torch.onnx.export(dynamo=True) returned no program")
    if not fold_parameters:  # what torch's ONNXProgram.optimize() runs, with the folding restricted
        names = {n for n, _ in wrapped.named_parameters(remove_duplicate=False)}
        names |= {n for n, _ in wrapped.named_buffers(remove_duplicate=False)}
        onnxscript.optimizer.optimize_ir(program.model, should_fold=_fold_only_moves(names))
        onnx_fusions.fuse(program.model)
    return program


def export_onnx(
    model: RiskPredictor,
    out: str | Path,
    *,
    preset: str,
    feature_config: dict[str, Any],
    training_data: str = "",
    metrics: dict[str, Any] | None = None,
    polyline_points: int | None = None,
    write_card: bool = True,
    extra_card: dict[str, Any] | None = None,
    training_recordings: list[str] | None = None,
) -> Path:
    """Export `model` (eval mode) to `out` with `riskscreen.*` metadata; returns the path.

    Writes `<stem>.card.json` and `<stem>.card.md` next to it when `write_card` (sha256 of the
    final ONNX file, configs, data, metrics).
    """
    import onnx

    from riskscreen import __version__

    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    model = model.eval()
    cfg = model.cfg
    points = polyline_points or int(feature_config.get("polyline_points", 20))
    program = onnx_program(model, points)
    program.save(str(out), external_data=False)
    proto = onnx.load(str(out))
    meta = {
        "preset": preset,
        "model_config": json.dumps(dataclasses.asdict(cfg), sort_keys=True),
        "feature_config": json.dumps(feature_config, sort_keys=True),
        "version": __version__,
        "training_data": training_data,
        "metrics": json.dumps(metrics or {}, sort_keys=True),
        "training_recordings": json.dumps(sorted(training_recordings or [])),
    }
    set_metadata(proto, meta)
    onnx.checker.check_model(proto)
    onnx.save(proto, str(out))
    if write_card:
        write_model_card(out, meta, extra_card or {})
    return out


def set_metadata(proto, meta: dict[str, str]) -> None:
    """Replace the `riskscreen.*` metadata_props of an ONNX ModelProto by `meta` (prefix added)."""
    del proto.metadata_props[:]
    for key, value in meta.items():
        entry = proto.metadata_props.add()
        entry.key, entry.value = METADATA_PREFIX + key, value


CARD_FIELDS = frozenset({"name", "file", "sha256", "size_bytes", "created_utc", "version", "preset",
                         "model_config", "feature_config", "training_data", "metrics", "onnx_opset",
                         "inputs", "outputs"})
"""The entries `write_model_card` makes from the file itself; every other card entry is carried over."""


def card_extras(onnx_path: str | Path) -> dict[str, Any]:
    """The carried-over entries of the model card beside `onnx_path` (none without a card)."""
    card = Path(onnx_path).with_name(Path(onnx_path).stem + ".card.json")
    if not card.is_file():
        return {}
    return {k: v for k, v in json.loads(card.read_text()).items() if k not in CARD_FIELDS}


def update_metadata(onnx_path: str | Path, updates: dict[str, str], extra_card: dict[str, Any]) -> Path:
    """Add or change metadata keys of an exported file in place and rewrite its model card
    (the file's sha256 changes with its metadata)."""
    import onnx

    path = Path(onnx_path)
    proto = onnx.load(str(path))
    meta = {p.key[len(METADATA_PREFIX):]: p.value for p in proto.metadata_props
            if p.key.startswith(METADATA_PREFIX)}
    meta.update(updates)
    set_metadata(proto, meta)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    onnx.save(proto, str(tmp))
    os.replace(tmp, path)
    write_model_card(path, meta, {**card_extras(path), **extra_card})
    return path


def write_model_card(onnx_path: Path, meta: dict[str, str], extra: dict[str, Any]) -> tuple[Path, Path]:
    """`<stem>.card.json` and `<stem>.card.md`: what the model is, how it was made, its sha256."""
    card = {
        "name": onnx_path.stem,
        "file": onnx_path.name,
        "sha256": sha256_file(onnx_path),
        "size_bytes": onnx_path.stat().st_size,
        "created_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "version": meta["version"],
        "preset": meta["preset"],
        "model_config": json.loads(meta["model_config"]),
        "feature_config": json.loads(meta["feature_config"]),
        "training_data": meta["training_data"],
        "metrics": json.loads(meta["metrics"]),
        "onnx_opset": OPSET,
        "inputs": list(INPUT_NAMES),
        "outputs": output_names(ModelConfig(**json.loads(meta["model_config"]))),
        **extra,
    }
    jpath = onnx_path.with_name(onnx_path.stem + ".card.json")
    mpath = onnx_path.with_name(onnx_path.stem + ".card.md")
    jpath.write_text(json.dumps(card, indent=2, sort_keys=False) + "\n")
    lines = [
        f"# Model card: {card['name']}",
        "",
        f"- file: `{card['file']}` ({card['size_bytes']} bytes)",
        f"- sha256: `{card['sha256']}`",
        f"- riskscreen version: {card['version']}, preset `{card['preset']}`, ONNX opset {OPSET}",
        f"- created: {card['created_utc']}",
        f"- training data: {card['training_data'] or 'none (untrained)'}",
    ]
    sections = ("training_curve", "training_recordings", "combiner")
    for key, value in extra.items():
        if key not in sections:
            lines.append(f"- {key}: {value}")
    lines += _card_sections(extra)
    lines += ["", "## Metrics", ""]
    if card["metrics"]:
        lines += ["| metric | value |", "|---|---|"]
        lines += [f"| {k} | {v} |" for k, v in card["metrics"].items()]
    else:
        lines.append("none")
    lines += [
        "",
        "## Model config",
        "",
        "```json",
        json.dumps(card["model_config"], indent=2),
        "```",
        "",
        "## Feature config",
        "",
        "```json",
        json.dumps(card["feature_config"], indent=2),
        "```",
        "",
    ]
    mpath.write_text("\n".join(lines))
    return jpath, mpath


def _card_sections(extra: dict[str, Any]) -> list[str]:
    """Markdown of the card's long entries: the training curve, the fused-score combiner, the
    training recordings (which `riskscreen screen` warns about)."""
    lines: list[str] = []
    curve = extra.get("training_curve") or []
    if curve:
        cols = [c for c in ("epoch", "step", "train_loss", "val_minJointADE", "val_minJointFDE",
                            "val_conflict_auc", "val_conflict_ap", "elapsed_seconds") if c in curve[0]]
        lines += ["", "## Training curve (dev files)", "", "| " + " | ".join(cols) + " |",
                  "|" + "---|" * len(cols)]
        lines += ["| " + " | ".join(str(r.get(c, "")) for c in cols) + " |" for r in curve]
    comb = extra.get("combiner")
    if comb:
        lines += ["", "## Fused scenario score", "", f"fitted on: {comb.get('fitted_on', '?')}", "",
                  "| feature | mean | scale | weight |", "|---|---|---|---|"]
        lines += [f"| {f} | {m:.4g} | {sc:.4g} | {w:.4g} |" for f, m, sc, w in
                  zip(comb["features"], comb["mean"], comb["scale"], comb["weights"], strict=True)]
        lines += ["", f"bias {comb['bias']:.4g}"]
    recs = extra.get("training_recordings") or []
    if recs:
        lines += ["", f"## Training recordings ({len(recs)} files: train + dev)", "", ", ".join(recs)]
    return lines


def read_metadata(onnx_path: str | Path) -> dict[str, str]:
    """The `riskscreen.*` metadata of an exported file (prefix stripped), read as the service and
    screening read it (`model.onnx_io`)."""
    from model import onnx_io

    return onnx_io.read_metadata(onnx_path)


def load_checkpoint(path: str | Path, map_location: str = "cpu") -> tuple[RiskPredictor, dict[str, Any]]:
    """Model (eval mode) and the raw checkpoint dict (`model.checkpoint` schema); clear error when
    the file is not a checkpoint."""
    from model.checkpoint import read_checkpoint

    ckpt = read_checkpoint(path, map_location)
    model = RiskPredictor(ModelConfig(**ckpt["model_config"]))
    model.load_state_dict(ckpt["model_state"])
    return model.eval(), ckpt


def training_curve(checkpoint: str | Path) -> list[dict[str, Any]]:
    """The per-epoch rows of `metrics.csv` beside a checkpoint (empty when there is none)."""
    import csv

    path = Path(checkpoint).with_name("metrics.csv")
    if not path.is_file():
        return []
    with path.open() as fh:
        rows = list(csv.DictReader(fh))
    keep = ("epoch", "step", "train_loss", "train_traj", "train_risk", "train_mode", "train_conflict",
            "val_minJointADE", "val_minJointFDE", "val_risk_mae", "val_conflict_auc", "val_conflict_ap",
            "elapsed_seconds")

    def num(v: str) -> Any:
        try:
            return round(float(v), 5)
        except ValueError:
            return v

    return [{k: num(r[k]) for k in keep if r.get(k) not in (None, "")} for r in rows]


def export_checkpoint(checkpoint: str | Path, out: str | Path) -> Path:
    """`riskscreen export`: checkpoint -> ONNX + model card (training curve and recordings listed)."""
    model, ckpt = load_checkpoint(checkpoint)
    extra = {
        "checkpoint": Path(checkpoint).name,
        "trained_steps": ckpt.get("step", 0),
        "trained_epochs": ckpt.get("epoch", 0),
        "training_curve": training_curve(checkpoint),
        "training_recordings": list(ckpt.get("training_recordings", [])),
    }
    if ckpt.get("command"):
        extra["command"] = ckpt["command"]
    return export_onnx(
        model,
        out,
        preset=ckpt.get("preset", "custom"),
        feature_config=ckpt.get("feature_config", {}),
        training_data=ckpt.get("training_data", ""),
        metrics=ckpt.get("metrics", {}),
        extra_card=extra,
        training_recordings=list(ckpt.get("training_recordings", [])),
    )


def _tiny_cache_key(seed: int) -> str:
    """Changes whenever the code that defines the exported graph or the toolchain changes."""
    import onnxscript

    from model import features, network, synthetic

    h = hashlib.sha256(f"{seed}|{torch.__version__}|{onnxscript.__version__}|{OPSET}".encode())
    for file in (network.__file__, synthetic.__file__, features.__file__, __file__):
        h.update(Path(file).read_bytes())
    return h.hexdigest()[:20]


def export_tiny_for_tests(path: str | Path, seed: int = 0, cache: bool = True) -> Path:
    """An untrained `tiny` model exported to `path`, with its card (for the service's tests).

    The first export in a process takes ~15 s on one core (tracing dominates); with `cache` the
    file is reused from a temp folder keyed by the sha256 of the graph-defining source, torch and
    onnxscript versions and the seed, so later calls only copy it.
    """
    import shutil
    import tempfile

    from model.features import FeatureConfig, feature_config_dict

    path = Path(path)
    note = {"note": f"untrained tiny model for tests (seed {seed})"}
    cached = Path(tempfile.gettempdir()) / "riskscreen-tiny-onnx" / f"tiny-{_tiny_cache_key(seed)}.onnx"
    if cache and cached.is_file():
        path.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(cached, path)
        write_model_card(path, read_metadata(path), note)
        return path
    fcfg = FeatureConfig()
    torch.manual_seed(seed)
    cfg = preset_for_features("tiny", fcfg)
    out = export_onnx(
        RiskPredictor(cfg),
        path,
        preset="tiny",
        feature_config=feature_config_dict(fcfg),
        training_data="",
        metrics={},
        write_card=True,
        extra_card=note,
    )
    if cache:
        cached.parent.mkdir(parents=True, exist_ok=True)
        tmp = cached.with_name(f".{cached.name}.{os.getpid()}.tmp")
        shutil.copyfile(out, tmp)
        os.replace(tmp, cached)
    return out


def onnx_session(path: str | Path, threads: int = 1):
    """An onnxruntime CPU session (used by evaluation, tests and the benchmark): `model.onnx_io`'s."""
    from model.onnx_io import create_session

    return create_session(path, threads=threads, inter_op_threads=1)


def run_onnx(session, features: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    names = [o.name for o in session.get_outputs()]
    outs = session.run(names, {n: features[n] for n in INPUT_NAMES})
    return dict(zip(names, outs, strict=True))
