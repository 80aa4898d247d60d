#!/usr/bin/env bash
# One command that runs the checks: ruff, then the fast test suite (slow learning tests are
# deselected by default; run them with `bash scripts/test.sh -m slow`). Extra args go to pytest.
# It prints the 15 slowest tests at the end (CI must stay well inside 90 minutes on 2 cores).
set -euo pipefail
cd "$(dirname "$0")/.."
PY=python3; [ -x .venv/bin/python ] && PY=.venv/bin/python
export PYTHONUNBUFFERED=1 XLA_PYTHON_CLIENT_PREALLOCATE=false
"$PY" -m ruff check .
"$PY" -m pytest -q -p no:cacheprovider --durations=15 "$@"  # the 15 slowest, to watch CI time
