"""Grid convergence of the integrated risk on real frames, for the configured constants.

    python bench/grid_convergence.py [DATA] [--every 25] [--config TOML]

Every `--every`-th frame of the first recording of each scenario, all agents. Prints, per
recording, the relative change of R per agent when the lattice step is halved (0.5 -> 0.25 m and
1 -> 0.5 m), over agents whose R is above 1 % of the median non-zero R (below that R is
negligible and its relative change meaningless), and of the total: the table of
docs/RISK_MODEL.md section 4.
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

import numpy as np

from risk_labels.config import RiskLabelConfig, load_config
from risk_labels.drf import curvature_from_track
from risk_labels.integrated import integrated_risk
from risk_labels.recordings import find_recording_files, load_recording, states_at_frames

DEFAULT_DATA = Path(__file__).resolve().parents[1].parent / "shared/data/interaction/recorded_trackfiles"


def with_step(cfg: RiskLabelConfig, step: float) -> RiskLabelConfig:
    return dataclasses.replace(cfg, grid=dataclasses.replace(cfg.grid, step=step))


def changes(states, cfg: RiskLabelConfig, step: float) -> tuple[np.ndarray, float]:
    coarse = integrated_risk(states, with_step(cfg, step))
    fine = integrated_risk(states, with_step(cfg, step / 2))
    big = fine >= 0.01 * np.median(fine[fine > 0]) if np.any(fine > 0) else fine > 0
    rel = np.abs(coarse - fine)[big] / fine[big]
    total = abs(coarse.sum() - fine.sum()) / max(fine.sum(), 1e-300)
    return rel, total


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("data", nargs="?", type=Path, default=DEFAULT_DATA)
    ap.add_argument("--every", type=int, default=25)
    ap.add_argument("--config", type=Path)
    args = ap.parse_args()
    cfg = load_config(RiskLabelConfig, args.config)
    print("| recording | agents | h 1 -> 0.5: p50 / p99 / max | h 0.5 -> 0.25: p50 / p99 / max "
          "| 0.5 -> 0.25 total |")
    print("|---|---|---|---|---|")
    for scenario in sorted(p for p in args.data.iterdir() if p.is_dir()):
        path = find_recording_files(scenario)[0]
        rec = load_recording(path)
        kappa = curvature_from_track(rec.x, rec.y, rec.psi, rec.valid, cfg.drf)
        states, _, _ = states_at_frames(rec, np.arange(0, rec.num_frames, args.every), kappa)
        cells = []
        for step in (1.0, 0.5):
            rel, total = changes(states, cfg, step)
            cells.append(f"{np.median(rel):.1e} / {np.quantile(rel, 0.99):.1e} / {rel.max():.1e}")
        print(f"| {rec.name.replace('DR_USA_', '')} | {states.n} | {cells[0]} | {cells[1]} | {total:.1e} |",
              flush=True)


if __name__ == "__main__":
    main()
