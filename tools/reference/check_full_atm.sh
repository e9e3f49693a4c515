#!/usr/bin/env bash
# Full-size ATM check (FIXTURES.md, "The full-size check"): random full-size ATM weights written as
# official .ckpt files -> tools/convert_atm_checkpoint.py -> samtm checkpoint dir; the reference's
# outputs -> the Rust `full_atm` test must reproduce them within 1e-4.
#   tools/reference/check_full_atm.sh [--keep] [--variant atm|bc]
# Needs the venv with torch (integrations/maniskill/setup --python-only). Takes a few minutes.
set -euo pipefail
cd "$(dirname "$0")/../.."
PY="${SAMTM_PYTHON:-$HOME/.cache/samtm/venv/bin/python}"
keep=0
variant=atm
while [ $# -gt 0 ]; do
  case "$1" in
    --keep) keep=1 ;;
    --variant) variant="$2"; shift ;;
    *) echo "usage: $0 [--keep] [--variant atm|bc]" >&2; exit 2 ;;
  esac
  shift
done
if ! "$PY" -c "import torch, safetensors" 2>/dev/null; then
  echo "check_full_atm: no python with torch at $PY (run integrations/maniskill/setup --python-only)" >&2
  exit 1
fi
dir="$(mktemp -d "${TMPDIR:-/tmp}/samtm-full-atm.XXXXXX")"
if [ "$keep" = 0 ]; then trap 'rm -rf "$dir"' EXIT; fi
export OMP_NUM_THREADS=2
echo "== writing full-size random ATM .ckpt files and reference io to $dir"
"$PY" tools/reference/full_atm.py write --out "$dir" --variant "$variant"
echo "== converting"
"$PY" tools/convert_atm_checkpoint.py --planner "$dir/planner.ckpt" --policy "$dir/policy.ckpt" \
  --variant "$variant" --out "$dir/ckpt"
echo "== reference on the converted checkpoint"
"$PY" tools/reference/full_atm.py verify --dir "$dir"
echo "== Rust: cargo test -p samtm-models --test full_atm -- --ignored"
SAMTM_FULL_ATM_DIR="$dir" cargo test -p samtm-models --test full_atm -- --ignored --nocapture
if [ "$keep" = 1 ]; then
  echo "== full-size ATM check passed (files kept in $dir)"
else
  echo "== full-size ATM check passed"
fi
