#!/usr/bin/env bash
# Rebuild Table 1's models: MTP with M = 5, 1, 3, 2 on the same data and the same recipe: AdamW, peak lr 3e-3,
# warm-up + cosine decay over a fixed number of epochs (deterministic given the seed; a fixed epoch count rather
# than a wall-clock budget, so a model's training does not depend on what else the machine was doing).
# Runs two trainings at a time with one thread each (both cores busy: ~108 samples/s each on the 2-core
# machine, 216 together, against ~160 for one run on two threads), M=5 and M=1 first.
# Resumable: rerunning continues every run from its last.pt.
# Usage: tools/train_table1.sh [DATA_SAMPLES_DIR] [EPOCHS] [RUNS_DIR]
set -euo pipefail
cd "$(dirname "$0")/.."
DATA=${1:-data/default/samples/cpu96}
EPOCHS=${2:-10}
RUNS=${3:-runs}
LR=${LR:-3e-3}
PY=${PYTHON:-.venv/bin/python}
mkdir -p "$RUNS"
train() {  # $1 = modes
  "$PY" -m model_export.train --data "$DATA" --out "$RUNS/m$1" --modes "$1" --epochs "$EPOCHS" --budget-min 0 \
    --lr "$LR" --threads 1 --max-val 3000 --no-progress $([ -f "$RUNS/m$1/last.pt" ] && echo --resume) >> "$RUNS/m$1.log" 2>&1
}
for pair in "5 1" "3 2"; do
  set -- $pair
  train "$1" & a=$!
  train "$2" & b=$!
  wait $a; wait $b
done
echo "done: $(ls "$RUNS"/m*/best.pt)"
