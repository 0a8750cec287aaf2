#!/usr/bin/env bash
# Rebuild Table 1's models: MTP with M = 5, 1, 2, 3 on the same data and the same recipe, AdamW, peak lr 3e-3,
# warm-up + cosine decay, in two legs (STAGES, default "10 20"):
#   leg 1: 10 epochs, warm-up + cosine from 3e-3 down to 2 % of it;
#   leg 2: resume from leg 1's last.pt with --epochs 20: the schedule is now the 20-epoch cosine, so the learning
#          rate restarts at that schedule's midpoint (1.5e-3) and decays to 2 % again over epochs 11-20.
# Leg 1's checkpoints are the 10-epoch models; the legs are deterministic given the seed.
# A fixed epoch count rather than a wall-clock budget, so a model's training does not depend on what else the
# machine was doing. MODEL_GROUPS (";"-separated) says which models train side by side; the 2 cores are shared out
# evenly within a group (default: M = 5 alone on 2 threads, ~160 samples/s, ~4 min an epoch; then M = 1, 2, 3
# together on 1 thread each, ~70 samples/s each).
# DRIVE_SIDE (default empty): empty trains on the samples as rendered, which is how the shipped Table 1 models
# were trained (they are *served* and evaluated canonicalised: `--drive-side right` for evaluate and export);
# DRIVE_SIDE=right trains canonicalised too (left-hand sites mirrored, model_export.training.train --drive-side).
# ANGLE (default 5): the loss's mode-selection angle, degrees (the paper's 5°, as the Table 1 models were trained;
# the trainer's own default is 180 = best mode by ADE alone).
# Resumable: rerunning continues every run from its last.pt; a finished leg is a no-op.
# Usage: tools/train_table1.sh [DATA_SAMPLES_DIR] [RUNS_DIR]        e.g. tools/train_table1.sh data/default/samples/cpu96 runs/e20
set -euo pipefail
cd "$(dirname "$0")/.."
DATA=${1:-data/default/samples/cpu96}
RUNS=${2:-runs/e20}
LR=${LR:-3e-3}
STAGES=${STAGES:-10 20}
MODEL_GROUPS=${MODEL_GROUPS:-5;1 2 3}
CORES=${CORES:-2}
DRIVE_SIDE=${DRIVE_SIDE:-}
ANGLE=${ANGLE:-5}
PY=${PYTHON:-.venv/bin/python}
mkdir -p "$RUNS"
train() {  # $1 = modes, $2 = threads
  local e
  for e in $STAGES; do
    "$PY" -m model_export.training.train --data "$DATA" --out "$RUNS/m$1" --modes "$1" --epochs "$e" --budget-min 0 \
      --lr "$LR" --angle-threshold "$ANGLE" --threads "$2" --max-val 3000 --no-progress $([ -f "$RUNS/m$1/last.pt" ] && echo --resume) \
      ${DRIVE_SIDE:+--drive-side "$DRIVE_SIDE"} \
      >> "$RUNS/m$1.log" 2>&1
  done
}
IFS=';' read -ra groups <<< "$MODEL_GROUPS"
for group in "${groups[@]}"; do
  read -ra ms <<< "$group"
  threads=$(( CORES / ${#ms[@]} )); [ "$threads" -ge 1 ] || threads=1
  pids=()
  for m in "${ms[@]}"; do train "$m" "$threads" & pids+=($!); done
  for p in "${pids[@]}"; do wait "$p"; done
done
echo "done: $(ls "$RUNS"/m*/best.pt)"
