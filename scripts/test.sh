#!/usr/bin/env bash
# One command that runs the checks: ruff, then the fast test suite (slow learning tests are
# deselected by default; run them with `bash scripts/test.sh -m slow`). Extra args go to pytest.
# It prints the 15 slowest tests at the end (CI must stay well inside 90 minutes on 2 cores).
#
# With no args the suite runs in three pytest processes: the files before tests/test_mjx.py, those
# from it to before tests/test_sketch.py, then tests/test_sketch.py and the files after it. In one
# process MuJoCo's offscreen renderer aborts the interpreter in test_sketch.py's first render once the
# ~230 tests before it have run (reproduced on the 2-core CPU machine with EGL; test_sketch.py and the
# files after it pass in a process of their own); and with ~300 tests before tests/test_sketch.py, one
# process also died of a segmentation fault inside XLA's compiler (in tests/test_sac.py, 2026-12-21).
# Fresh processes keep CI meaningful until that is found.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=python3; [ -x .venv/bin/python ] && PY=.venv/bin/python
export PYTHONUNBUFFERED=1 XLA_PYTHON_CLIENT_PREALLOCATE=false
"$PY" -m ruff check .
if [ $# -gt 0 ]; then
  exec "$PY" -m pytest -q -p no:cacheprovider --durations=15 "$@"  # the 15 slowest, to watch CI time
fi
# three processes: the files before tests/test_mjx.py, those from it to before tests/test_sketch.py,
# and tests/test_sketch.py with the files after it
a=(); b=(); c=()
for f in tests/test_*.py; do
  if [[ "$f" < tests/test_mjx.py ]]; then a+=("$f")
  elif [[ "$f" < tests/test_sketch.py ]]; then b+=("$f")
  else c+=("$f"); fi
done
rc=0
for part in a b c; do
  declare -n files="$part"
  "$PY" -m pytest -q -p no:cacheprovider --durations=15 "${files[@]}" || { r=$?; rc=$((rc ? rc : r)); }
done
exit "$rc"
