# bash scripts/device/unpack.sh FILES_AT DEST: unpack what a device call returned (out.tgz, and the
# sync.tgz inside it: every run's logs) into DEST, then print each run's last eval row and wall clock.
set -e
src=$1; dest=$2; mkdir -p "$dest"
for f in "$src"/out.tgz "$src"/*/out.tgz; do [ -f "$f" ] && tar xzf "$f" -C "$dest"; done
cp -rn "$src"/. "$dest"/ 2>/dev/null || true
[ -f "$dest/sync.tgz" ] && mkdir -p "$dest/sync" && tar xzf "$dest/sync.tgz" -C "$dest/sync"
cat "$dest/gpu.txt" 2>/dev/null || true
for e in "$dest"/sync/runs/*/eval.jsonl; do
  [ -f "$e" ] || continue; echo "== $(basename "$(dirname "$e")"): $(wc -l < "$e") eval rows"; tail -n 1 "$e" | cut -c1-300
done
grep -h " rc " "$dest"/*.log 2>/dev/null || true
