#!/usr/bin/env bash
# The benchmarks at their real sizes, in three steps: every script of benchmarks/ (--full), the MJX
# loop at 512 walkers for three solver settings (Newton / line-search iterations 10/8, 4/8, 10/20),
# and the ways of acting and updating (device actor, host actor, --async-updates) on soccer at the full
# preset. Resumable: a step whose JSON is already in DEST is skipped (delete it to time it again).
# JSON: DEST/all.json (+ one per script), runs/benchmarks/bench_mjx_solver.json, DEST/modes/.
#   bash scripts/gpu/bench.sh [DEST=runs/benchmarks]
source "$(dirname "$0")/common.sh"
DEST=${1:-runs/benchmarks}
export XLA_PYTHON_CLIENT_PREALLOCATE=false
[ -f "$DEST/all.json" ] || run_py -m benchmarks.all --full --out "$DEST"
[ -f runs/benchmarks/bench_mjx_solver.json ] ||
  run_py -m benchmarks.bench_mjx --full --tasks walker --envs 512 --solver 10/8 4/8 10/20 --name bench_mjx_solver
[ -f "$DEST/modes/bench_end_to_end.json" ] ||
  run_py -m benchmarks.bench_end_to_end --full --tasks soccer --steps 15000 --modes device host async \
    --out "$DEST/modes"
