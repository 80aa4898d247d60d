#!/usr/bin/env bash
# The paper's soccer experiment at full length: VARP (scripted teacher without a VLM key), the full 1M
# steps, with the host actor, --async-updates and --async-eval. Resumable: run the same command again
# to continue a stopped run. Results: runs/soccer-varp-s<SEED>/ (plot with python -m experiments.plot).
#   bash scripts/gpu/soccer_1m.sh [SEED] [extra experiments.run flags, e.g. --method pebble --out DIR]
source "$(dirname "$0")/common.sh"
SEED=${1:-0}; shift || true
run_py -m experiments.run --task soccer --method varp --async-updates --async-eval --seed "$SEED" \
  --out "runs/soccer-varp-s$SEED" --resume "$@"
