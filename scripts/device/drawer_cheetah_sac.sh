# drawer-open and cheetah SAC (true reward, 500k) side by side: curves; their times are shared-card times.
source scripts/device/pre.sh
export XLA_PYTHON_CLIENT_PREALLOCATE=false
memlog $OUT/mem_pair.txt; M=$!
T0=$(date +%s)
(timeout 560 python3 -m experiments.run --task drawer-open --method sac --steps 500000 --out runs/drawer-open-sac-s0 --resume > $OUT/drawer.log 2>&1; echo "drawer rc $? wall $(( $(date +%s) - T0 )) s" >> $OUT/drawer.log) & P="$P $!"
(timeout 560 python3 -m experiments.run --task cheetah --method sac --out runs/cheetah-sac-s0 --resume > $OUT/cheetah.log 2>&1; echo "cheetah rc $? wall $(( $(date +%s) - T0 )) s" >> $OUT/cheetah.log) & P="$P $!"
wait $P; P=""; kill $M
save runs/drawer-open-sac-s0 drawer; save runs/cheetah-sac-s0 cheetah
tail -n 1 $OUT/drawer.log $OUT/cheetah.log; tail -n 2 runs/*/eval.jsonl
finish
