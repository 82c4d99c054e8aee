"""Training windows: 10 history + 30 future frames cut from a recording, with risk targets.

A window's history is exactly the `Segment` the service would receive, so training and serving
share `model.features.build_features`. Futures stay in the recording's frame (targets are made
per batch by `model.features.build_targets`); `hist_labels` and the future states feed the
screening stage (conflict labels, physics baselines at the last history frame).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from model.features import FeatureConfig, Polyline, Segment, prepare_polylines, scene_origin
from model.maps import MapData
from risk_labels.conflict_rule import ConflictConfig, ConflictResult, WindowTracks, label_window
from risk_labels.pipeline import METRIC_NAMES
from risk_labels.types import Recording

LABEL_METRICS: tuple[str, ...] = METRIC_NAMES
"""Label columns a window keeps at its last history frame (those present in the labels dict):
every `riskscreen label` metric, in its canonical order."""


@dataclasses.dataclass
class Window:
    """One training / screening window; agent axis N in the segment's order."""

    recording: str  # Recording.name
    scenario: str
    start_frame: int  # frame id of the first history frame
    segment: Segment  # the history (H frames) and the cropped map
    track_ids: np.ndarray  # (N,) int64
    future_xy: np.ndarray  # (N, F, 2) float64, input frame, 0 where not valid
    future_valid: np.ndarray  # (N, F) bool
    future_risk: np.ndarray  # (N, F) float64, integrated risk (label units), NaN where unknown
    future_psi: np.ndarray  # (N, F) float64, rad
    future_vx: np.ndarray  # (N, F) float64, m/s
    future_vy: np.ndarray  # (N, F) float64, m/s
    length: np.ndarray  # (N,) m
    width: np.ndarray  # (N,) m
    hist_labels: dict[str, np.ndarray]  # metric -> (N,) label at the last history frame (NaN = none)
    conflict: ConflictResult | None = None  # FLUID label under the default ConflictConfig (cut time)

    @property
    def num_agents(self) -> int:
        return int(self.track_ids.shape[0])

    def conflict_result(self, cfg: ConflictConfig | None = None) -> ConflictResult:
        """The window's conflict label: the stored one for the default rule, else computed."""
        if self.conflict is not None and (cfg is None or cfg == ConflictConfig()):
            return self.conflict
        result = label_window(WindowTracks.from_window(self), cfg)
        if cfg is None or cfg == ConflictConfig():
            self.conflict = result
        return result

    def conflict_agents(self) -> np.ndarray:
        """(N,) bool: agents in some conflicting pair of the window's future (conflict-head target)."""
        mask = np.zeros(self.num_agents, dtype=bool)
        mask[list(self.conflict_result().agents)] = True
        return mask


def window_starts(num_frames: int, cfg: FeatureConfig) -> np.ndarray:
    """Frame indices where windows start: every `window_stride` frames, full H + F inside the recording."""
    span = cfg.history + cfg.future
    if num_frames < span:
        return np.zeros(0, dtype=np.int64)
    return np.arange(0, num_frames - span + 1, cfg.window_stride, dtype=np.int64)


def select_agents(x: np.ndarray, y: np.ndarray, present: np.ndarray, max_agents: int) -> np.ndarray:
    """Indices (ascending) of the agents present at the last history frame; when more than
    `max_agents`, the ones nearest to the centroid of all present agents (ties: lower index)."""
    idx = np.flatnonzero(present)
    if idx.size <= max_agents:
        return idx
    cx, cy = x[idx].mean(), y[idx].mean()
    d = np.hypot(x[idx] - cx, y[idx] - cy)
    return np.sort(idx[np.argsort(d, kind="stable")[:max_agents]])


def _check_labels(rec: Recording, labels: dict[str, np.ndarray]) -> None:
    if "risk" not in labels:
        raise ValueError(f"{rec.name}: labels lack the 'risk' metric (have {sorted(labels)})")
    for k, v in labels.items():
        if np.shape(v) != (rec.num_agents, rec.num_frames):
            raise ValueError(f"{rec.name}: labels[{k!r}] has shape {np.shape(v)}, expected {rec.x.shape}")


def windows_from_recording(
    rec: Recording,
    labels: dict[str, np.ndarray],
    feature_cfg: FeatureConfig,
    map_data: MapData | None = None,
) -> list[Window]:
    """Cut `rec` into windows (see `window_starts`); agents = present at the last history frame
    (`select_agents`), partial histories masked; map polylines prepared exactly as
    `build_features` does (`prepare_polylines` around the same scene origin), so stored windows
    stay small. Windows with no agent present are skipped."""
    _check_labels(rec, labels)
    h, f = feature_cfg.history, feature_cfg.future
    out: list[Window] = []
    for s in window_starts(rec.num_frames, feature_cfg):
        last = s + h - 1
        present = rec.valid[:, last]
        if not present.any():
            continue
        ag = select_agents(rec.x[:, last], rec.y[:, last], present, feature_cfg.max_agents)
        hs, fs = slice(s, s + h), slice(last + 1, last + 1 + f)
        hv = rec.valid[ag, hs]
        fv = rec.valid[ag, fs]

        def take(a: np.ndarray, sl: slice, mask: np.ndarray, ag=ag) -> np.ndarray:
            return np.where(mask, a[ag, sl], 0.0)

        last_xy = np.stack([rec.x[ag, last], rec.y[ag, last]], axis=-1)
        origin = scene_origin(last_xy[:, 0], last_xy[:, 1], np.ones(ag.size, dtype=bool))
        polylines: list[Polyline] = (
            [] if map_data is None else prepare_polylines(map_data.polylines, origin, last_xy, feature_cfg)
        )
        seg = Segment(
            id=f"{rec.name}@{int(rec.frame_ids[s])}",
            dt=float(rec.dt),
            agent_ids=[str(t) for t in rec.track_ids[ag]],
            agent_types=[str(t) for t in rec.agent_type[ag]],
            length=rec.length[ag].astype(np.float64),
            width=rec.width[ag].astype(np.float64),
            x=take(rec.x, hs, hv),
            y=take(rec.y, hs, hv),
            vx=take(rec.vx, hs, hv),
            vy=take(rec.vy, hs, hv),
            heading=take(rec.psi, hs, hv),
            valid=hv.copy(),
            polylines=polylines,
        )
        risk = np.asarray(labels["risk"], dtype=np.float64)[ag, fs]
        win = Window(
            recording=rec.name,
            scenario=rec.scenario,
            start_frame=int(rec.frame_ids[s]),
            segment=seg,
            track_ids=rec.track_ids[ag].astype(np.int64),
            future_xy=np.stack([take(rec.x, fs, fv), take(rec.y, fs, fv)], axis=-1),
            future_valid=fv.copy(),
            future_risk=np.where(fv, risk, np.nan),
            future_psi=take(rec.psi, fs, fv),
            future_vx=take(rec.vx, fs, fv),
            future_vy=take(rec.vy, fs, fv),
            length=seg.length.copy(),
            width=seg.width.copy(),
            hist_labels={
                m: np.asarray(labels[m], dtype=np.float64)[ag, last].copy()
                for m in LABEL_METRICS
                if m in labels
            },
        )
        win.conflict_result()
        out.append(win)
    return out
