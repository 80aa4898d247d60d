# bash scripts/device/cheetah_mjx.sh [SECONDS=575]: for a session with device time for one call only.
# Cheetah SAC on the true reward (CPU backend, the full 500k, resumable) in the background, and beside it
# on the same card the MJX walker work: the 1M-step VARP run, then MJX SAC (500k, true reward), then the
# MJX benches at 1024/4096 envs in what is left. Every timing here is shared between the two jobs (the
# card and the 16 cores): report them as such.
LIM=${1:-575}; source scripts/device/pre.sh
export XLA_PYTHON_CLIENT_PREALLOCATE=false
memlog $OUT/mem_all.txt
T0=$(date +%s)
(timeout $(( $(left) - 25 )) python3 -m experiments.run --task cheetah --method sac --out runs/cheetah-sac-s0 --resume > $OUT/cheetah.log 2>&1; echo "cheetah rc $? wall $(( $(date +%s) - T0 )) s" >> $OUT/cheetah.log) & C=$!
timeout $(( $(left) * 55 / 100 )) python3 -m experiments.run --task walker --backend mjx --async-eval --steps 1000000 --log-every 10000 --out runs/walker-mjx-varp-s0 --resume > $OUT/walker_mjx.log 2>&1
echo "mjx walker varp rc $? wall $(( $(date +%s) - T0 )) s" | tee -a $OUT/walker_mjx.log
save runs/walker-mjx-varp-s0 walker_mjx_varp
T1=$(date +%s)
timeout $(( $(left) - 90 > 30 ? $(left) - 90 : 30 )) python3 -m experiments.run --task walker --backend mjx --async-eval --method sac --steps 500000 --out runs/walker-mjx-sac-s0 --resume > $OUT/walker_mjx_sac.log 2>&1
echo "mjx sac rc $? wall $(( $(date +%s) - T1 )) s" | tee -a $OUT/walker_mjx_sac.log
save runs/walker-mjx-sac-s0 walker_mjx_sac
[ $(left) -gt 60 ] && for b in 1024 4096; do timeout $(( ($(left) - 25) / 2 )) python3 -m benchmarks.bench_mjx --tasks walker --envs $b --name bench_mjx_walker_$b > $OUT/bench_mjx_walker_$b.log 2>&1; tail -n 3 $OUT/bench_mjx_walker_$b.log; done
wait $C; save runs/cheetah-sac-s0 cheetah
tail -n 1 $OUT/cheetah.log $OUT/walker_mjx.log; tail -n 1 runs/*/eval.jsonl
cp runs/benchmarks/*.json $OUT/ 2>/dev/null
finish
