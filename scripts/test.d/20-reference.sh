#!/usr/bin/env bash
# PyTorch reference checks (tools/reference): ATM parameter counts, the committed golden fixtures
# reproduce and are sensitive to the documented quirks, the ATM checkpoint converter, and
# make_fixtures.py regenerates the fixtures.
# Needs the shared venv with torch (integrations/maniskill/setup --python-only); skips without it.
set -euo pipefail
cd "$(dirname "$0")/../.."
PY="${SAMTM_PYTHON:-$HOME/.cache/samtm/venv/bin/python}"
if ! [ -x "$PY" ] || ! "$PY" -c "import torch, safetensors, pytest" 2>/dev/null; then
  echo "20-reference: SKIPPED (no python with torch, safetensors and pytest at $PY;" \
    "run integrations/maniskill/setup --python-only)"
  exit 0
fi
export OMP_NUM_THREADS=2
"$PY" -m pytest -q -p no:cacheprovider tools/reference/test_reference.py tools/reference/test_converter.py
"$PY" tools/reference/make_fixtures.py --check
