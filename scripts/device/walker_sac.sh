# walker SAC on the true reward, 500k steps, CPU backend, alone on the card (curve + timing), then bench_sac.
source scripts/device/pre.sh
memlog $OUT/mem_walker.txt; M=$!
T0=$(date +%s)
timeout 465 python3 -m experiments.run --task walker --method sac --out runs/walker-sac-s0 --resume > $OUT/walker.log 2>&1
echo "walker rc $? wall $(( $(date +%s) - T0 )) s" | tee -a $OUT/walker.log
kill $M; save runs/walker-sac-s0 walker
tail -c 600 $OUT/walker.log; tail -2 runs/walker-sac-s0/eval.jsonl
timeout 105 python3 -m benchmarks.bench_sac --full --unroll 1 8 2>&1 | tee $OUT/bench_sac.log | tail -30
cp runs/benchmarks/*.json $OUT/ 2>/dev/null
kill $(jobs -p) 2>/dev/null; true
