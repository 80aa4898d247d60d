# Sourced by the recipes in scripts/gpu/. Runs from the repository root with the environment that
# `bash scripts/setup.sh` made (.venv), checks that JAX sees a GPU, and keeps the compiled programs in
# runs/jax_cache so that a rerun or a resume does not compile again.
#   LIMIT=590 bash scripts/gpu/<recipe>.sh ...   stop each run after LIMIT seconds (SIGTERM: the run
#                                                checkpoints and exits 130); the same command resumes it
#   ALLOW_CPU=1 bash scripts/gpu/<recipe>.sh ... run without a GPU (a check of the recipe, slow)
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/../.."
PY=python3; [ -x .venv/bin/python ] && PY=.venv/bin/python
export PYTHONUNBUFFERED=1
if [ "${ALLOW_CPU:-0}" != 1 ]; then
  backend=$("$PY" -c 'import jax; print(jax.default_backend())')
  if [ "$backend" != gpu ]; then
    echo "JAX's backend is '$backend', not gpu: put a CUDA build of jaxlib into the environment" >&2
    echo "(docs/install.md), or set ALLOW_CPU=1 to run on the CPU anyway" >&2
    exit 1
  fi
fi
# run_py ARGS...: python ARGS, under `timeout $LIMIT` when LIMIT is set; exit code 130 (interrupted and
# checkpointed, resume with the same command) and 124 (timeout) are reported, not treated as failures
run_py() {
  local rc=0
  if [ -n "${LIMIT:-}" ]; then timeout "$LIMIT" "$PY" "$@" || rc=$?; else "$PY" "$@" || rc=$?; fi
  case $rc in
    0) ;;
    124|130) echo "stopped (exit $rc) with a checkpoint: run the same command again to resume" ;;
    *) echo "failed (exit $rc): $*" >&2; return $rc ;;
  esac
}
