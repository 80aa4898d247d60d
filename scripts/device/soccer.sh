# bash scripts/device/soccer.sh [SECONDS=560] [BENCH_SECONDS=130]: the speed target's run -- soccer VARP, scripted teacher,
# the full 1M steps, alone on the card, host actor + --async-updates + --async-eval, resumable (run it again on a warm
# machine to go on) -- then, in the time left, bench_end_to_end on soccer with the device actor, the host
# actor and async updates (the same call, so their ratios compare).
LIM=${1:-560}; R=${2:-130}  # R: seconds kept for the benchmark (0: none)
source scripts/device/pre.sh
export XLA_PYTHON_CLIENT_PREALLOCATE=false
memlog $OUT/mem_soccer.txt; M=$!
T0=$(date +%s)
timeout $(( $(left) - R - 8 )) python3 -m experiments.run --task soccer --method varp --async-updates --async-eval --out runs/soccer-varp-s0 --resume > $OUT/soccer_varp.log 2>&1
rc=$?; echo "soccer varp rc $rc wall $(( $(date +%s) - T0 )) s" | tee -a $OUT/soccer_varp.log
if [ $rc -ne 0 ] && [ $rc -ne 124 ] && [ $(left) -gt 250 ]; then  # failed early: the device actor, in sync
  timeout $(( $(left) - R - 8 )) python3 -m experiments.run --task soccer --method varp --host-actor False --out runs/soccer-varp-s0 --resume >> $OUT/soccer_varp.log 2>&1
  echo "soccer varp (device actor) rc $? wall $(( $(date +%s) - T0 )) s" | tee -a $OUT/soccer_varp.log
fi
kill $M; save runs/soccer-varp-s0 soccer_varp
tr '\r' '\n' < $OUT/soccer_varp.log | grep -v "^ *$" | tail -3; tail -n 1 runs/soccer-varp-s0/eval.jsonl
[ $(left) -gt 60 ] && timeout $(( $(left) - 5 )) python3 -m benchmarks.bench_end_to_end --full --tasks soccer --steps 15000 --modes device host async 2>&1 | tee $OUT/bench_e2e.log | tail -n 12
cp runs/benchmarks/*.json $OUT/ 2>/dev/null
finish
