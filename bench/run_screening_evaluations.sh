#!/usr/bin/env bash
# The two screening evaluations of docs/SCREENING.md, end to end, from trained runs:
#   runs/full        evaluation 1 (held-out recording files), the bundled model
#   runs/noattn      the same split, --no-risk-attention      (ablation)
#   runs/noconflict  the same split, --no-conflict-head       (ablation)
#   runs/full_ft     evaluation 2, --holdout-scenario DR_USA_Roundabout_FT (unseen location)
# trained with (same budget each, 4 at once on 2 cores):
#   riskscreen train --cache-dir .cache/windows --out runs/NAME --preset small --epochs 4 \
#       --max-minutes 95 --num-threads 1 --set lr=1e-3 [--no-risk-attention | --no-conflict-head |
#       --holdout-scenario DR_USA_Roundabout_FT]
# Each model is exported with its fused score fitted on its run's dev files (never the test files),
# evaluated on the test files (minJointADE/FDE, risk and conflict-head metrics), then screened.
set -euo pipefail
cd "$(dirname "$0")/.."
RS=${RS:-.venv/bin/riskscreen}
DATA=${DATA:-../shared/data/interaction/recorded_trackfiles}
CACHE=${CACHE:-.cache/windows}
OUT=${OUT:-out/evaluations}
mkdir -p "$OUT"

for run in full noattn noconflict full_ft; do
    [ -f "runs/$run/best.pt" ] || { echo "missing runs/$run/best.pt" >&2; exit 2; }
    [ -f "runs/$run/model.onnx" ] || "$RS" export "runs/$run/best.pt" --out "runs/$run/model.onnx" \
        --fit-split "runs/$run/split.json" --cache-dir "$CACHE"
done

# evaluation 1: held-out recording files, with both ablations as extra columns
"$RS" screen "$DATA" --split runs/full/split.json --model runs/full/model.onnx \
    --no-attn-model runs/noattn/model.onnx --no-conflict-model runs/noconflict/model.onnx \
    --cache-dir "$CACHE" -j 2 --out "$OUT/eval1_ranked.parquet" \
    --report docs/screening/eval1
# evaluation 2: the unseen location, screened by the model that never saw it
"$RS" screen "$DATA/DR_USA_Roundabout_FT" --split runs/full_ft/split.json --model runs/full_ft/model.onnx \
    --cache-dir "$CACHE" -j 2 --out "$OUT/eval2_ranked.parquet" --report docs/screening/eval2

# trajectory and risk metrics of every model on its test files
for run in full full_ft noattn noconflict; do
    [ -f "$OUT/$run.csv" ] || "$RS" evaluate --onnx "runs/$run/model.onnx" --cache-dir "$CACHE" \
        --split "runs/$run/split.json" --out "$OUT/$run" --num-threads 2  # writes $run.csv and .md
done

# docs/screening/report.md: both reports in one file (figures stay in eval1/ and eval2/)
.venv/bin/python - <<'PY'
from pathlib import Path

root = Path("docs/screening")
parts = ["# Screening report: both evaluations", "",
         "Made by `bench/run_screening_evaluations.sh` (commands and training runs listed there; protocol",
         "in docs/SCREENING.md). Every number is on recording files the model never saw: evaluation 1",
         "on held-out files of the five locations, evaluation 2 on a location left out of training.", ""]
for name, title in (("eval1", "Evaluation 1: held-out recording files"),
                    ("eval2", "Evaluation 2: an unseen location (DR_USA_Roundabout_FT)")):
    text = (root / name / "report.md").read_text().splitlines()
    body = [line.replace("](", f"]({name}/") if line.startswith("![") else line for line in text[1:]]
    body = ["#" + line if line.startswith("#") else line for line in body]
    parts += [f"## {title}", "", *body, ""]
(root / "report.md").write_text("\n".join(parts))
print("wrote", root / "report.md")
PY
