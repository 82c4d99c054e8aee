"""Re-export one of our ONNX files with this checkout's network code: same weights, same metadata.

    python tools/reexport_onnx.py SRC.onnx OUT.onnx [--graph auto|current|legacy]
                                  [--recording TRACKS.csv[.gz] ...] [--windows 64] [--tol 1e-4]
                                  [--save-state STATE.pt] [--time-repeats 15] [--no-card]

e.g. the bundled model (its card's entries are carried over; OUT goes to out/, not model/bundled/):

    T=../shared/data/interaction/recorded_trackfiles
    python tools/reexport_onnx.py model/bundled/riskscreen-small.onnx out/riskscreen-small.reexport.onnx \
        --recording $T/DR_USA_Intersection_EP0/vehicle_tracks_002.csv.gz \
        --recording $T/DR_USA_Roundabout_FT/vehicle_tracks_000.csv.gz --time-repeats 15

There is no torch checkpoint of the bundled model, only its ONNX file, so the state_dict is read
back from the file. How: a fresh RiskPredictor of the file's ModelConfig (`riskscreen.model_config`)
gets a distinct, exactly representable number in every parameter entry (2**22 + its index) and is
exported through the same graph builder (the "probe"). Export is deterministic for the same
architecture, code and exporter, so the source file's initializer at the same graph position (node,
input slot) holds the same entries as the probe's: each probe initializer made only of such numbers
says, entry by entry, which parameter entry it holds, whatever the exporter did to it (transpose,
reshape, slice). A parameter no initializer holds as it is is solved from a folded product with
recovered ones (G = U @ A or A @ U, least squares in float64): in files made before the decoder fold
`future_embed_risk` only survives as future_embed_risk @ risk_head.lin.weight^T, so it comes back to
float rounding, not bit for bit. A parameter the graph never reads (the cross-attention's key bias
since the fold: softmax ignores it) is set to zero and named.

Graph builders: `current` is this checkout's network and exporter (every parameter verbatim in the
file); `legacy` is the decoder and the exporter's default folding as they were before the decoder
fold (per-step queries, the traj head on [Q_traj; F_c]): the graph of
model/bundled/riskscreen-small.onnx. `auto` tries them in that order and takes the one whose probe
has the source's graph (same ops, same initializer slots and shapes).

Output: OUT.onnx with every metadata property of SRC unchanged, and OUT's model card (SRC's card
entries, if SRC has one, plus `reexported_from`). Checks, printed, exit status 1 when one exceeds
--tol: the recovered torch model against SRC, and OUT against SRC, on all outputs over the real
agents, on synthetic inputs with padding and (with --recording) on real windows at batch 32.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import torch  # noqa: E402

from model.network import ModelConfig, RiskPredictor  # noqa: E402

_BASE = 2.0**22  # probe entries are _BASE + index: exact in float32 below 2**24


class LegacyRiskPredictor(RiskPredictor):
    """RiskPredictor with the decoder as it was before the decoder fold (same parameters): only
    to rebuild the graph of files exported then. The encoder is this checkout's."""

    def _decode(self, tok, x_agent, agent_hist, agent_mask):
        cfg = self.cfg
        B, N, H = agent_hist.shape[:3]
        q_tok, r_tok = self.to_q_traj(tok), self.to_f_risk(tok)
        risk, f_risk = self.risk_head(r_tok, self.future_embed_risk)
        q_traj = q_tok.unsqueeze(3) + self.future_embed_traj
        ca = self.cross_attn
        if ca is not None:
            q = ca._heads(ca.q(q_tok).unsqueeze(-2) + self.future_embed_traj @ ca.q.weight.t())
            keys = f_risk[..., ca.stride - 1 :: ca.stride, :]
            k, v = ca._heads(ca.k(keys)), ca._heads(ca.v(keys))
            w = torch.softmax(q @ k.transpose(-1, -2) / math.sqrt(ca.dh), dim=-1)
            f_c = ca.drop(ca.out((w @ v).transpose(-2, -3).flatten(-2)))
            traj = self.traj_head(torch.cat([q_traj, f_c], dim=-1))
        else:
            traj = self.traj_head(q_traj)
        if cfg.cv_anchor:
            v = agent_hist[:, :, H - 1, 2:4]
            tf = torch.arange(1, cfg.future_steps + 1, dtype=v.dtype, device=v.device) * cfg.hist_dt
            traj = traj + (v.reshape(B, N, 1, 1, 2) * tf.reshape(1, 1, 1, -1, 1))
        am = agent_mask.to(tok.dtype).unsqueeze(-1)
        per_agent = self.mode_head(tok).squeeze(-1)
        mode_logits = (per_agent * am).sum(1) / am.sum(1).clamp(min=1.0)
        out = {"traj": traj, "risk": risk, "mode_logits": mode_logits}
        if self.conflict_head is not None:
            feats = torch.cat([x_agent, r_tok.amax(dim=2)], dim=-1)
            out["conflict_logit"] = self.conflict_head(feats).squeeze(-1)
        return out


BUILDERS = {"current": (RiskPredictor, False), "legacy": (LegacyRiskPredictor, True)}


# ------------------------------------------------------------------------------------------------
# reading the source
# ------------------------------------------------------------------------------------------------


def source_info(proto) -> tuple[list[tuple[str, str]], ModelConfig, dict, int]:
    """(every metadata property as (key, value), ModelConfig, feature config dict, polyline points)."""
    props = [(p.key, p.value) for p in proto.metadata_props]
    meta = dict(props)
    if "riskscreen.model_config" not in meta:
        raise SystemExit("no riskscreen.model_config metadata: not one of our exports")
    cfg = ModelConfig(**json.loads(meta["riskscreen.model_config"]))
    fcfg = json.loads(meta.get("riskscreen.feature_config", "{}"))
    return props, cfg, fcfg, int(fcfg.get("polyline_points", 20))


def _graph_slots(graph):
    """Node signatures, {(node, input slot): initializer name}, {name: array}."""
    from onnx import numpy_helper

    inits = {i.name: numpy_helper.to_array(i) for i in graph.initializer}
    ops, slots = [], {}
    for n, node in enumerate(graph.node):
        ops.append((node.domain, node.op_type, len(node.input), len(node.output)))
        for s, name in enumerate(node.input):
            if name in inits:
                slots[(n, s)] = name
    return ops, slots, inits


def same_graph(probe, src) -> str | None:
    """None when both graphs have the same ops and initializer slots (shapes, dtypes); else why not."""
    p_ops, p_slots, p_init = probe
    s_ops, s_slots, s_init = src
    if p_ops != s_ops:
        return f"ops differ ({len(p_ops)} vs {len(s_ops)} nodes)"
    if p_slots.keys() != s_slots.keys():
        return "initializer slots differ"
    for key, name in p_slots.items():
        a, b = p_init[name], s_init[s_slots[key]]
        if a.shape != b.shape or a.dtype != b.dtype:
            return f"initializer at node {key[0]} input {key[1]}: {a.dtype}{a.shape} vs {b.dtype}{b.shape}"
    return None


# ------------------------------------------------------------------------------------------------
# the probe and the recovery
# ------------------------------------------------------------------------------------------------


def probe_export(cfg: ModelConfig, points: int, graph: str, cache: bool = True):
    """The probe's ONNX graph slots and its parameter table [(name, shape, first index)], total.

    With `cache` the probe file is kept in a temp folder keyed by the config, the builder, the
    graph-defining source files and the torch / onnxscript versions (an export takes 15-60 s)."""
    import onnx

    from model.export import onnx_program

    cls, fold = BUILDERS[graph]
    model = cls(cfg).eval()
    table, pos = [], 0
    with torch.no_grad():
        for name, p in model.named_parameters():  # shared tensors once (norm_q is norm_kv)
            ids = torch.arange(pos, pos + p.numel(), dtype=torch.float64) + _BASE
            p.copy_(ids.reshape(p.shape))
            table.append((name, tuple(p.shape), pos))
            pos += p.numel()
    if _BASE + pos >= 2**24:
        raise SystemExit(f"{pos} parameter entries: too many for exact float32 probe numbers")
    path = _probe_cache_path(cfg, points, graph)
    if cache and path.is_file():
        proto = onnx.load(str(path))
    else:
        proto = onnx_program(model, points, fold_parameters=fold).model_proto
        if cache:
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
            onnx.save(proto, str(tmp))
            os.replace(tmp, path)
    return _graph_slots(proto.graph), table, pos


def _probe_cache_path(cfg: ModelConfig, points: int, graph: str) -> Path:
    import dataclasses
    import hashlib

    import onnxscript

    from model import export, features, network, synthetic

    h = hashlib.sha256(json.dumps([dataclasses.asdict(cfg), points, graph, torch.__version__,
                                   onnxscript.__version__, export.OPSET]).encode())
    for file in (network.__file__, export.__file__, features.__file__, synthetic.__file__, __file__):
        h.update(Path(file).read_bytes())
    return Path(tempfile.gettempdir()) / "riskscreen-onnx-probe" / f"{graph}-{h.hexdigest()[:20]}.onnx"


def _find_product(gp_of, whole, ids, shape, u_ids):
    """The first (probe initializer, A, transposed, left) with G = U @ A (left) or A @ U, or None."""
    for g, gp in gp_of.items():
        for a_name, (a_shape, a_start) in whole.items():
            a_ids = ids[a_start:a_start + math.prod(a_shape)].reshape(a_shape)
            for a_t in (False, True):
                a_p = a_ids.T if a_t else a_ids
                for left in (True, False):  # G = U @ A, or G = A @ U
                    if left and (shape[1] != a_p.shape[0] or gp.shape != (shape[0], a_p.shape[1])):
                        continue
                    if not left and (a_p.shape[1] != shape[0] or gp.shape != (a_p.shape[0], shape[1])):
                        continue
                    if np.allclose(gp, u_ids @ a_p if left else a_p @ u_ids, rtol=1e-5, atol=0):
                        return g, a_name, a_t, left
    return None


def _solve_products(flat, table, total, probe, src, report):
    """Fill unrecovered 2-D parameters U from probe initializers equal to U @ A or A @ U, with A a
    recovered 2-D parameter (or its transpose)."""
    _, p_slots, p_init = probe
    s_slots, s_init = src[1], src[2]
    ids = np.arange(total, dtype=np.float64) + _BASE
    whole = {name: (shape, start) for name, shape, start in table
             if len(shape) == 2 and not np.isnan(flat[start:start + math.prod(shape)]).any()}
    where = {}
    for key, name in p_slots.items():
        where.setdefault(name, key)
    gp_of = {name: arr.astype(np.float64) for name, arr in p_init.items() if arr.dtype == np.float32
             and arr.ndim == 2 and name in where and not _is_probe_ids(arr, total)}
    for name, shape, start in table:
        size = math.prod(shape)
        if len(shape) != 2 or not np.isnan(flat[start:start + size]).all():
            continue
        found = _find_product(gp_of, whole, ids, shape, ids[start:start + size].reshape(shape))
        if found is None:
            continue
        g, a_name, a_t, left = found
        a_shape, a_start = whole[a_name]
        a_val = flat[a_start:a_start + math.prod(a_shape)].reshape(a_shape)
        a_val = a_val.T if a_t else a_val
        g_val = s_init[s_slots[where[g]]].astype(np.float64)
        if left:
            u = np.linalg.lstsq(a_val.T, g_val.T, rcond=None)[0].T
        else:
            u = np.linalg.lstsq(a_val, g_val, rcond=None)[0]
        u32 = u.astype(np.float32).astype(np.float64)
        resid = np.abs((u32 @ a_val if left else a_val @ u32) - g_val).max()
        flat[start:start + size] = u32.ravel()
        a_text = f"{a_name}{'^T' if a_t else ''}"
        form = f"{name} @ {a_text}" if left else f"{a_text} @ {name}"
        report["solved"][name] = {"from": form, "cond": float(np.linalg.cond(a_val)),
                                  "max_residual": float(resid)}


def _is_probe_ids(arr: np.ndarray, total: int) -> bool:
    if arr.dtype != np.float32 or arr.size == 0:
        return False
    v = arr.astype(np.float64) - _BASE
    return bool(((v >= 0) & (v < total) & (v == np.round(v))).all())


def recover(src_path: str | Path, graph: str = "auto", cache: bool = True) -> tuple[RiskPredictor, dict]:
    """(RiskPredictor of SRC's config with SRC's weights, report). See the module docstring."""
    import onnx

    proto = onnx.load(str(src_path))
    _, cfg, _, points = source_info(proto)
    src = _graph_slots(proto.graph)
    tried = {}
    for name in (("current", "legacy") if graph == "auto" else (graph,)):
        probe, table, total = probe_export(cfg, points, name, cache)
        why = same_graph(probe, src)
        if why is None:
            graph = name
            break
        tried[name] = why
    else:
        raise SystemExit(f"{src_path}: no graph builder reproduces its graph: {tried}")
    report = {"graph": graph, "solved": {}, "unused": [], "gathered": 0}
    flat = np.full(total, np.nan)
    p_slots, p_init = probe[1], probe[2]
    pairs = {(p_slots[key], src[1][key]) for key in p_slots}
    for p_name, s_name in sorted(pairs):
        arr = p_init[p_name]
        if not _is_probe_ids(arr, total):
            continue
        idx = (arr.astype(np.float64) - _BASE).astype(np.int64).ravel()
        val = src[2][s_name].astype(np.float64).ravel()
        old = flat[idx]
        clash = ~np.isnan(old) & (old != val)
        if clash.any():
            raise SystemExit(f"{src_path}: initializer {s_name} disagrees with another copy of the same "
                             "parameter entries")
        flat[idx] = val
        report["gathered"] += 1
    _solve_products(flat, table, total, probe, src, report)
    model = RiskPredictor(cfg).eval()
    params = dict(model.named_parameters())
    missing = []
    with torch.no_grad():
        for name, shape, start in table:
            vals = flat[start:start + math.prod(shape)]
            if np.isnan(vals).any():
                if not np.isnan(vals).all():
                    raise SystemExit(f"{src_path}: only part of {name} could be recovered")
                missing.append(name)
                vals = np.zeros_like(vals)
            params[name].copy_(torch.from_numpy(vals.reshape(shape).astype(np.float32)))
    for name in missing:  # recoverable only if the graph never reads it
        if not _unused(model, params[name]):
            raise SystemExit(f"{src_path}: {name} is not in the file in a form this tool can invert")
        report["unused"].append(name)
    return model, report


def _unused(model: RiskPredictor, param: torch.Tensor) -> bool:
    """True when the outputs do not change at all with the parameter (it is never read)."""
    from model.synthetic import synthetic_features

    f = synthetic_features(2, 5, 7, n_valid_agents=[5, 3], n_valid_polylines=[7, 4], seed=3)
    t = {k: torch.from_numpy(v) for k, v in f.items()}
    with torch.no_grad():
        a = model(**t)
        param.fill_(1.0)
        b = model(**t)
        param.zero_()
    return all(torch.equal(a[k], b[k]) for k in a)


# ------------------------------------------------------------------------------------------------
# re-export and checks
# ------------------------------------------------------------------------------------------------


def reexport(model: RiskPredictor, src_path: Path, out: Path, *, card: bool = True) -> Path:
    """Export `model` to `out` with SRC's metadata properties, all of them, unchanged."""
    import onnx

    from model.checksum import sha256_file
    from model.export import METADATA_PREFIX, card_extras, export_onnx, write_model_card

    src = onnx.load(str(src_path))
    props, _, fcfg, _ = source_info(src)
    meta = {k[len(METADATA_PREFIX):]: v for k, v in props if k.startswith(METADATA_PREFIX)}
    export_onnx(model, out, preset=meta.get("preset", "custom"), feature_config=fcfg, write_card=False)
    proto = onnx.load(str(out))
    del proto.metadata_props[:]
    for key, value in props:
        entry = proto.metadata_props.add()
        entry.key, entry.value = key, value
    onnx.checker.check_model(proto)
    onnx.save(proto, str(out))
    if card:
        extra = card_extras(src_path)
        extra["reexported_from"] = {"file": src_path.name, "sha256": sha256_file(src_path),
                                    "by": "tools/reexport_onnx.py (same weights, current graph)"}
        write_model_card(out, meta, extra)
    return out


def synthetic_inputs() -> list[tuple[str, dict[str, np.ndarray]]]:
    from model.synthetic import synthetic_features

    rng = np.random.default_rng(0)
    shapes = [(1, 1, 1, [1], [0]), (2, 5, 7, [5, 2], [7, 3]), (4, 13, 9, [13, 1, 6, 0], [9, 0, 2, 5]),
              (32, 17, 48, list(rng.integers(8, 18, 32)), list(rng.integers(24, 49, 32)))]
    return [(f"synthetic B={b} N={n} M={m}",
             synthetic_features(b, n, m, n_valid_agents=va, n_valid_polylines=vm, seed=40 + i))
            for i, (b, n, m, va, vm) in enumerate(shapes)]


def real_inputs(recordings: list[Path], windows: int, fcfg_dict: dict, batch: int = 32):
    """Feature batches of real windows (cut as training cuts them) from the given track files."""
    from model.features import build_features
    from model.maps import find_map, load_map
    from model.onnx_io import feature_config_from_metadata
    from risk_labels.recordings import load_recording
    from training.windows import windows_from_recording

    fcfg = feature_config_from_metadata({"feature_config": json.dumps(fcfg_dict)})
    per = max(1, windows // max(1, len(recordings)))
    segs = []
    for path in recordings:
        rec = load_recording(path)
        map_path = find_map(rec.scenario, path, None)
        wins = windows_from_recording(rec, {"risk": np.zeros_like(rec.x)}, fcfg,
                                      load_map(map_path) if map_path is not None else None)
        step = max(1, len(wins) // per)
        segs += [w.segment for w in wins[::step][:per]]
    out = []
    for i in range(0, len(segs), batch):
        feats, _ = build_features(segs[i:i + batch], fcfg)
        out.append((f"real windows {i}-{i + len(segs[i:i + batch]) - 1}", dict(feats)))
    return out


def max_errors(got: dict[str, np.ndarray], ref: dict[str, np.ndarray], mask: np.ndarray) -> dict[str, float]:
    """Max abs difference per output over real agents (mode_logits: scenes with one)."""
    errs = {}
    for name in ref:
        d = np.abs(got[name].astype(np.float64) - ref[name])
        sel = mask.any(1) if name == "mode_logits" else mask
        errs[name] = float(d[sel].max()) if sel.any() else 0.0
    return errs


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("src", type=Path, help="one of our ONNX exports")
    ap.add_argument("out", type=Path, help="where the re-exported model goes")
    ap.add_argument("--graph", choices=("auto", "current", "legacy"), default="auto",
                    help="which code exported SRC (default: auto)")
    ap.add_argument("--recording", type=Path, action="append", default=[],
                    help="a track file for real check inputs (repeat for more)")
    ap.add_argument("--windows", type=int, default=64, help="real windows in all (default 64)")
    ap.add_argument("--tol", type=float, default=1e-4, help="largest allowed abs difference (default 1e-4)")
    ap.add_argument("--no-card", action="store_true", help="write no model card beside OUT")
    ap.add_argument("--save-state", type=Path, help="also torch.save the recovered state_dict here")
    ap.add_argument("--time-repeats", type=int, default=0,
                    help="time SRC and OUT (onnxruntime, 1 thread, alternating) on the real batches, "
                         "median of this many repeats (default 0: no timing)")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)

    import onnx

    from model.export import onnx_session, run_onnx

    model, report = recover(args.src, args.graph)
    print(json.dumps(report, indent=1))
    if args.save_state:
        torch.save(model.state_dict(), args.save_state)
    _, _, fcfg, _ = source_info(onnx.load(str(args.src)))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    reexport(model, args.src, args.out, card=not args.no_card)
    src_s, new_s = onnx_session(args.src), onnx_session(args.out)
    cases = synthetic_inputs() + (real_inputs(args.recording, args.windows, fcfg) if args.recording else [])
    worst = 0.0
    for label, f in cases:
        ref = run_onnx(src_s, f)
        with torch.no_grad():
            tor = {k: v.numpy() for k, v in model(**{k: torch.from_numpy(np.ascontiguousarray(v))
                                                    for k, v in f.items()}).items()}
        e_torch = max_errors(tor, ref, f["agent_mask"])
        e_onnx = max_errors(run_onnx(new_s, f), ref, f["agent_mask"])
        worst = max(worst, *e_torch.values(), *e_onnx.values())
        print(f"{label}: torch vs SRC {_fmt(e_torch)}; OUT vs SRC {_fmt(e_onnx)}")
    ok = worst <= args.tol
    print(f"worst abs difference {worst:.2e} ({'<=' if ok else '>'} {args.tol:g}); wrote {args.out}")
    real = [f for label, f in cases if label.startswith("real")]
    if args.time_repeats and real:
        time_pair(src_s, new_s, real, args.time_repeats)
    return 0 if ok else 1


def time_pair(src_s, new_s, batches: list[dict[str, np.ndarray]], repeats: int) -> None:
    """ms per segment of SRC and OUT, each repeat timing both on every batch (order alternating)."""
    import statistics
    import time

    from model.export import run_onnx

    segs = sum(len(f["agent_mask"]) for f in batches)
    times = {"src": [], "out": []}
    for r in range(repeats + 2):
        for key in (("src", "out") if r % 2 == 0 else ("out", "src")):
            sess = src_s if key == "src" else new_s
            t0 = time.perf_counter()
            for f in batches:
                run_onnx(sess, f)
            if r >= 2:  # two warm-up rounds
                times[key].append((time.perf_counter() - t0) / segs)
    med = {k: statistics.median(v) for k, v in times.items()}
    ratios = statistics.median(o / s for o, s in zip(times["out"], times["src"], strict=True))
    print(f"onnxruntime on {segs} real segments in batches of {len(batches[0]['agent_mask'])}: "
          f"SRC {med['src'] * 1e3:.3f} ms/seg, OUT {med['out'] * 1e3:.3f} ms/seg, "
          f"OUT/SRC {ratios:.3f} (median of {repeats} per-repeat ratios)")


def _fmt(errs: dict[str, float]) -> str:
    return ", ".join(f"{k} {v:.1e}" for k, v in errs.items())


if __name__ == "__main__":
    sys.exit(main())
