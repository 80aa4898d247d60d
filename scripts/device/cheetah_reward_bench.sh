# bash scripts/device/cheetah_reward_bench.sh [SECONDS=575] [MARGIN=120]: the first call of the next GPU session.
# Cheetah SAC on the true reward, the full 500k alone on the card (its curve, and the "500k locomotion
# steps in < 5 min" timing), then the 1-vs-5-seeds SAC table (at most 150 s) and bench_reward --full (float32 against bfloat16
# reward updates: decides whether a bf16 soccer run can bring 1M under 10 min), in what is left.
LIM=${1:-575}; source scripts/device/pre.sh
sac_alone cheetah ${2:-120}
[ $(left) -gt 40 ] && timeout $(( $(left) - 5 > 150 ? 150 : $(left) - 5 )) python3 -m benchmarks.bench_sac --full --settings metaworld --ks 100 2>&1 | tee $OUT/bench_sac.log | tail -n 12
[ $(left) -gt 40 ] && timeout $(( $(left) - 5 )) python3 -m benchmarks.bench_reward --full 2>&1 | tee $OUT/bench_reward.log | tail -n 20
cp runs/benchmarks/*.json $OUT/ 2>/dev/null
finish
