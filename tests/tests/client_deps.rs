//! The Rust client stays light: `cargo tree` must show neither candle nor tokio (nor
//! serde_json or samtm-models) among samtm-client's transitive dependencies.
#![allow(clippy::unwrap_used)] // tests: a failed unwrap is a failed test

use std::collections::HashSet;
use std::process::Command;

#[test]
fn samtm_client_depends_on_neither_candle_nor_tokio() {
    let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
    let manifest = concat!(env!("CARGO_MANIFEST_DIR"), "/../Cargo.toml");
    // `cargo tree -p` resolves features for samtm-client alone, as `cargo build -p` would.
    let out = Command::new(cargo)
        .args([
            "tree",
            "--offline",
            "--manifest-path",
            manifest,
            "-p",
            "samtm-client",
            "-e",
            "normal",
            "--prefix",
            "none",
            "--format",
            "{p}",
        ])
        .output()
        .expect("cargo tree");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let text = String::from_utf8(out.stdout).unwrap();
    let crates: HashSet<&str> = text
        .lines()
        .filter_map(|l| l.split_whitespace().next())
        .collect();
    assert!(
        crates.contains("iceoryx2") && crates.contains("samtm-shm-schemas"),
        "unexpected tree: {crates:?}"
    );
    for banned in [
        "candle-core",
        "candle-nn",
        "tokio",
        "serde_json",
        "samtm-models",
    ] {
        assert!(!crates.contains(banned), "samtm-client depends on {banned}");
    }
}
