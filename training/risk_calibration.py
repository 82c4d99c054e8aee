"""Search the physics-risk constants against conflicts: the oracle ceiling as the objective.

The ceiling of a risk definition is how well the TRUE future risk (max over a window's agents and
future steps) ranks the windows' FLUID conflict labels (`training.conflicts`). The predictor
imitates that risk, so a definition with a low ceiling caps the learned screener.

Cheap to search because R_i = agg_j C_ij I_ij (`risk_labels.integrated.pair_integrals`): the
field-times-footprint integrals I_ij depend on the DRF constants and sigma_c only, while the cost
weights (w_b C_base, w_a, w_r) and the obstacle aggregation (sum or max) only re-weight them.
So each DRF candidate is integrated once and every cost/aggregation choice is scored from it.
Only scale-free choices are searched: H0 and a common factor of the cost weights multiply R and
never change a ranking.

Run it with `python bench/calibrate_risk.py` (training files only; see `training.splits`).
"""

from __future__ import annotations

import dataclasses
import itertools
from collections.abc import Iterable, Sequence
from pathlib import Path

import numpy as np

from risk_labels.config import RiskLabelConfig
from risk_labels.cost import masses_of
from risk_labels.integrated import aggregate_obstacles, pair_integrals
from risk_labels.recordings import load_recording, states_at_frames
from risk_labels.types import AgentStates
from training.conflicts import ConflictConfig, WindowTracks, label_window
from training.screening_metrics import average_precision, roc_auc

SEARCHED_DRF = ("d_s", "gamma_s", "v0", "k", "s_min", "beta_w", "w0", "k_in", "k_out")
"""DRF constants the search varies (H0 is a pure scale; curvature estimation is not a risk choice)."""

COST_GRID = {
    "base": (0.0, 0.1, 0.3, 1.0, 3.0),  # w_b * C_base
    "w_a": (0.0, 0.1, 0.3, 1.0),
    "w_r": (0.0, 0.25, 0.5, 1.0, 2.0),
    "aggregation": ("sum", "max"),
}
"""Cost weights and obstacle aggregation scored for every DRF candidate (ratios are what matter)."""


@dataclasses.dataclass
class RecordingSample:
    """One recording's sub-sampled frames, flattened, with its windows' labels and state lists."""

    name: str
    states: AgentStates  # valid agents at every `frame_step`-th frame (group = frame index)
    mass: np.ndarray  # (S,) kg, per state
    window_states: np.ndarray  # concatenated state indices of each window's agents x future frames
    window_offsets: np.ndarray  # (W,) start of each window's run in window_states
    labels: np.ndarray  # (W,) bool, FLUID conflict in the window's future


def sample_recording(path: str | Path, cfg: RiskLabelConfig, frame_step: int = 3,
                     conflicts: ConflictConfig | None = None) -> RecordingSample:
    """Windows (as in training) of one recording, their labels, and the states of their futures."""
    from model.features import FeatureConfig
    from risk_labels.drf import curvature_from_track
    from training.windows import windows_from_recording

    rec = load_recording(path)
    fcfg = FeatureConfig()
    dummy = {"risk": np.zeros(rec.valid.shape)}
    windows = windows_from_recording(rec, dummy, fcfg)
    frames = np.arange(0, rec.num_frames, frame_step)
    curvature = curvature_from_track(rec.x, rec.y, rec.psi, rec.valid, cfg.drf)
    states, agent, frame = states_at_frames(rec, frames, curvature)
    index = {(int(a), int(t)): k for k, (a, t) in enumerate(zip(agent.tolist(), frame.tolist(), strict=True))}
    row_of_track = {int(t): a for a, t in enumerate(rec.track_ids.tolist())}
    first_frame = int(rec.frame_ids[0])
    runs, offsets, labels = [], [], []
    total = 0
    for w in windows:
        s = int(w.start_frame) - first_frame
        fut = frames[(frames >= s + fcfg.history) & (frames < s + fcfg.history + fcfg.future)]
        keys = [(row_of_track[int(tid)], int(t)) for tid in w.track_ids.tolist() for t in fut.tolist()]
        members = [index[k] for k in keys if k in index]
        if not members:
            continue
        offsets.append(total)
        runs.append(np.asarray(members, dtype=np.int64))
        total += len(members)
        labels.append(label_window(WindowTracks.from_window(w), conflicts).label)
    return RecordingSample(
        name=rec.name, states=states, mass=masses_of(states.agent_type, cfg.cost),
        window_states=np.concatenate(runs) if runs else np.zeros(0, np.int64),
        window_offsets=np.asarray(offsets, dtype=np.int64), labels=np.asarray(labels, dtype=bool),
    )


@dataclasses.dataclass
class PairTerms:
    """Per-pair quantities of one recording under one DRF candidate (cost weights applied later)."""

    i: np.ndarray  # ego state index
    integral: np.ndarray  # I_ij
    abs_term: np.ndarray  # ln(1 + M_j |v_j|^2 / 2)
    rel_term: np.ndarray  # ln(1 + M_j |v_j - v_i|^2 / 4)


def pair_terms(sample: RecordingSample, cfg: RiskLabelConfig) -> PairTerms:
    st = sample.states
    i, j, integral = pair_integrals(st, cfg)
    vx, vy = np.asarray(st.vx), np.asarray(st.vy)
    m = sample.mass[j]
    abs_term = np.log1p(0.5 * m * (vx[j] ** 2 + vy[j] ** 2))
    rel_term = np.log1p(0.25 * m * ((vx[j] - vx[i]) ** 2 + (vy[j] - vy[i]) ** 2))
    return PairTerms(i=i, integral=integral, abs_term=abs_term, rel_term=rel_term)


def window_oracle(sample: RecordingSample, terms: PairTerms, base: float, w_a: float, w_r: float,
                  aggregation: str) -> np.ndarray:
    """(W,) max over each window's agents and sub-sampled future frames of the true risk."""
    contribution = (base + w_a * terms.abs_term + w_r * terms.rel_term) * terms.integral
    risk = aggregate_obstacles(terms.i, contribution, sample.states.n, aggregation)
    if sample.window_offsets.size == 0:
        return np.zeros(0)
    return np.maximum.reduceat(risk[sample.window_states], sample.window_offsets)


@dataclasses.dataclass(frozen=True)
class Candidate:
    drf: dict[str, float]
    sigma_c: float
    base: float
    w_a: float
    w_r: float
    aggregation: str
    auc: float
    ap: float

    @property
    def objective(self) -> float:
        """What the search maximises: AUC + AP of the oracle (both count; AP rewards the top)."""
        return self.auc + self.ap

    def risk_config(self, template: RiskLabelConfig | None = None) -> RiskLabelConfig:
        """The label config of this candidate (C_base = 1 carries the base weight in w_b)."""
        t = template or RiskLabelConfig()
        drf = dataclasses.replace(t.drf, **self.drf)
        cost = dataclasses.replace(t.cost, C_base=1.0, w_b=self.base, w_a=self.w_a, w_r=self.w_r,
                                   sigma_c=self.sigma_c, aggregation=self.aggregation)
        return dataclasses.replace(t, drf=drf, cost=cost)


def score_candidates(samples: Sequence[RecordingSample], cfg: RiskLabelConfig,
                     grid: dict[str, Iterable] | None = None) -> list[Candidate]:
    """Every cost/aggregation choice of `grid` for the DRF and sigma_c of `cfg`, on `samples`."""
    grid = grid or COST_GRID
    terms = [pair_terms(s, cfg) for s in samples]
    labels = np.concatenate([s.labels for s in samples])
    drf = {k: float(getattr(cfg.drf, k)) for k in SEARCHED_DRF}
    out = []
    for base, w_a, w_r, agg in itertools.product(grid["base"], grid["w_a"], grid["w_r"], grid["aggregation"]):
        if base == 0 and w_a == 0 and w_r == 0:
            continue
        scores = np.concatenate([window_oracle(s, t, base, w_a, w_r, agg)
                                 for s, t in zip(samples, terms, strict=True)])
        out.append(Candidate(drf, float(cfg.cost.sigma_c), float(base), float(w_a), float(w_r), agg,
                             roc_auc(labels, scores), average_precision(labels, scores)))
    return out


def literal_candidate(samples: Sequence[RecordingSample], cfg: RiskLabelConfig) -> Candidate:
    """The oracle of `cfg` exactly as configured (its own cost weights and aggregation)."""
    c = cfg.cost
    grid = {"base": (c.w_b * c.C_base,), "w_a": (c.w_a,), "w_r": (c.w_r,), "aggregation": (c.aggregation,)}
    return score_candidates(samples, cfg, grid)[0]


SEARCH_RANGES: dict[str, tuple[float, float]] = {
    "d_s": (1.0, 8.0), "gamma_s": (0.6, 1.4), "v0": (0.5, 5.0), "k": (0.5, 5.0),
    "s_min": (0.3, 4.0), "beta_w": (0.005, 0.3), "w0": (0.3, 3.0), "k_in": (0.05, 2.0),
    "k_out": (0.2, 4.0), "sigma_c": (0.3, 3.0),
}
"""Bounds of the DRF constants and sigma_c searched (log-uniform draws)."""


def random_drf(rng: np.random.Generator, centre: dict[str, float] | None = None,
               spread: float = 0.35) -> tuple[dict[str, float], float]:
    """A DRF candidate and sigma_c: log-uniform over SEARCH_RANGES, or log-normal around `centre`."""
    out = {}
    for name, (lo, hi) in SEARCH_RANGES.items():
        if centre is None:
            out[name] = float(np.exp(rng.uniform(np.log(lo), np.log(hi))))
        else:
            out[name] = float(np.clip(centre[name] * np.exp(rng.normal(0.0, spread)), lo, hi))
    sigma_c = out.pop("sigma_c")
    return out, sigma_c


def with_drf(cfg: RiskLabelConfig, drf: dict[str, float], sigma_c: float) -> RiskLabelConfig | None:
    """`cfg` with these DRF constants and sigma_c, or None when DRFConfig refuses them."""
    try:
        d = dataclasses.replace(cfg.drf, **drf)
        c = dataclasses.replace(cfg.cost, sigma_c=sigma_c)
    except ValueError:
        return None
    return dataclasses.replace(cfg, drf=d, cost=c)

