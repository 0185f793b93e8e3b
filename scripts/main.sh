#!/usr/bin/env bash
# The main job. For now: the geometry benchmark (later issues start the service and evaluate).
set -euo pipefail
PY=${PY:-.venv/bin/python}
"$PY" bench/bench_nms.py
