# bash scripts/device/mjx_and_sac_bench.sh [SECONDS]: only the benchmarks (MJX loop, SAC unroll, 1 vs 5 seeds).
T00=$(date +%s); source scripts/device/pre.sh
LIM=${1:-280}
cat $OUT/gpu.txt
export XLA_PYTHON_CLIENT_PREALLOCATE=false
T0=$(date +%s)
for t in walker cheetah; do for b in 1024 4096; do
  timeout $(( LIM * 50 / 100 )) python3 -m benchmarks.bench_mjx --tasks $t --envs $b --lock /tmp/bench.lock --name bench_mjx_${t}_$b > $OUT/bench_mjx_${t}_$b.log 2>&1 & P="$P $!"
done; done
wait $P; P=""; echo "benches wall $(( $(date +%s) - T0 )) s"
for f in $OUT/bench_mjx_*.log; do tail -3 $f; done
cp runs/benchmarks/*.json $OUT/ 2>/dev/null
timeout $(( T00 + LIM - $(date +%s) )) python3 -m benchmarks.bench_sac --full --ks 1 1000 --unroll 1 8 2>&1 | tee $OUT/bench_sac.log | tail -25
cp runs/benchmarks/*.json $OUT/ 2>/dev/null
kill $(jobs -p) 2>/dev/null; true
