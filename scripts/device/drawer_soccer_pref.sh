# bash scripts/device/drawer_soccer_pref.sh [SECONDS=560]: issue 7's runs -- drawer-open VARP and PEBBLE,
# soccer PEBBLE (scripted teacher, presets' full length), side by side, host actor + --async-updates,
# resumable. Their times are shared-card times.
LIM=${1:-560}; source scripts/device/pre.sh
export XLA_PYTHON_CLIENT_PREALLOCATE=false
memlog $OUT/mem_pref.txt; M=$!
T0=$(date +%s)
for tm in drawer-open:varp drawer-open:pebble soccer:pebble; do
  t=${tm%%:*}; m=${tm##*:}
  (timeout $(( $(left) - 10 )) python3 -m experiments.run --task $t --method $m --async-updates --out runs/$t-$m-s0 --resume > $OUT/$t-$m.log 2>&1; echo "$t $m rc $? wall $(( $(date +%s) - T0 )) s" >> $OUT/$t-$m.log) & P="$P $!"
done
wait $P; P=""; kill $M
for tm in drawer-open-varp drawer-open-pebble soccer-pebble; do save runs/$tm-s0 $tm; tr '\r' '\n' < $OUT/$tm.log | grep -v "^ *$" | tail -2; done
finish
