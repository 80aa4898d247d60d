# bash scripts/device/mjx_and_sac_bench.sh [SECONDS]: only the benchmarks (MJX loop, SAC unroll, 1 vs 5 seeds).
LIM=${1:-280}; source scripts/device/pre.sh
mjx_benches $(( LIM * 50 / 100 ))
timeout $(( T00 + LIM - $(date +%s) )) python3 -m benchmarks.bench_sac --full --ks 1 1000 --unroll 1 8 2>&1 | tee $OUT/bench_sac.log | tail -n 25
cp runs/benchmarks/*.json $OUT/ 2>/dev/null
finish
