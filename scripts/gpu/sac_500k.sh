#!/usr/bin/env bash
# SAC on the true reward at the task's preset for 500k steps: the learning check of the inner RL loop
# (walker and cheetah: 16 envs, utd 1, 2x1024 nets; drawer-open: 3x256). Resumable.
# Results: runs/<task>-sac-s<SEED>/.
#   bash scripts/gpu/sac_500k.sh [TASK=walker] [SEED=0] [extra experiments.run flags]
source "$(dirname "$0")/common.sh"
TASK=${1:-walker}; SEED=${2:-0}; shift $(( $# < 2 ? $# : 2 ))
run_py -m experiments.run --task "$TASK" --method sac --steps 500000 --seed "$SEED" \
  --out "runs/$TASK-sac-s$SEED" --resume "$@"
