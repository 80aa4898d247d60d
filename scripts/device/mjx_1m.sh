# bash scripts/device/mjx_1m.sh [SECONDS]: the 1M-step MJX walker VARP run (scripted teacher, evaluations
# in dm_control on the host beside the loop) timed alone on the card at 512 environments (each env runs
# 1,953 control steps, so one batch of whole 1,000-step episodes ends, at 512k; 300 s at most: on 12-19
# it reached 896k in its 250 s from a cold compilation cache); then, side by side,
# SAC on the true walker reward for 500k steps in MJX and in the CPU backend at the same settings
# (128 envs, utd 1/16). Every run is resumable (--resume): a later call continues one cut short.
LIM=${1:-580}; source scripts/device/pre.sh
unset XLA_PYTHON_CLIENT_PREALLOCATE
memlog $OUT/mem_mjx.txt; M=$!
T0=$(date +%s)
timeout $(( LIM < 340 ? LIM - 40 : 300 )) python3 -m experiments.run --task walker --backend mjx --num-envs 512 --async-eval --steps 1000000 --log-every 10000 --out runs/walker-mjx512-varp-s0 --resume > $OUT/walker_mjx512.log 2>&1
echo "mjx walker varp 512 envs rc $? wall $(( $(date +%s) - T0 )) s" | tee -a $OUT/walker_mjx512.log
save runs/walker-mjx512-varp-s0 walker_mjx512_varp
tr '\r' '\n' < $OUT/walker_mjx512.log | grep -v "^ *$" | tail -n 4
[ $(left) -lt 120 ] && { echo "no time left for the SAC comparison"; kill $M; finish; exit 0; }
walker_sac_compare 15
kill $M; finish
