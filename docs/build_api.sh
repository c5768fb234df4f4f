#!/usr/bin/env sh
# The API reference from the docstrings: docs/api/index.html (not committed; rebuild any time).
#   pip install -e ".[docs]"   (pdoc; the JAKA pages need the jaka extra too)
#   sh docs/build_api.sh
set -eu
# (PDOC_ALLOW_EXEC: mujoco probes its GL library in a subprocess at import)
cd "$(dirname "$0")/.."
PDOC_ALLOW_EXEC=1 python -m pdoc diffctrl --docformat numpy --no-show-source -o docs/api "$@"
echo "docs/api/index.html"
