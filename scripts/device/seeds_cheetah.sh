# bash scripts/device/seeds_cheetah.sh [SECONDS=560]: for one call of about 9 minutes. The 1-vs-5-seeds SAC
# table at MetaWorld sizes first (at most 80 s: #8's last figure), then cheetah SAC on the true reward
# alone on the card (its preset's 500k, #4's last curve) in what is left.
LIM=${1:-560}; source scripts/device/pre.sh
timeout 80 python3 -m benchmarks.bench_sac --full --settings metaworld --ks 100 2>&1 | tee $OUT/bench_sac.log | tail -n 12
cp runs/benchmarks/*.json $OUT/ 2>/dev/null
sac_alone cheetah 8
finish
