"""Train / dev / test splits by recording FILE, for both evaluations of the screening protocol.

- Evaluation 1 (held-out recordings): test = `split_by_recording(all, test_fraction, seed)`'s
  validation files (stratified per scenario; the same 21 files as the first screening report).
- Evaluation 2 (an unseen location): test = every file of `holdout_scenario`; nothing of that
  scenario folder enters training, model selection, the fused-score fit or the risk calibration.

In both, `dev` is drawn the same way from what is left (seed + 1): it picks the checkpoint and
fits the fused scenario score, so the reported test files never tune anything.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Iterable
from pathlib import Path

from training.cache import recording_file, split_by_recording

TEST_FRACTION = 0.15  # of each scenario's files, evaluation 1's test set
DEV_FRACTION = 0.15  # of each scenario's remaining files: checkpoint choice and score fusion
SPLIT_SEED = 0


def scenario_of(name: str) -> str:
    """Scenario folder of a recording name `<scenario>/<stem>[/case_<id>]`."""
    return name.split("/")[0]


@dataclasses.dataclass(frozen=True)
class Split:
    """Recording names per role; `holdout_scenario` is None for evaluation 1."""

    train: list[str]
    dev: list[str]
    test: list[str]
    holdout_scenario: str | None = None

    def as_dict(self) -> dict:
        # "val" is what `screen --split` and `evaluate --split` read: the reported test files
        return {"train": self.train, "dev": self.dev, "val": self.test, "test": self.test,
                "holdout_scenario": self.holdout_scenario}

    def write(self, path: str | Path) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(self.as_dict(), indent=1))
        return path


def make_split(names: Iterable[str], holdout_scenario: str | None = None, *,
               test_fraction: float = TEST_FRACTION, dev_fraction: float = DEV_FRACTION,
               seed: int = SPLIT_SEED) -> Split:
    """The split of one evaluation (see the module docstring); deterministic."""
    names = sorted(set(names))
    if holdout_scenario is not None:
        test = [n for n in names if scenario_of(n) == holdout_scenario]
        if not test:
            known = ", ".join(sorted({scenario_of(n) for n in names}))
            raise ValueError(f"holdout scenario {holdout_scenario!r} has no recordings (known: {known})")
        rest = [n for n in names if scenario_of(n) != holdout_scenario]
    else:
        rest, test = split_by_recording(names, test_fraction, seed=seed)
    train, dev = split_by_recording(rest, dev_fraction, seed=seed + 1)
    return Split(train=train, dev=dev, test=test, holdout_scenario=holdout_scenario)


def calibration_files(names: Iterable[str], holdout_scenarios: Iterable[str] = ("DR_USA_Roundabout_FT",),
                      *, test_fraction: float = TEST_FRACTION, seed: int = SPLIT_SEED) -> list[str]:
    """Recording files that are training material in every evaluation: not evaluation 1's test
    files and not in any held-out scenario (the physics-risk constants are searched on these)."""
    names = sorted(set(names))
    _, test = split_by_recording(names, test_fraction, seed=seed)
    banned = {recording_file(n) for n in test}
    skip = set(holdout_scenarios)
    return sorted({recording_file(n) for n in names
                   if recording_file(n) not in banned and scenario_of(n) not in skip})
