# bash scripts/device/mjx_1m.sh [SECONDS]: the 1M-step MJX walker VARP run (scripted teacher, evaluations
# in dm_control on the host beside the loop), timed alone on the card: first at 512 environments (each
# env runs 1,953 control steps, so one batch of whole 1,000-step episodes ends, at 512k), then at the
# preset's 128. Resumable (--resume): a second call continues a run cut short.
LIM=${1:-580}; source scripts/device/pre.sh
unset XLA_PYTHON_CLIENT_PREALLOCATE
memlog $OUT/mem_mjx.txt; M=$!
run1m() {  # run1m ENVS SECONDS
  local t0=$(date +%s)
  timeout $2 python3 -m experiments.run --task walker --backend mjx --num-envs $1 --async-eval --steps 1000000 --log-every 10000 --out runs/walker-mjx$1-varp-s0 --resume > $OUT/walker_mjx$1.log 2>&1
  echo "mjx walker varp $1 envs rc $? wall $(( $(date +%s) - t0 )) s" | tee -a $OUT/walker_mjx$1.log
  save runs/walker-mjx$1-varp-s0 walker_mjx$1_varp
  tr '\r' '\n' < $OUT/walker_mjx$1.log | grep -v "^ *$" | tail -n 4
}
run1m 512 250
run1m 128 $(( $(left) - 15 ))
kill $M; finish
