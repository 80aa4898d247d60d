#!/usr/bin/env bash
# The 1M-step walker-walk VARP run with the whole loop in MJX on the GPU: 512 environments (so one batch
# of whole 1,000-step episodes ends, at 512k), evaluations in dm_control on the host beside the loop
# (--async-eval), scripted teacher. Resumable: run the same command again to continue.
# Results: runs/walker-mjx512-varp-s<SEED>/ (summary.json wall_s is the run's own clock).
#   bash scripts/gpu/mjx_walker_1m.sh [SEED] [extra experiments.run flags]
source "$(dirname "$0")/common.sh"
SEED=${1:-0}; shift || true
run_py -m experiments.run --task walker --backend mjx --num-envs 512 --async-eval --steps 1000000 \
  --log-every 10000 --seed "$SEED" --out "runs/walker-mjx512-varp-s$SEED" --resume "$@"
