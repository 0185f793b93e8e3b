#!/usr/bin/env bash
# The main job (`make run`): start the grasp service with the shipped checkpoint, run a short
# evaluation against it over HTTP (single-object trials, clutter scenes, AP on a few objects),
# print the summary and where the report is, and stop the service.
# Sizes are chosen to finish in a few minutes on 2 cores; the env vars below scale them up.
# Rerunning resumes: finished trials in $OUT are skipped.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
OUT=${OUT:-runs/demo}
SEED=${SEED:-0}
TRIALS=${TRIALS:-24}
SCENES=${SCENES:-2}
AP_OBJECTS=${AP_OBJECTS:-3}
# AP_DATASET=DIR: take the AP clouds from a built dataset instead of labelling AP_OBJECTS here.
AP_DATASET=${AP_DATASET:-}
WORKERS=${WORKERS:-2}
mkdir -p "$OUT"

PORT=$("$PY" -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')
URL="http://127.0.0.1:$PORT"
echo "starting the grasp service on $URL (log: $OUT/service.log)"
GDN_HOST=127.0.0.1 GDN_PORT=$PORT GDN_TORCH_THREADS=1 GDN_LOG_LEVEL=warning "$PY" -m service >"$OUT/service.log" 2>&1 &
SERVICE_PID=$!
stop_service() {
  if kill -0 "$SERVICE_PID" 2>/dev/null; then
    kill -TERM "$SERVICE_PID" && wait "$SERVICE_PID" || true
    echo "service stopped"
  fi
}
trap stop_service EXIT

EVAL=("$PY" -m evaluator)
COMMON=(--url "$URL" --out "$OUT" --seed "$SEED" --workers "$WORKERS")
# The first command waits for readiness (checkpoint load + warm-up); the others find it ready.
# Progress and errors go to the terminal; each command's interim summary to $OUT/eval.log.
"${EVAL[@]}" single "${COMMON[@]}" --wait-ready 180 --trials "$TRIALS" >"$OUT/eval.log"
"${EVAL[@]}" clutter "${COMMON[@]}" --scenes "$SCENES" >>"$OUT/eval.log"
AP_SOURCE=(--max-objects "$AP_OBJECTS")
if [ -n "$AP_DATASET" ]; then AP_SOURCE=(--dataset "$AP_DATASET"); fi
"${EVAL[@]}" ap "${COMMON[@]}" "${AP_SOURCE[@]}" --views 1 5 20 --points 2048 1024 512 256 >>"$OUT/eval.log"
echo
echo "== summary of $OUT =="
"${EVAL[@]}" report --out "$OUT"
