#!/usr/bin/env bash
# Installs SUMO (PyPI's eclipse-sumo and libsumo) into .venv-sumo at the
# workspace root, where the SUMO oracle test looks for it. Idempotent.
set -euo pipefail
cd "$(dirname "$0")/.."
if ! .venv-sumo/bin/python -c 'import sumo, libsumo' 2>/dev/null; then
  python3 -m venv .venv-sumo
  .venv-sumo/bin/pip install --quiet --disable-pip-version-check 'eclipse-sumo==1.28.*' 'libsumo==1.28.*'
fi
.venv-sumo/bin/python -c 'import libsumo, sumo; print("SUMO", libsumo.getVersion()[1] if hasattr(libsumo, "getVersion") else "ok")' 2>/dev/null || true
