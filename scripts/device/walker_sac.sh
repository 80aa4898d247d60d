# bash scripts/device/walker_sac.sh [SECONDS=570]: walker SAC on the true reward, 500k steps, CPU backend,
# alone on the card (curve + the "500k locomotion steps in < 5 min" timing), then bench_sac in what is left.
LIM=${1:-570}; source scripts/device/pre.sh
sac_alone walker 25
[ $(left) -gt 40 ] && timeout $(( $(left) - 5 )) python3 -m benchmarks.bench_sac --full --settings metaworld --ks 1 100 1000 --unroll 1 8 2>&1 | tee $OUT/bench_sac.log | tail -n 20
cp runs/benchmarks/*.json $OUT/ 2>/dev/null
finish
