"""Calibrate the physics-risk constants against FLUID conflicts, on training files only.

    python bench/calibrate_risk.py [DATA] [--files-per-scenario 4] [--random 40] [--local 30]

Objective: the oracle ceiling, AUC + AP of the true future integrated risk (max over a window's
agents and future steps, sampled every `--frame-step` frames) against the windows' conflict labels.
Files: `training.splits.calibration_files` (never evaluation 1's test files, never the held-out
scenario of evaluation 2); a seeded subset per scenario is searched and a disjoint subset checks
that the winner holds on files the search did not see. Prints the ceiling of the paper-literal
constants and of the winner on both, and the winner as TOML for `risk_labels/config.py`.
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from risk_labels.config import RiskLabelConfig, load_config
from risk_labels.recordings import find_recording_files, recording_name
from training.risk_calibration import (
    SEARCHED_DRF,
    literal_candidate,
    random_drf,
    sample_recording,
    score_candidates,
    with_drf,
)
from training.splits import calibration_files, scenario_of

DEFAULT_DATA = Path(__file__).resolve().parents[1].parent / "shared/data/interaction/recorded_trackfiles"


def pick_files(data: Path, per_scenario: int, seed: int) -> tuple[list[Path], list[Path]]:
    """(search files, check files): disjoint seeded subsets of the calibration files per scenario."""
    paths = {recording_name(p)[0]: p for p in find_recording_files(data)}
    allowed = calibration_files(paths)
    rng = np.random.default_rng(seed)
    search, check = [], []
    for scen in sorted({scenario_of(n) for n in allowed}):
        files = [n for n in allowed if scenario_of(n) == scen]
        order = rng.permutation(len(files))
        k = min(per_scenario, len(files) // 2)
        search += [paths[files[i]] for i in order[:k]]
        check += [paths[files[i]] for i in order[k:2 * k]]
    return search, check


def describe(c) -> str:
    drf = " ".join(f"{k}={c.drf[k]:.3g}" for k in SEARCHED_DRF)
    return (f"AUC {c.auc:.3f} AP {c.ap:.3f} | {c.aggregation} base={c.base:g} w_a={c.w_a:g} w_r={c.w_r:g} "
            f"sigma_c={c.sigma_c:.3g} | {drf}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("data", nargs="?", type=Path, default=DEFAULT_DATA)
    ap.add_argument("--files-per-scenario", type=int, default=4)
    ap.add_argument("--frame-step", type=int, default=3)
    ap.add_argument("--random", type=int, default=40, help="DRF candidates drawn over the whole range")
    ap.add_argument("--local", type=int, default=30, help="DRF candidates drawn around the best so far")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--config", type=Path, help="TOML of the starting RiskLabelConfig (default: code)")
    ap.add_argument("--one-at-a-time", metavar="SPEC", help="no search: score the configured constants and "
                    "one-at-a-time changes of them on the search files, e.g. 'k=0.25,0.1;gamma_s=0.5'")
    args = ap.parse_args()
    if args.one_at_a_time:
        return one_at_a_time(args)

    base_cfg = load_config(RiskLabelConfig, args.config)
    search_files, check_files = pick_files(args.data, args.files_per_scenario, args.seed)
    print(f"search on {len(search_files)} files, check on {len(check_files)} (training files only)")
    t0 = time.perf_counter()
    search = [sample_recording(p, base_cfg, args.frame_step) for p in tqdm(search_files, desc="sample")]
    check = [sample_recording(p, base_cfg, args.frame_step) for p in tqdm(check_files, desc="sample check")]
    for name, ss in (("search", search), ("check", check)):
        y = np.concatenate([s.labels for s in ss])
        print(f"{name}: {y.size} windows, {y.mean():.2%} positive, "
              f"{sum(s.states.n for s in ss)} agent-frames sampled")
    print(f"sampling took {time.perf_counter() - t0:.0f} s")

    before = literal_candidate(search, base_cfg)
    print("BEFORE (configured constants), search files:", describe(before))
    rng = np.random.default_rng(args.seed)
    best = max(score_candidates(search, base_cfg), key=lambda c: c.objective)
    print("configured DRF, best cost/aggregation:      ", describe(best))
    tried = 0
    with tqdm(total=args.random + args.local, desc="search") as bar:
        while tried < args.random + args.local:
            centre = None if tried < args.random else {**best.drf, "sigma_c": best.sigma_c}
            spread = 0.35 if tried < args.random + args.local // 2 else 0.15
            cfg = with_drf(base_cfg, *random_drf(rng, centre, spread))
            if cfg is None:
                continue
            tried += 1
            top = max(score_candidates(search, cfg), key=lambda c: c.objective)
            if top.objective > best.objective:
                best = top
                tqdm.write(f"[{tried}] new best: {describe(best)}")
            bar.update(1)
    print("AFTER (winner), search files:", describe(best))
    winner_cfg = best.risk_config(base_cfg)
    print("BEFORE, check files:", describe(literal_candidate(check, base_cfg)))
    print("AFTER,  check files:", describe(literal_candidate(check, winner_cfg)))
    print("\n# winner as TOML (RiskLabelConfig overrides)")
    print("[drf]")
    for k in SEARCHED_DRF:
        print(f"{k} = {getattr(winner_cfg.drf, k):.4g}")
    print("[cost]")
    for k in ("C_base", "w_b", "w_a", "w_r", "sigma_c", "aggregation"):
        v = getattr(winner_cfg.cost, k)
        print(f'{k} = "{v}"' if isinstance(v, str) else f"{k} = {v:.4g}")
    print(f"\ntotal {time.perf_counter() - t0:.0f} s")


def one_at_a_time(args) -> None:
    """The configured constants, then each listed DRF/cost constant changed alone (search files)."""
    base = load_config(RiskLabelConfig, args.config)
    search_files, _ = pick_files(args.data, args.files_per_scenario, args.seed)
    samples = [sample_recording(p, base, args.frame_step) for p in tqdm(search_files, desc="sample")]
    print("configured:", describe(literal_candidate(samples, base)))
    for part in args.one_at_a_time.split(";"):
        name, values = part.split("=")
        section = "drf" if hasattr(base.drf, name.strip()) else "cost"
        for v in values.split(","):
            sub = dataclasses.replace(getattr(base, section), **{name.strip(): float(v)})
            cfg = dataclasses.replace(base, **{section: sub})
            print(f"{name.strip()} = {v}:", describe(literal_candidate(samples, cfg)), flush=True)


if __name__ == "__main__":
    main()
