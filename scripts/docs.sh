#!/usr/bin/env bash
# Build the API reference (HTML, pdoc) of varp_jax into site/ (git-ignored): the package page
# lists the public API (`varp_jax.__all__`), one page per submodule has the details.
# Fails when pdoc fails or warns (e.g. an annotation or reference it cannot resolve), except for
# the known warnings about third-party type aliases listed in ALLOWED below.
#   bash scripts/docs.sh [SITE_DIR]        # default: site/
set -euo pipefail
cd "$(dirname "$0")/.."
PY=python3; [ -x .venv/bin/python ] && PY=.venv/bin/python
SITE_DIR="${1:-site}"
# warnings that are not ours: optax.OptState is an alias of a type optax does not export
ALLOWED='Error parsing type annotation optax\.OptState .*ArrayTree'
MODULES=$("$PY" - <<'PY'
import pkgutil

import varp_jax

# pdoc walks the subpackages it is given, and varp_jax's __all__ already pulls varp_jax.train in
names = ["varp_jax"] + sorted(f"varp_jax.{m.name}" for m in pkgutil.iter_modules(varp_jax.__path__)
                              if not m.name.startswith("_") and m.name not in varp_jax.__all__)
print(" ".join(names))
PY
)
rm -rf "$SITE_DIR"
LOG=$(mktemp)
trap 'rm -f "$LOG"' EXIT
# shellcheck disable=SC2086
# The public names are exported lazily: resolve them all first, so pdoc finds each in the package
# (the function exports, not same-named submodules), then run pdoc's own CLI.
RUN_PDOC='import sys, varp_jax
for name in varp_jax.__all__:
    getattr(varp_jax, name)
from pdoc.__main__ import cli
sys.argv[0] = "pdoc"
cli()'
if ! "$PY" -c "$RUN_PDOC" --docformat restructuredtext -o "$SITE_DIR" $MODULES >"$LOG" 2>&1; then
  cat "$LOG" >&2
  echo "docs.sh: pdoc failed" >&2
  exit 1
fi
BAD=$(grep -i 'warn' "$LOG" | grep -Ev "$ALLOWED" || true)
if [ -n "$BAD" ]; then
  echo "$BAD" >&2
  echo "docs.sh: pdoc warned (fix the docstring/annotation, or allow the warning in scripts/docs.sh)" >&2
  exit 1
fi
echo "API reference: $SITE_DIR/index.html ($(find "$SITE_DIR" -name '*.html' | wc -l) pages)"
