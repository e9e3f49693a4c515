//! The `samtm-service` binary itself (not the library): the layout it prints is the one the
//! Python client mirrors, and a bad checkpoint is a clear error and exit code, never a panic.
//! (Building this test also makes `cargo test --workspace` build the binary, which the
//! scripts/test.d steps then reuse.)

use std::process::Command;

const BIN: &str = env!("CARGO_BIN_EXE_samtm-service");

#[test]
fn layout_prints_the_wire_layout_json() {
    let out = Command::new(BIN).arg("layout").output().unwrap();
    assert!(out.status.success(), "{out:?}");
    let text = String::from_utf8(out.stdout).unwrap();
    assert_eq!(text.trim(), samtm_shm_schemas::layout::layout_json().trim());
    assert!(text.contains("samtm-shm-layout"));
}

#[test]
fn a_missing_checkpoint_is_a_clear_error_not_a_panic() {
    let dir = tempfile::tempdir().unwrap();
    let missing = dir.path().join("no-such-checkpoint");
    let out = Command::new(BIN)
        .args(["serve", "--checkpoint"])
        .arg(&missing)
        .env("SAMTM_DOMAIN", format!("cli{}", std::process::id()))
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert_ne!(
        out.status.code(),
        Some(101),
        "exit code 101 is a panic: {out:?}"
    );
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!stderr.contains("panicked"), "{stderr}");
    assert!(
        stderr.contains("no-such-checkpoint"),
        "the error names the path: {stderr}"
    );
}

#[test]
fn zero_compute_threads_is_a_clear_error() {
    let dir = tempfile::tempdir().unwrap();
    let out = Command::new(BIN)
        .args(["serve", "--threads", "0", "--checkpoint"])
        .arg(dir.path())
        .env("SAMTM_DOMAIN", format!("clith{}", std::process::id()))
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert_ne!(out.status.code(), Some(101), "a panic: {out:?}");
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("--threads must be at least 1"), "{stderr}");
}

#[test]
fn the_demo_finds_the_bundled_checkpoint_from_any_working_directory() {
    let elsewhere = tempfile::tempdir().unwrap();
    let out = Command::new(BIN)
        .args(["demo", "--steps", "2"])
        .current_dir(elsewhere.path())
        .env("RUST_LOG", "warn")
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stdout}\n{stderr}");
    // The bundled (trained) checkpoint and the recorded episode, not a fresh network.
    let ckpt_line = stdout
        .lines()
        .find(|l| l.contains("checkpoint:"))
        .unwrap_or("");
    assert!(ckpt_line.contains("assets/checkpoint"), "{stdout}");
    assert!(
        !stdout.contains("UNTRAINED") && !stdout.contains("SYNTHETIC"),
        "{stdout}"
    );
    assert!(stdout.contains("episode.safetensors"), "{stdout}");
    // The table is on stdout; no colour codes when not on a terminal.
    assert!(
        !stdout.contains('\u{1b}') && !stderr.contains('\u{1b}'),
        "{stderr}"
    );
}

#[test]
fn version_is_printed() {
    let out = Command::new(BIN).arg("--version").output().unwrap();
    assert!(out.status.success());
    assert!(String::from_utf8_lossy(&out.stdout).starts_with("samtm-service "));
}
