#!/usr/bin/env bash
# Assemble README.md from the section files in docs/readme/ (edit those, then run this).
set -euo pipefail
cd "$(dirname "$0")/../.."
parts=(_head pipeline sketch sac reward vlm pref_accuracy sweep mjx library benchmarks _gpu _status)
: > README.md
for p in "${parts[@]}"; do
  f="docs/readme/$p.md"
  [ -f "$f" ] || continue
  cat "$f" >> README.md
  printf '\n' >> README.md
done
echo "README.md: $(wc -l < README.md) lines"
