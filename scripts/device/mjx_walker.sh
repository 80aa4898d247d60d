# bash scripts/device/mjx_walker.sh [SECONDS]: MJX benches at 1024/4096 envs (compile side by side, time
# one at a time), the 1M-step MJX walker run, then MJX vs CPU-backend SAC at the same settings.
LIM=${1:-575}; source scripts/device/pre.sh
mjx_benches $(( LIM * 40 / 100 ))
unset XLA_PYTHON_CLIENT_PREALLOCATE
memlog $OUT/mem_mjx.txt; M=$!
T0=$(date +%s)
timeout $(( $(left) * 70 / 100 > 30 ? $(left) * 70 / 100 : 30 )) python3 -m experiments.run --task walker --backend mjx --async-eval --steps 1000000 --log-every 10000 --out runs/walker-mjx-varp-s0 --resume > $OUT/walker_mjx.log 2>&1
echo "mjx walker varp rc $? wall $(( $(date +%s) - T0 )) s" | tee -a $OUT/walker_mjx.log
kill $M; save runs/walker-mjx-varp-s0 walker_mjx_varp
tr '\r' '\n' < $OUT/walker_mjx.log | grep -v "^ *$" | tail -n 4
walker_sac_compare 0
finish
