#!/usr/bin/env bash
# ManiSkill collection smoke test: set-up (idempotent), the Python episode writer's tests
# (including Rust reading Python-written files), one short PullCubeTool demonstration
# collected with the real simulator, read back and validated in Rust, and its tracks checked
# against the simulator's masks (>= 80% of visible tool/cube/gripper points on their class's
# pixels in the external view). A few minutes on 2 cores.
set -euo pipefail
cd "$(dirname "$0")/../.."
py="$(integrations/maniskill/setup | tail -n 1)"
export SAMTM_PYTHON="$py"
target="${CARGO_TARGET_DIR:-target}"
check="${SAMTM_DATASET_CHECK:-$target/debug/samtm-dataset-check}"
[ -n "${SAMTM_DATASET_CHECK:-}" ] || cargo build -q -p samtm-dataset --bin samtm-dataset-check

echo "-- python episode writer"
SAMTM_DATASET_CHECK="$check" "$py" -m pytest -q integrations/maniskill/tests

echo "-- collect 1 PullCubeTool-v1 demo (capped at 40 steps)"
out="$(mktemp -d)"
trap 'rm -rf "$out"' EXIT
start=$(date +%s)
integrations/maniskill/collect --task PullCubeTool-v1 --num 1 --out "$out" --max-steps 40 2>&1 \
  | grep -v "WARNING" || true
files=("$out"/*.safetensors)
[ -f "${files[0]}" ] || { echo "collect wrote no episode"; exit 1; }
echo "collected in $(( $(date +%s) - start )) s"

echo "-- read back in Rust, tracks on masks"
"$check" "${files[@]}" --external-only \
  --require-on-mask "L-shaped tool=0.8" --require-on-mask cube=0.8 --require-on-mask gripper=0.8

echo "-- stored actions replay open-loop to the stored TCP trajectory"
"$py" integrations/maniskill/replay_check.py "${files[@]}" --max-error 0.01 2>&1 | grep -v "WARNING"
test "${PIPESTATUS[0]}" -eq 0
