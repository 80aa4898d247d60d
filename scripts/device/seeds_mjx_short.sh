# bash scripts/device/seeds_mjx_short.sh [SECONDS=300]: for a call of about five minutes. The 1-vs-5-seeds
# SAC table at MetaWorld sizes (at most 80 s), then the 1M-step MJX walker run (VARP, scripted teacher,
# resumable) alone on the card in what is left: its compile time and steps/s, if not the whole 1M.
LIM=${1:-300}; source scripts/device/pre.sh
timeout 80 python3 -m benchmarks.bench_sac --full --settings metaworld --ks 100 2>&1 | tee $OUT/bench_sac.log | tail -n 12
cp runs/benchmarks/*.json $OUT/ 2>/dev/null
memlog $OUT/mem_mjx.txt
T0=$(date +%s)
timeout $(( $(left) - 10 )) python3 -m experiments.run --task walker --backend mjx --async-eval --steps 1000000 --log-every 10000 --out runs/walker-mjx-varp-s0 --resume > $OUT/walker_mjx.log 2>&1
echo "mjx walker varp rc $? wall $(( $(date +%s) - T0 )) s" | tee -a $OUT/walker_mjx.log
save runs/walker-mjx-varp-s0 walker_mjx_varp
tr '\r' '\n' < $OUT/walker_mjx.log | grep -v "^ *$" | tail -n 6
finish
