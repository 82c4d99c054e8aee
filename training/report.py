"""`riskscreen report`: the screening table and figures from a ranked Parquet (`riskscreen screen`).

Every method (the model, the w/o-attn model when screened, each baseline) is evaluated on the
same windows and labels with `training.screening_metrics`; the figures are drawn with matplotlib
(Agg backend, no display needed).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from training import screening_metrics as sm
from training.screen import BASELINES, METHOD_LABELS, read_ranked

KS: tuple[int, ...] = sm.DEFAULT_KS
RECALL_TARGET: float = sm.DEFAULT_RECALL_TARGET


class ReportError(ValueError):
    """The ranked table cannot be reported on (the message says why)."""


def _methods(df, meta: dict[str, Any]) -> list[str]:
    listed = meta.get("methods") or list(METHOD_LABELS)
    return [m for m in listed if m in df.columns]


def _label(meta: dict[str, Any], method: str) -> str:
    return (meta.get("method_labels") or {}).get(method, METHOD_LABELS.get(method, method))


def method_summaries(df, methods: Sequence[str]) -> dict[str, sm.ScreeningSummary]:
    """Metrics of every method on all windows (needs positives and negatives)."""
    y = df["label"].to_numpy(dtype=bool)
    if y.all() or not y.any():
        raise ReportError(f"metrics need positive and negative windows; the table has {int(y.sum())} "
                          f"positives of {y.size}")
    return {m: sm.summarise(y, df[m].to_numpy(dtype=np.float64), KS, RECALL_TARGET) for m in methods}


def _fmt(x: float) -> str:
    return "n/a" if x is None or not np.isfinite(x) else f"{x:.3f}"


def _markdown_table(header: list[str], rows: list[list[str]]) -> list[str]:
    out = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    out += ["| " + " | ".join(r) + " |" for r in rows]
    return out


def scenario_table(df, methods: Sequence[str], meta) -> list[str]:
    """Per scenario: windows, positives, and AUC / AP of every method (n/a with a single class)."""
    header = ["scenario", "windows", "positives"] + [f"{_label(meta, m)} AUC / AP" for m in methods]
    rows = []
    for scen, g in df.groupby("scenario", sort=True):
        y = g["label"].to_numpy(dtype=bool)
        cells = [str(scen), str(len(g)), f"{int(y.sum())} ({y.mean():.1%})"]
        for m in methods:
            s = g[m].to_numpy(dtype=np.float64)
            if y.all() or not y.any():
                cells.append("n/a")
            else:
                cells.append(f"{sm.roc_auc(y, s):.3f} / {sm.average_precision(y, s):.3f}")
        rows.append(cells)
    return _markdown_table(header, rows)


def versus_best_baseline(summaries: dict[str, sm.ScreeningSummary], meta) -> list[str]:
    """The screening bar: the fused score against the best surrogate baseline on each metric
    (AUC + 0.05, 1.5 x AP, P@100 at least equal); empty when either side was not screened."""
    bases = [m for m in BASELINES if m in summaries]
    if "score" not in summaries or not bases:
        return []
    model = summaries["score"]
    b_auc = max(bases, key=lambda m: summaries[m].auc)
    b_ap = max(bases, key=lambda m: summaries[m].ap)
    b_p = max(bases, key=lambda m: summaries[m].precision_at.get(100, float("nan")))
    checks = [
        ("AUC", model.auc, summaries[b_auc].auc, b_auc, summaries[b_auc].auc + 0.05, "best + 0.05"),
        ("AP", model.ap, summaries[b_ap].ap, b_ap, 1.5 * summaries[b_ap].ap, "1.5 x best"),
    ]
    if 100 in model.precision_at:
        p_best = summaries[b_p].precision_at[100]
        checks.append(("P@100", model.precision_at[100], p_best, b_p, p_best, "best"))
    rows = [[name, _fmt(ours), f"{_label(meta, who)} {_fmt(best)}", f"{rule} = {_fmt(bar)}",
             "met" if ours >= bar else "not met"] for name, ours, best, who, bar, rule in checks]
    return ["", "## Fused score against the best baseline", ""] + _markdown_table(
        ["metric", "model (fused)", "best baseline", "bar", "result"], rows)


def write_markdown(df, meta, methods, summaries, figures: list[str], notes: list[str], ranked: Path,
                   out: Path) -> Path:
    n, pos = len(df), int(df["label"].sum())
    lines = [
        "# Screening report",
        "",
        f"- ranked table: `{ranked}`",
        f"- model: `{(meta.get('model') or {}).get('path', '?')}` "
        f"(sha256 `{(meta.get('model') or {}).get('sha256', '?')[:16]}`)",
        f"- scenario aggregation: `{meta.get('aggregation', '?')}`"
        + ("" if (meta.get("model") or {}).get("combiner_calibrated", True)
           else " (the model has no fitted combiner: its fused score is uncalibrated)"),
        f"- windows: {n}, positive (FLUID conflict in the future 3 s): {pos} ({pos / n:.2%})",
        "",
        "## All windows",
        "",
    ]
    header = ["method", "AUC", "AP"] + [f"P@{k}" for k in KS] + [f"workload@{RECALL_TARGET:.0%} recall"]
    rows = []
    for m in methods:
        s = summaries[m]
        rows.append([_label(meta, m), _fmt(s.auc), _fmt(s.ap)] + [_fmt(s.precision_at[k]) for k in KS]
                    + [_fmt(s.workload)])
    lines += _markdown_table(header, rows)
    small = [k for k in KS if k >= n]
    if small:
        lines += ["", f"P@{', P@'.join(map(str, small))}: fewer windows than K, so precision over all "
                  f"{n} windows (the positive rate)."]
    best = {
        "AUC": max(methods, key=lambda m: summaries[m].auc),
        "AP": max(methods, key=lambda m: summaries[m].ap),
        "workload": min(methods, key=lambda m: summaries[m].workload),
    }
    lines += ["", "Best: " + ", ".join(f"{k} {_label(meta, v)}" for k, v in best.items()) + "."]
    lines += versus_best_baseline(summaries, meta)
    lines += ["", "## Per scenario (AUC / AP)", ""] + scenario_table(df, methods, meta)
    lines += ["", "## Figures", ""] + [f"![{f}]({f})" for f in figures]
    overlap = meta.get("screened_training_recordings") or []
    if overlap:
        notes = [*notes, f"{len(overlap)} screened recording files were among the model's training "
                 f"recordings (e.g. {overlap[0]}): not a fair evaluation"]
    if notes:
        lines += ["", "## Notes", ""] + [f"- {x}" for x in notes]
    lines += ["", "Definitions (labels, PET, aggregation, metrics, ties): docs/SCREENING.md.", ""]
    path = out / "report.md"
    path.write_text("\n".join(lines))
    return path


# --------------------------------------------------------------------------------------------
# figures
# --------------------------------------------------------------------------------------------


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_roc_pr(df, methods, meta, path: Path) -> Path:
    plt = _plt()
    y = df["label"].to_numpy(dtype=bool)
    fig, (ax_roc, ax_pr) = plt.subplots(1, 2, figsize=(12, 5.2))
    for m in methods:
        s = df[m].to_numpy(dtype=np.float64)
        fpr, tpr, _ = sm.roc_curve(y, s)
        precision, recall, _ = sm.pr_curve(y, s)
        name = _label(meta, m)
        ax_roc.plot(fpr, tpr, lw=2 if m == "score" else 1.2, label=f"{name} (AUC {sm.roc_auc(y, s):.3f})")
        ax_pr.step(recall, precision, where="pre", lw=2 if m == "score" else 1.2,
                   label=f"{name} (AP {sm.average_precision(y, s):.3f})")
    ax_roc.plot([0, 1], [0, 1], "k:", lw=1, label="random")
    ax_pr.axhline(y.mean(), color="k", ls=":", lw=1, label=f"random ({y.mean():.3f})")
    ax_roc.set(xlabel="false positive rate", ylabel="true positive rate", title="ROC", xlim=(0, 1),
               ylim=(0, 1))
    ax_pr.set(xlabel="recall", ylabel="precision", title="Precision-recall", xlim=(0, 1), ylim=(0, 1.02))
    for ax in (ax_roc, ax_pr):
        ax.legend(fontsize=8, loc="lower right" if ax is ax_roc else "upper right")
        ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def plot_workload_recall(df, methods, meta, path: Path) -> Path:
    plt = _plt()
    y = df["label"].to_numpy(dtype=bool)
    fig, ax = plt.subplots(figsize=(6.5, 5.2))
    for m in methods:
        s = df[m].to_numpy(dtype=np.float64)
        w, r = sm.workload_recall_curve(y, s)
        wl = sm.workload_at_recall(y, s, RECALL_TARGET)
        ax.plot(w, r, lw=2 if m == "score" else 1.2, label=f"{_label(meta, m)} ({wl:.1%} for 80%)")
    ax.plot([0, 1], [0, 1], "k:", lw=1, label="random")
    ax.axhline(RECALL_TARGET, color="grey", ls="--", lw=0.8)
    ax.set(xlabel="share of windows reviewed (in score order)", ylabel="recall of conflict windows",
           title="Workload vs recall", xlim=(0, 1), ylim=(0, 1.02))
    ax.legend(fontsize=8, loc="lower right")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def plot_risk_by_scenario(df, path: Path) -> Path:
    """Scenario score per scenario, conflict and other windows side by side (log scale), with the
    window counts of each group under its violin."""
    plt = _plt()
    scenarios = sorted(df["scenario"].unique())
    score = df["score"].to_numpy(dtype=np.float64)
    positive_floor = np.min(score[score > 0]) if np.any(score > 0) else 1e-6
    floor = positive_floor / 10
    fig, ax = plt.subplots(figsize=(max(6.0, 1.9 * len(scenarios) + 2), 5.2))
    data, pos, colors, counts = [], [], [], []
    for k, scen in enumerate(scenarios):
        g = df[df["scenario"] == scen]
        for j, (flag, color) in enumerate(((False, "tab:blue"), (True, "tab:red"))):
            v = np.log10(np.maximum(g.loc[g["label"] == flag, "score"].to_numpy(dtype=np.float64), floor))
            counts.append((3 * k + j, v.size))
            if v.size:
                data.append(v)
                pos.append(3 * k + j)
                colors.append(color)
    if data:
        parts = ax.violinplot(data, positions=pos, widths=0.9, showmedians=True)
        for body, c in zip(parts["bodies"], colors, strict=True):
            body.set_facecolor(c)
            body.set_alpha(0.45)
    ymin = min((float(np.min(d)) for d in data), default=0.0)
    for x, n in counts:
        ax.annotate(f"n={n}", (x, ymin), xytext=(0, -12), textcoords="offset points", ha="center",
                    fontsize=7, color="0.3")
    ax.set_xticks([3 * k + 0.5 for k in range(len(scenarios))])
    ax.set_xticklabels([s.replace("DR_USA_", "") for s in scenarios], rotation=20, fontsize=8)
    ax.set_ylabel("log10 scenario score")
    ax.set_title("Scenario score per scenario\n(blue: no conflict, red: conflict windows; n = windows)",
                 fontsize=10)
    ax.grid(alpha=0.3, axis="y")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def pick_examples(df) -> list[int]:
    """Row positions of two windows to draw: the top-ranked conflict and the top-ranked non-conflict."""
    order = np.argsort(-df["score"].to_numpy(dtype=np.float64), kind="stable")
    label = df["label"].to_numpy(dtype=bool)[order]
    picks = []
    for flag in (True, False):
        hit = np.flatnonzero(label == flag)
        if hit.size:
            picks.append(int(order[hit[0]]))
    for r in order:  # fill up when one class is missing
        if len(picks) >= 2:
            break
        if int(r) not in picks:
            picks.append(int(r))
    return picks


def _find_window(cache_dir: Path, recording: str, start_frame: int):
    from training.cache import iter_windows

    for w in iter_windows(cache_dir, recordings=[recording]):
        if w.recording == recording and int(w.start_frame) == int(start_frame):
            return w
    return None


def plot_examples(df, rows: list[int], model: Path, cache_dir: Path, meta, path: Path) -> Path | None:
    """Each example: map, histories, true futures, top predicted joint modes, a colour per agent, the
    explanation (driver, counterpart, their predicted positions at the peak time); right: the
    predicted risk of the riskiest agents with the peak time marked."""
    from training.screen import AGGREGATIONS, OnnxScreener, ScreenConfig

    plt = _plt()
    agg = meta.get("aggregation", "fused")
    scorer = OnnxScreener(model, ScreenConfig(aggregation=agg if agg in AGGREGATIONS else "fused"))
    wins = []
    for r in rows:
        rec, start = str(df["recording"].iloc[r]), int(df["start_frame"].iloc[r])
        w = _find_window(cache_dir, rec, start)
        if w is None:
            raise ReportError(f"window {rec}@{start} is not in the cache {cache_dir}")
        wins.append((r, w))
    fig, axes = plt.subplots(len(wins), 2, figsize=(13, 5.5 * len(wins)), squeeze=False,
                             gridspec_kw={"width_ratios": [1.4, 1]})
    palette = plt.get_cmap("tab20")
    for (r, w), (ax_map, ax_risk) in zip(wins, axes, strict=True):
        res = scorer.results([w.segment], top_k=3)[0]
        seg = w.segment
        driver, counterpart = str(res["driver"]), str(res["counterpart"])
        peak = float(res["peak_t_s"])
        pair = str(df["conflict_pair"].iloc[r]).split("|") if df["conflict_pair"].iloc[r] else []
        for pl in seg.polylines:
            ax_map.plot(pl.points[:, 0], pl.points[:, 1], color="0.85", lw=0.7, zorder=0)
        peaks = {a["id"]: float(np.max(a["risk"])) if a["valid"] else 0.0 for a in res["agents"]}
        top = sorted(peaks, key=peaks.get, reverse=True)[:5]
        top += [a for a in (driver, counterpart) if a and a not in top]
        for n, agent in enumerate(res["agents"]):
            hv = seg.valid[n]
            color = palette(n % 20)
            role = {driver: "driver", counterpart: "counterpart"}.get(agent["id"], "") if agent["id"] else ""
            lw = 3.0 if role else 1.6
            ax_map.plot(seg.x[n, hv], seg.y[n, hv], color=color, lw=lw)
            fv = w.future_valid[n]
            ax_map.plot(w.future_xy[n, fv, 0], w.future_xy[n, fv, 1], color="k", ls="--", lw=0.8)
            for k, traj in enumerate(agent["trajectories"]):
                ax_map.plot(traj[:, 0], traj[:, 1], color=color, alpha=0.75 - 0.2 * k, lw=1.0)
            if hv.any():
                last = np.flatnonzero(hv)[-1]
                _draw_box(ax_map, seg.x[n, last], seg.y[n, last], seg.heading[n, last], seg.length[n],
                          seg.width[n], color)
                tag = agent["id"] + (f" ({role})" if role else "") + (" *" if agent["id"] in pair else "")
                ax_map.annotate(tag, (seg.x[n, last], seg.y[n, last]), fontsize=7 if role else 6,
                                color=color, xytext=(3, 3), textcoords="offset points")
            if role and np.isfinite(peak) and len(agent["trajectories"]):
                step = min(max(int(round(peak / seg.dt)) - 1, 0), agent["trajectories"].shape[1] - 1)
                px, py = agent["trajectories"][0, step]
                ax_map.plot(px, py, marker="*", ms=13, color=color, mec="k", zorder=5)
            if agent["id"] in top and agent["valid"]:
                ax_risk.plot(np.arange(1, agent["risk"].size + 1) * seg.dt, agent["risk"], color=color,
                             lw=2.4 if role else 1.0,
                             label=f"agent {agent['id']} {role} "
                                   f"(P conflict {agent['conflict_probability']:.2f})")
        if np.isfinite(peak):
            ax_risk.axvline(peak, color="k", ls=":", lw=1, label=f"peak t = {peak:.1f} s")
        ax_map.set_aspect("equal", adjustable="datalim")
        ax_map.set(xlabel="x (m)", ylabel="y (m)")
        ax_map.set_title(f"{w.recording} @ frame {w.start_frame}: score {df['score'].iloc[r]:.3g}, "
                         f"label {'conflict' if df['label'].iloc[r] else 'none'}"
                         f" (true pair {'-'.join(pair) if pair else 'none'}: min TTC "
                         f"{df['min_ttc'].iloc[r]:.2f} s, PET {df['pet'].iloc[r]:.2f} s)\n"
                         f"explanation: driver {driver or '-'}, counterpart {counterpart or '-'}, peak "
                         f"{peak:.1f} s (stars: their top-mode positions then); dashed: true futures; "
                         f"thin: top-3 predicted modes; * true conflict pair", fontsize=8)
        ax_risk.set(xlabel="future time (s)", ylabel="predicted risk (mode-weighted, label units)",
                    title="Predicted risk of the riskiest agents")
        ax_risk.legend(fontsize=7)
        ax_risk.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _draw_box(ax, x, y, psi, length, width, color) -> None:
    c, s = np.cos(psi), np.sin(psi)
    corners = np.array([[1, 1], [-1, 1], [-1, -1], [1, -1], [1, 1]]) * [length / 2, width / 2]
    pts = corners @ np.array([[c, s], [-s, c]]) + [x, y]
    ax.plot(pts[:, 0], pts[:, 1], color=color, lw=1.2)


# --------------------------------------------------------------------------------------------
# entry point
# --------------------------------------------------------------------------------------------


def make_report(ranked: str | Path, out: str | Path, model: str | Path | None = None,
                cache_dir: str | Path | None = None) -> tuple[list[Path], list[str]]:
    """Write report.md and the figures into `out`; returns (files written, notes for the user)."""
    ranked, out = Path(ranked), Path(out)
    df, meta = read_ranked(ranked)
    if len(df) == 0:
        raise ReportError(f"{ranked}: no windows")
    methods = _methods(df, meta)
    if not methods:
        raise ReportError(f"{ranked}: no score columns ({', '.join(METHOD_LABELS)})")
    out.mkdir(parents=True, exist_ok=True)
    notes: list[str] = []
    for m in methods:
        bad = int(df[m].isna().sum())
        if bad:  # a NaN score cannot be ranked: put those windows last and say so
            notes.append(f"{_label(meta, m)}: {bad} windows without a finite score ranked last")
            df[m] = df[m].fillna(-np.inf)
    summaries = method_summaries(df, methods)
    written = [plot_roc_pr(df, methods, meta, out / "roc_pr.png"),
               plot_workload_recall(df, methods, meta, out / "workload_recall.png"),
               plot_risk_by_scenario(df, out / "risk_by_scenario.png")]
    if model is None or cache_dir is None:
        notes.append("examples.png skipped: drawing example windows needs --model and --cache-dir")
    elif not Path(model).is_file():
        notes.append(f"examples.png skipped: model {model} does not exist")
    elif not Path(cache_dir).is_dir():
        notes.append(f"examples.png skipped: cache folder {cache_dir} does not exist")
    else:
        written.append(plot_examples(df, pick_examples(df), Path(model), Path(cache_dir), meta,
                                     out / "examples.png"))
    figures = [p.name for p in written]
    written.insert(0, write_markdown(df, meta, methods, summaries, figures, notes, ranked, out))
    return written, notes
