#!/usr/bin/env bash
# LeRobot ACT parity: LeRobot itself (tools/lerobot/setup installs it, CPU only, idempotently)
# writes randomly initialised ACT policies with save_pretrained, in the current format and the
# older one, with its outputs on seeded inputs (tools/lerobot/make_act_parity.py); samtm loads
# them unchanged and must match within 1e-4 (models/tests/act_parity.rs, and the served
# actions in tests/tests/act_serving.rs). Skips with a message where LeRobot cannot be
# installed, except under CI=true, where that is a failure.
set -euo pipefail
cd "$(dirname "$0")/../.."
PY="$(tools/lerobot/setup | tail -n 1)" || PY=""
if [ -z "$PY" ] || ! "$PY" -c "import lerobot" 2>/dev/null; then
  if [ "${CI:-}" = "true" ]; then
    echo "70-lerobot-parity: FAILED (tools/lerobot/setup did not provide a python with lerobot)"
    exit 1
  fi
  echo "70-lerobot-parity: SKIPPED (tools/lerobot/setup did not provide a python with lerobot)"
  exit 0
fi
dir="$(mktemp -d)"
trap 'rm -rf "$dir"' EXIT
OMP_NUM_THREADS=2 "$PY" tools/lerobot/make_act_parity.py --out "$dir" --legacy 2>&1 | { grep -v -i warning || true; }
export SAMTM_ACT_PARITY_DIR="$dir"
# --workspace: the features `cargo test --workspace` built with (-p alone would rebuild candle).
cargo test -q --workspace --test act_parity --test act_serving -- --include-ignored --nocapture
# The Python client, unchanged, against the same folders.
py="$(integrations/maniskill/setup --python-only | tail -n 1)"
"$py" -m pip install -q --no-deps --force-reinstall ./client/python
target="${CARGO_TARGET_DIR:-$PWD/target}"
svc="${SAMTM_SERVICE_BIN:-$target/debug/samtm-service}"
[ -n "${SAMTM_SERVICE_BIN:-}" ] || cargo build -q -p samtm-service --bin samtm-service
svc="$(realpath "$svc")"
(cd client/python && SAMTM_SERVICE_BIN="$svc" "$py" -m pytest -q -p no:cacheprovider tests/test_act.py)
