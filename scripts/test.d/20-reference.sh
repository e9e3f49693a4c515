#!/usr/bin/env bash
# PyTorch reference checks (tools/reference): ATM parameter counts, the committed golden fixtures
# reproduce and are sensitive to the documented quirks, the ATM checkpoint converter, and
# make_fixtures.py regenerates the fixtures.
# Installs the shared venv with torch itself (integrations/maniskill/setup --python-only,
# idempotent). Where that fails it skips with a message, except under CI=true, where a check
# that cannot run is a failure (CI must never report the goldens' ground truth as passed
# without running it).
set -euo pipefail
cd "$(dirname "$0")/../.."
PY="${SAMTM_PYTHON:-}"
if [ -z "$PY" ]; then
  PY="$(integrations/maniskill/setup --python-only | tail -n 1)" || PY=""
fi
if [ -z "$PY" ] || ! [ -x "$PY" ] || ! "$PY" -c "import torch, safetensors, pytest" 2>/dev/null; then
  if [ "${CI:-}" = "true" ]; then
    echo "20-reference: FAILED (no python with torch, safetensors and pytest at '${PY}')"
    exit 1
  fi
  echo "20-reference: SKIPPED (no python with torch, safetensors and pytest at '${PY}';" \
    "integrations/maniskill/setup --python-only did not provide one)"
  exit 0
fi
export OMP_NUM_THREADS=2
"$PY" -m pytest -q -p no:cacheprovider tools/reference/test_reference.py tools/reference/test_converter.py
"$PY" tools/reference/make_fixtures.py --check
