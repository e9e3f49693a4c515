#!/usr/bin/env bash
# Reliability: keep the cargo-fuzz target compiling. The fuzz crate is outside the workspace
# (it needs nightly + cargo-fuzz to run); on stable it is type-checked only. The proptest, fault,
# load and security tests run in `cargo test --workspace` (tests/tests/reliability_*.rs).
set -euo pipefail
cd "$(dirname "$0")/../.."
echo "-- cargo check of the fuzz target (stable, no sanitizer)"
CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-target}/fuzz-check" \
  cargo check --manifest-path fuzz/Cargo.toml --all-targets 2>&1
