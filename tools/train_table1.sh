#!/usr/bin/env bash
# Rebuild Table 1's models: MTP with M = 5, 1, 3, 2 on the same data, recipe and wall-clock budget.
# Runs two trainings at a time with one thread each (both cores busy, equal share), M=5 and M=1
# first. Usage: tools/train_table1.sh [DATA_SAMPLES_DIR] [BUDGET_MIN] [RUNS_DIR]
set -euo pipefail
cd "$(dirname "$0")/.."
DATA=${1:-data/default/samples/cpu96}
BUDGET=${2:-45}
RUNS=${3:-runs}
PY=${PYTHON:-.venv/bin/python}
mkdir -p "$RUNS"
train() {  # $1 = modes
  "$PY" -m model_export.train --data "$DATA" --out "$RUNS/m$1" --modes "$1" --budget-min "$BUDGET" \
    --lr 1e-3 --threads 1 --max-val 3000 --no-progress $([ -f "$RUNS/m$1/last.pt" ] && echo --resume) > "$RUNS/m$1.log" 2>&1
}
for pair in "5 1" "3 2"; do
  set -- $pair
  train "$1" & a=$!
  train "$2" & b=$!
  wait $a; wait $b
done
echo "done: $(ls "$RUNS"/m*/best.pt)"
