#!/usr/bin/env bash
# AP against labels beside AP_P, AP by physics (evaluator `ap --physics`: a top-10 grasp is true
# when it holds in PyBullet at its pose and 2 perturbed ones, as a good label must), for one
# checkpoint on dataset folders: starts the service, then one results folder per dataset.
#   DATA="datasets/heldout_v5_wide" bash scripts/physics_ap.sh
#   CHECKPOINT=DIR OUT=runs/physics_ap_old MAX_OBJECTS=60 DATA=datasets/random_urdfs_val_analytic bash scripts/physics_ap.sh
# Reference setting only (5 views, 2048 points, one cloud per object: the model card's clouds).
# Rerunning resumes every folder.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
OUT=${OUT:-runs/physics_ap}
CHECKPOINT=${CHECKPOINT:-model/checkpoints/default}
DATA=${DATA:?name the dataset folders, e.g. DATA=datasets/heldout_v5_wide}
MAX_OBJECTS=${MAX_OBJECTS:-}  # the first N objects only
WORKERS=${WORKERS:-2}
SEED=${SEED:-0}  # model.evaluate's clouds are those of seed 0
mkdir -p "$OUT"

. scripts/service_for_run.sh  # sets URL

for data in $DATA; do
  dir="$OUT/$(basename "$data")"
  "$PY" -m evaluator ap --dataset "$data" --physics --url "$URL" --out "$dir" --seed "$SEED" --workers "$WORKERS" \
    ${MAX_OBJECTS:+--max-objects "$MAX_OBJECTS"} --wait-ready 180 >"$dir.log"
  "$PY" -m evaluator report --out "$dir"
  tail -n 3 "$dir.log"
done
