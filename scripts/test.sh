#!/usr/bin/env bash
# One command that runs the checks: ruff, then the fast test suite (slow learning tests are
# deselected by default; run them with `bash scripts/test.sh -m slow`). Extra args go to pytest.
# It prints the 15 slowest tests at the end (CI must stay well inside 90 minutes on 2 cores).
#
# With no args the suite runs in four pytest processes: a, the files before tests/test_mjx.py; b,
# those from it to tests/test_pipeline.py; b2, those after it and before tests/test_sketch.py; c,
# tests/test_sketch.py and the files after it. In one process MuJoCo's offscreen renderer aborts the
# interpreter in test_sketch.py's first render once the ~230 tests before it have run (reproduced on
# the 2-core CPU machine with EGL; test_sketch.py and the files after it pass in a process of their
# own); and with ~300 tests before tests/test_sketch.py, one process also died of a segmentation fault
# inside XLA's compiler (in tests/test_sac.py, 2026-12-21). Fresh processes keep CI meaningful until
# that is found.
#
# Part b (MJX, the --seeds runs and the pipeline's subprocess runs: mostly XLA compiling big programs
# on one thread) runs beside the others, which run one after the other (a, b2, c); its output is
# printed when it ends. On a 2-core CPU that keeps the suite well inside CI's 90 minutes (run in
# sequence it grew past them). Each part has its own pytest temporary directory.
# VARP_TESTS_SEQUENTIAL=1 runs the parts one by one.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=python3; [ -x .venv/bin/python ] && PY=.venv/bin/python
export PYTHONUNBUFFERED=1 XLA_PYTHON_CLIENT_PREALLOCATE=false
"$PY" -m ruff check .
if [ $# -gt 0 ]; then
  exec "$PY" -m pytest -q -p no:cacheprovider --durations=15 "$@"  # the 15 slowest, to watch CI time
fi
# the four parts (see above)
a=(); b=(); b2=(); c=()
for f in tests/test_*.py; do
  if [[ "$f" < tests/test_mjx.py ]]; then a+=("$f")
  elif [[ ! "$f" > tests/test_pipeline.py ]]; then b+=("$f")
  elif [[ "$f" < tests/test_sketch.py ]]; then b2+=("$f")
  else c+=("$f"); fi
done
tmp=$(mktemp -d "${TMPDIR:-/tmp}/varp-tests.XXXXXX")
part() {  # part NAME FILES...: one pytest process with its own temporary directory
  local name=$1; shift
  "$PY" -m pytest -q -p no:cacheprovider --durations=15 --basetemp="$tmp/$name" "$@"
}
rc=0
in_turn() {  # in_turn NAME...: the parts one after the other; rc keeps the first failure's code
  local name
  for name in "$@"; do
    declare -n files="$name"
    part "$name" "${files[@]}" || { r=$?; rc=$((rc ? rc : r)); }
  done
}
if [ "${VARP_TESTS_SEQUENTIAL:-0}" = 1 ]; then
  in_turn a b b2 c
  rm -rf "$tmp"
  exit "$rc"
fi
t0=$SECONDS
part b "${b[@]}" > "$tmp/b.log" 2>&1 &
pid_b=$!
trap 'kill "$pid_b" 2>/dev/null || true' EXIT
in_turn a b2 c
echo "[test.sh] parts a, b2 and c done after $((SECONDS - t0)) s; waiting for part b (tests/test_mjx.py .. tests/test_pipeline.py)"
wait "$pid_b" || { r=$?; rc=$((rc ? rc : r)); }
trap - EXIT
echo "[test.sh] part b (tests/test_mjx.py .. tests/test_pipeline.py), done after $((SECONDS - t0)) s:"
cat "$tmp/b.log"
rm -rf "$tmp"
exit "$rc"
