# bash scripts/device/sac_three.sh [SECONDS=540]: walker, cheetah and drawer-open SAC on the true reward
# (500k steps each, CPU backend, the default host actor), side by side on one card (curves; their times
# are shared-card times), then bench_sac --full in whatever time is left. A run that fails (not a
# timeout) in its first minutes is resumed with --host-actor False.
LIM=${1:-540}; source scripts/device/pre.sh
export XLA_PYTHON_CLIENT_PREALLOCATE=false
memlog $OUT/mem_three.txt; M=$!
T0=$(date +%s)
sac_run() {  # sac_run TASK
  timeout $(( $(left) - 15 )) python3 -m experiments.run --task $1 --method sac --steps 500000 --out runs/$1-sac-s0 --resume > $OUT/$1.log 2>&1
  local rc=$?; echo "$1 rc $rc wall $(( $(date +%s) - T0 )) s" >> $OUT/$1.log
  if [ $rc -ne 0 ] && [ $rc -ne 124 ] && [ $(left) -gt 200 ]; then
    timeout $(( $(left) - 15 )) python3 -m experiments.run --task $1 --method sac --steps 500000 --out runs/$1-sac-s0 --resume --host-actor False >> $OUT/$1.log 2>&1
    echo "$1 (device actor) rc $? wall $(( $(date +%s) - T0 )) s" >> $OUT/$1.log
  fi
}
for t in walker cheetah drawer-open; do sac_run $t & P="$P $!"; done
wait $P; P=""; kill $M
for t in walker cheetah drawer-open; do save runs/$t-sac-s0 $t-sac; tr '\r' '\n' < $OUT/$t.log | grep -v "^ *$" | tail -2; tail -n 1 runs/$t-sac-s0/eval.jsonl; done
[ $(left) -gt 60 ] && timeout $(( $(left) * 60 / 100 )) python3 -m benchmarks.bench_sac --full --unroll 1 8 2>&1 | tee $OUT/bench_sac.log | tail -n 30
cp runs/benchmarks/*.json $OUT/ 2>/dev/null
# XLA command buffers (CUDA graphs) that also take in the scan's while loop: MetaWorld sizes only
CB="--xla_gpu_enable_command_buffer=FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,CUDNN,WHILE,CONDITIONAL"
[ $(left) -gt 30 ] && XLA_FLAGS=$CB timeout $(( $(left) - 5 )) python3 -m benchmarks.bench_sac --full --settings metaworld --ks 1 100 1000 --no-seeds 2>&1 | tee $OUT/bench_sac_cmdbuf.log | tail -n 12
finish
