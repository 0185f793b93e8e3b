#!/usr/bin/env bash
# The headline grasp-success figures (README "Headline figures"): start the service with a
# checkpoint, then single-object trials and clutter scenes on three object sets, each into its own
# results folder: the validation split of random_urdfs, the public held-out set (pybullet_data's
# named meshes, never trained on) and the validation part of the generated household shapes.
# The paper's protocol is 3,000 single-object attempts and 50+ clutter scenes; the defaults are
# smaller so that a run fits an afternoon on 2 cores. Rerunning resumes every folder.
#   TRIALS=3000 SCENES=50 bash scripts/headline.sh
# TASKS picks single, clutter or both; choosing between checkpoints on more clutter scenes than the
# headline's (README "Headline figures"), e.g. for SEED in 11 12 13:
#   TASKS=clutter SETS=val SCENES=50 SEED=$SEED OUT=runs/cand/seed$SEED CHECKPOINT=DIR bash scripts/headline.sh
# EVAL_FLAGS adds flags to every evaluator run, e.g. EVAL_FLAGS=--no-camera-position asks as protocol 5 did
# (docs/results-history.md).
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
OUT=${OUT:-runs/headline}
CHECKPOINT=${CHECKPOINT:-model/checkpoints/default}
SEED=${SEED:-11}
TRIALS=${TRIALS:-120}
HELDOUT_TRIALS=${HELDOUT_TRIALS:-70}
SCENES=${SCENES:-10}
WORKERS=${WORKERS:-2}
SETS=${SETS:-"val heldout household"}
TASKS=${TASKS:-"single clutter"}
read -r -a eval_flags <<<"${EVAL_FLAGS:-}"
mkdir -p "$OUT"

. scripts/service_for_run.sh  # sets URL

for set in $SETS; do
  case $set in
    val) objects=(); trials=$TRIALS ;;                       # the default: random_urdfs' validation split
    heldout) objects=(--objects heldout); trials=$HELDOUT_TRIALS ;;
    household) objects=(--objects household); trials=$TRIALS ;;
    *) echo "unknown set $set (val, heldout, household)" >&2; exit 2 ;;
  esac
  dir="$OUT/$set"
  common=(--url "$URL" --out "$dir" --seed "$SEED" --workers "$WORKERS" "${objects[@]}" "${eval_flags[@]}")
  : >"$dir.log"
  for task in $TASKS; do
    case $task in
      single) count=(--trials "$trials") ;;
      clutter) count=(--scenes "$SCENES") ;;
      *) echo "unknown task $task (single, clutter)" >&2; exit 2 ;;
    esac
    "$PY" -m evaluator "$task" "${common[@]}" --wait-ready 180 "${count[@]}" >>"$dir.log"
  done
  echo "== $set: $dir/report.html =="
  "$PY" -m evaluator report --out "$dir"
done
