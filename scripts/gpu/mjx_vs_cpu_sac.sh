#!/usr/bin/env bash
# SAC on the true walker-walk reward for 500k steps at the same settings (128 envs, utd 1/16) in the
# CPU backend and in MJX, side by side on one GPU (both timings are then shared-card times).
# Resumable. Results: runs/walker-cpu128-sac-s<SEED>/ and runs/walker-mjx-sac-s<SEED>/; compare with
#   python -m experiments.plot runs/walker-cpu128-sac-s0 runs/walker-mjx-sac-s0 --out plots
#   bash scripts/gpu/mjx_vs_cpu_sac.sh [SEED=0]
source "$(dirname "$0")/common.sh"
SEED=${1:-0}
export XLA_PYTHON_CLIENT_PREALLOCATE=false  # two JAX processes share the card
run_py -m experiments.run --task walker --method sac --steps 500000 --num-envs 128 --utd 0.0625 \
  --seed "$SEED" --out "runs/walker-cpu128-sac-s$SEED" --resume &
cpu=$!
run_py -m experiments.run --task walker --backend mjx --async-eval --method sac --steps 500000 \
  --seed "$SEED" --out "runs/walker-mjx-sac-s$SEED" --resume &
mjx=$!
rc=0; wait "$cpu" || rc=$?; wait "$mjx" || rc=$?
exit $rc
