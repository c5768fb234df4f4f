#!/usr/bin/env sh
# The API reference from the docstrings: docs/api/index.html (not committed; rebuild any time).
#   pip install -e ".[docs]"   (pdoc; the JAKA pages need the jaka extra too)
#   sh docs/build_api.sh [OUT_DIR]
# Exits 1 when pdoc warns (docs/build_api.py says what it does before calling pdoc).
set -eu
# (PDOC_ALLOW_EXEC: mujoco probes its GL library in a subprocess at import; PDOC_DISPLAY_ENV_VARS:
# show diffctrl.xla_flags' constants even when $XLA_FLAGS holds the same string: they are flags, not secrets)
cd "$(dirname "$0")/.."
PDOC_ALLOW_EXEC=1 PDOC_DISPLAY_ENV_VARS=1 python docs/build_api.py "$@"
