# bash scripts/device/cheetah_reward_bench.sh [SECONDS=575]: the first call of the next GPU session.
# Cheetah SAC on the true reward, the full 500k alone on the card (its curve, and the "500k locomotion
# steps in < 5 min" timing), then bench_reward --full (float32 against bfloat16 reward updates: decides
# whether a bf16 soccer run can bring 1M under 10 min) and the 1-vs-5-seeds SAC table, in what is left.
LIM=${1:-575}; source scripts/device/pre.sh
memlog $OUT/mem_cheetah.txt; M=$!
T0=$(date +%s)
timeout $(( $(left) - 150 )) python3 -m experiments.run --task cheetah --method sac --out runs/cheetah-sac-s0 --resume > $OUT/cheetah.log 2>&1
echo "cheetah rc $? wall $(( $(date +%s) - T0 )) s" | tee -a $OUT/cheetah.log
kill $M; save runs/cheetah-sac-s0 cheetah
tr '\r' '\n' < $OUT/cheetah.log | grep -v "^ *$" | tail -3; tail -2 runs/cheetah-sac-s0/eval.jsonl
[ $(left) -gt 60 ] && timeout $(( $(left) - 70 )) python3 -m benchmarks.bench_reward --full 2>&1 | tee $OUT/bench_reward.log | tail -20
[ $(left) -gt 40 ] && timeout $(( $(left) - 5 )) python3 -m benchmarks.bench_sac --full --settings metaworld --ks 100 2>&1 | tee $OUT/bench_sac.log | tail -12
cp runs/benchmarks/*.json $OUT/ 2>/dev/null
finish
