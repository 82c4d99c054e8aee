"""Pictures of the labels: one agent's curves over its track, and the 1/TTC vs risk histograms.

matplotlib runs on the Agg backend (no display needed); it is imported inside the functions so
importing this module stays cheap.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from risk_labels.pipeline import METRIC_UNITS
from risk_labels.types import Recording


def inverse_ttc(ttc: np.ndarray) -> np.ndarray:
    """1/TTC in 1/s: 0 when no collision is ahead (TTC inf); overlapping boxes (TTC 0) give inf."""
    ttc = np.asarray(ttc, dtype=np.float64)
    with np.errstate(divide="ignore"):
        return np.where(np.isinf(ttc), 0.0, 1.0 / ttc)


@dataclass(frozen=True)
class DistributionStats:
    """Summary of one label's distribution over agent-frames (finite values only)."""

    n: int
    mean: float
    variance: float
    median: float
    share_zero: float
    share_nonfinite: float  # dropped before the other figures (e.g. 1/TTC of overlapping boxes)

    def row(self, name: str) -> str:
        return (
            f"| {name} | {self.n} | {self.mean:.4g} | {self.variance:.4g} | {self.median:.4g} | "
            f"{100 * self.share_zero:.1f}% | {100 * self.share_nonfinite:.2f}% |"
        )


STATS_HEADER = (
    "| metric | agent-frames | mean | variance | median | share of zeros | non-finite |\n"
    "|---|---|---|---|---|---|---|"
)


def distribution_stats(values: np.ndarray) -> DistributionStats:
    """Mean, variance, median and share of exact zeros over the finite values (NaN ignored)."""
    v = np.asarray(values, dtype=np.float64)
    v = v[~np.isnan(v)]
    finite = v[np.isfinite(v)]
    total = max(v.size, 1)
    if finite.size == 0:
        return DistributionStats(0, float("nan"), float("nan"), float("nan"), float("nan"), 1.0)
    return DistributionStats(
        n=int(finite.size),
        mean=float(finite.mean()),
        variance=float(finite.var()),
        median=float(np.median(finite)),
        share_zero=float(np.mean(finite == 0.0)),
        share_nonfinite=float((v.size - finite.size) / total),
    )


def track_frames(rec, track_id: int, first_frame: int | None = None,
                 last_frame: int | None = None) -> tuple[int, np.ndarray]:
    """(agent row, frame indices) of `track_id`'s valid frames with first_frame <= frame_id <=
    last_frame (each bound optional); ValueError naming the track when it or its frames are missing."""
    hits = np.flatnonzero(rec.track_ids == track_id)
    if not hits.size:
        ids = f" (ids {rec.track_ids.min()}..{rec.track_ids.max()})" if rec.track_ids.size else ""
        raise ValueError(f"track_id {track_id} is not in {rec.name}{ids}")
    a = int(hits[0])
    keep = rec.valid[a].copy()
    if first_frame is not None:
        keep &= rec.frame_ids >= first_frame
    if last_frame is not None:
        keep &= rec.frame_ids <= last_frame
    t_idx = np.flatnonzero(keep)
    if not t_idx.size:
        raise ValueError(f"track {track_id} has no frames between {first_frame} and {last_frame}")
    return a, t_idx


RISK_AXIS = f"integrated risk ({METRIC_UNITS['risk']})"
PODAR_AXIS = f"PODAR ({METRIC_UNITS['podar']})"
DEFAULT_HIST_TITLE = "1/TTC and integrated risk per agent-frame"


def plot_track(
    rec: Recording,
    labels: dict[str, np.ndarray],
    track_id: int,
    out: str | Path,
    title: str | None = None,
    first_frame: int | None = None,
    last_frame: int | None = None,
) -> Path:
    """Speed, integrated risk, PODAR, 1/TTC and DRAC of one agent over its track, shared time axis.

    `first_frame` / `last_frame` (frame_ids, inclusive) zoom onto part of the track.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    a, t_idx = track_frames(rec, track_id, first_frame, last_frame)
    time_s = (rec.frame_ids[t_idx] - rec.frame_ids[t_idx[0]]) * rec.dt
    panels = [("speed", np.hypot(rec.vx[a, t_idx], rec.vy[a, t_idx]), "speed (m/s)")]
    if "risk" in labels:
        panels.append(("risk", labels["risk"][a, t_idx], RISK_AXIS))
    if "podar" in labels:
        panels.append(("podar", labels["podar"][a, t_idx], PODAR_AXIS))
    if "ttc" in labels:
        panels.append(("1/TTC", inverse_ttc(labels["ttc"][a, t_idx]), "1/TTC (1/s)"))
    if "drac" in labels:
        panels.append(("DRAC", labels["drac"][a, t_idx], f"DRAC ({METRIC_UNITS['drac']})"))
    fig, axes = plt.subplots(len(panels), 1, sharex=True, figsize=(8, 1.7 * len(panels) + 0.8))
    axes = np.atleast_1d(axes)
    colours = ["0.3", "tab:red", "tab:purple", "tab:blue", "tab:orange"]
    for ax, (name, values, label), colour in zip(axes, panels, colours, strict=False):
        finite = np.where(np.isfinite(values), values, np.nan)
        ax.plot(time_s, finite, color=colour, lw=1.6)
        ax.set_ylabel(label, fontsize=9)
        ax.grid(alpha=0.3)
        if name == "1/TTC" and np.any(np.isinf(values)):
            ax.text(0.01, 0.85, "gaps: boxes overlap (TTC = 0)", transform=ax.transAxes, fontsize=8)
    axes[-1].set_xlabel(f"time (s); frame_id {rec.frame_ids[t_idx[0]]} = 0")
    agent = f"{rec.agent_type[a]} track {track_id}"
    fig.suptitle(title or f"{rec.name}: {agent}", fontsize=11)
    fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=120)
    plt.close(fig)
    return out


def plot_histograms(
    inv_ttc: np.ndarray, risk: np.ndarray, out: str | Path, title: str = "", note: str = ""
) -> Path:
    """Side-by-side histograms of 1/TTC and integrated risk (log counts), with their statistics."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    for ax, values, name, colour in (
        (axes[0], inv_ttc, "1/TTC (1/s)", "tab:blue"),
        (axes[1], risk, RISK_AXIS, "tab:red"),
    ):
        v = np.asarray(values, dtype=np.float64)
        v = v[np.isfinite(v)]
        st = distribution_stats(values)
        if v.size:
            hi = np.quantile(v, 0.999) if np.quantile(v, 0.999) > 0 else max(v.max(), 1e-9)
            ax.hist(np.clip(v, 0, hi), bins=80, range=(0, hi), color=colour, alpha=0.8)
        ax.set_yscale("log")
        ax.set_xlabel(name + " (clipped at the 99.9th percentile)")
        ax.set_ylabel("agent-frames (log scale)")
        ax.grid(alpha=0.3)
        ax.text(
            0.97,
            0.95,
            f"n = {st.n:,}\nmean = {st.mean:.3g}\nvariance = {st.variance:.3g}\n"
            f"median = {st.median:.3g}\nzeros = {100 * st.share_zero:.1f}%",
            transform=ax.transAxes,
            ha="right",
            va="top",
            fontsize=9,
            bbox={"boxstyle": "round", "fc": "white", "ec": "0.7"},
        )
    fig.suptitle(title or DEFAULT_HIST_TITLE, fontsize=11)
    if note:
        fig.text(0.01, 0.01, note, fontsize=8, color="0.35")
    fig.tight_layout(rect=(0, 0.04 if note else 0, 1, 1))
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=120)
    plt.close(fig)
    return out
