#!/usr/bin/env bash
# Python client (client/python, package `samtm`): installed into the shared venv, then pytest
# against a real samtm-service process on a freshly initialised checkpoint (steps, tracks on the
# masks, typed errors, timeout, service restart), the same for samtm.NativeClient (the Rust client
# behind ctypes), and the ctypes mirror against the Rust layout.
set -euo pipefail
cd "$(dirname "$0")/../.."
py="$(integrations/maniskill/setup --python-only | tail -n 1)"
target="${CARGO_TARGET_DIR:-$PWD/target}"
export CARGO_TARGET_DIR="$target"
svc="${SAMTM_SERVICE_BIN:-$target/debug/samtm-service}"
[ -n "${SAMTM_SERVICE_BIN:-}" ] || cargo build -q -p samtm-service --bin samtm-service
# samtm.NativeClient's library (the Rust client behind ctypes; no candle, a small build).
cargo build -q -p samtm-native
export SAMTM_NATIVE_LIB="${SAMTM_NATIVE_LIB:-$target/debug/libsamtm_native.so}"
"$py" -m pip install -q --no-deps --force-reinstall ./client/python
"$py" -c "import samtm, numpy, iceoryx2" # dependencies come from setup
cd client/python
SAMTM_SERVICE_BIN="$svc" "$py" -m pytest -q -p no:cacheprovider tests
