#!/usr/bin/env bash
# Runs the test suite. pytest exits 5 when it collects nothing; that is reported, not hidden.
set -uo pipefail
PY=${PY:-.venv/bin/python}
"$PY" -m pytest "$@"
rc=$?
if [ $rc -eq 5 ]; then
  echo "pytest collected no tests (exit 5): treating as failure, a suite must run something" >&2
  exit 1
fi
exit $rc
