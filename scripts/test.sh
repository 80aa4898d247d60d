#!/usr/bin/env bash
# One command that runs the checks: ruff, then the fast test suite (slow learning tests are
# deselected by default; run them with `bash scripts/test.sh -m slow`). Extra args go to pytest.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=python3; [ -x .venv/bin/python ] && PY=.venv/bin/python
export PYTHONUNBUFFERED=1 XLA_PYTHON_CLIENT_PREALLOCATE=false
"$PY" -m ruff check .
"$PY" -m pytest -q -p no:cacheprovider "$@"
