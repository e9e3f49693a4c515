//! Security (issue 6, part 4): shared-memory and metadata files are owner-only, and a service
//! name owned by one user cannot be taken over, joined or read by another user. The second user
//! is created with `useradd` when the test runs as root; otherwise the test says it skipped.

#![allow(clippy::unwrap_used)] // tests: a failed unwrap is a failed test

mod reliability_support;

use std::os::unix::fs::{MetadataExt, PermissionsExt};
use std::process::{Command, Stdio};
use std::time::Duration;

use reliability_support::*;
use samtm_tests::{connect, proprio_dim, unique_domain, SyntheticEpisode};

const OTHER_USER: &str = "samtm-reliability";

#[test]
fn shared_memory_and_metadata_files_are_owner_only() {
    let domain = unique_domain("perm");
    let _service = ReadyService::start(&domain, "perm", &[]);
    let mut client = connect(&domain, "perm").unwrap();
    let mut ep = SyntheticEpisode::new(1, proprio_dim());
    ep.render(0);
    let views = ep.views();
    client.step(&ep.observation(&views, false)).unwrap();
    let files = domain_files(&domain);
    let shm = shm_files(&domain);
    assert!(
        shm.len() >= 4,
        "expected the segments of a service and a client, found {shm:?}"
    );
    // SAFETY: geteuid(2) has no preconditions.
    #[allow(unsafe_code)]
    let me = unsafe { libc::geteuid() };
    // The one exception, iceoryx2's own: its node-id counter is world-writable by design.
    let counter = node_id_counter(&domain).expect("iceoryx2 node-id counter");
    let meta = std::fs::metadata(&counter).unwrap();
    assert_eq!(
        meta.len(),
        16,
        "{} is no longer the 16-byte id counter",
        counter.display()
    );
    eprintln!(
        "FIGURE perms: exception {} mode {:o}, {} bytes (iceoryx2 node-id counter)",
        counter.display(),
        meta.permissions().mode() & 0o777,
        meta.len()
    );
    for path in &files {
        let meta = std::fs::symlink_metadata(path).unwrap();
        let mode = meta.permissions().mode() & 0o777;
        assert_eq!(
            meta.uid(),
            me,
            "{} is owned by uid {}",
            path.display(),
            meta.uid()
        );
        assert_eq!(
            mode & 0o077,
            0,
            "{} has mode {mode:o}: readable or writable by others",
            path.display()
        );
    }
    eprintln!(
        "FIGURE perms: {} files of the domain ({} in /dev/shm), all owner-only, owner uid {me}",
        files.len(),
        shm.len()
    );
}

/// uid and gid of the second user, created if missing; None when that is impossible.
fn other_user() -> Option<(u32, u32)> {
    // SAFETY: geteuid(2) has no preconditions.
    #[allow(unsafe_code)]
    if unsafe { libc::geteuid() } != 0 {
        return None;
    }
    let id = |flag: &str| -> Option<u32> {
        let out = Command::new("id").args([flag, OTHER_USER]).output().ok()?;
        String::from_utf8(out.stdout).ok()?.trim().parse().ok()
    };
    if id("-u").is_none() {
        let ok = Command::new("useradd")
            .args([
                "--system",
                "--no-create-home",
                "--shell",
                "/usr/sbin/nologin",
                OTHER_USER,
            ])
            .status()
            .is_ok_and(|s| s.success());
        if !ok {
            return None;
        }
    }
    Some((id("-u")?, id("-g")?))
}

#[test]
fn another_user_cannot_take_over_join_or_read_a_service() {
    let Some((uid, gid)) = other_user() else {
        eprintln!("SKIPPED: needs root to create and switch to a second user ({OTHER_USER})");
        return;
    };
    if Command::new("setpriv")
        .arg("--help")
        .stdout(Stdio::null())
        .status()
        .is_err()
    {
        eprintln!("SKIPPED: setpriv is not installed");
        return;
    }
    let domain = unique_domain("owner");
    let name = "owned";
    let _service = ReadyService::start(&domain, name, &[]);
    let mut client = connect(&domain, name).unwrap();
    let mut ep = SyntheticEpisode::new(2, proprio_dim());
    ep.render(0);
    let views = ep.views();
    client.step(&ep.observation(&views, false)).unwrap();

    let as_other = |args: &[&std::ffi::OsStr]| {
        let mut cmd = Command::new("setpriv");
        cmd.args([
            "--reuid",
            &uid.to_string(),
            "--regid",
            &gid.to_string(),
            "--clear-groups",
            "--",
        ])
        .args(args)
        .env("NO_COLOR", "1")
        .env("RUST_BACKTRACE", "0")
        .stdout(Stdio::piped())
        .stderr(Stdio::piped());
        let child = cmd.spawn().expect("setpriv");
        wait_output(child, Duration::from_secs(60))
    };
    // 1. The other user starts a service on the same name: it must fail, clearly, not serve.
    // It gets a checkpoint it can read, so the name is the only obstacle.
    let readable = tempfile::tempdir().unwrap();
    copy_dir(samtm_tests::checkpoint(), readable.path());
    std::fs::set_permissions(readable.path(), std::fs::Permissions::from_mode(0o755)).unwrap();
    for entry in std::fs::read_dir(readable.path()).unwrap().flatten() {
        std::fs::set_permissions(entry.path(), std::fs::Permissions::from_mode(0o644)).unwrap();
    }
    let ckpt = readable.path().as_os_str().to_owned();
    let out = as_other(&[
        SERVICE.as_ref(),
        "serve".as_ref(),
        "--checkpoint".as_ref(),
        &ckpt,
        "--domain".as_ref(),
        domain.as_ref(),
        "--name".as_ref(),
        name.as_ref(),
    ]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    eprintln!(
        "FIGURE other-user serve: exit {:?}: {}",
        out.status.code(),
        last_error(&stderr)
    );
    assert!(
        !out.status.success() && out.status.code().is_some(),
        "the other user's service ran or was killed: {stderr}"
    );
    assert!(!stderr.contains("panicked"), "{stderr}");
    assert!(
        !stderr.contains("serving"),
        "the other user's service served: {stderr}"
    );
    // 2. The other user's client cannot join the service.
    let out = as_other(&[
        CLIENT.as_ref(),
        "--domain".as_ref(),
        domain.as_ref(),
        "--name".as_ref(),
        name.as_ref(),
        "--seed".as_ref(),
        "1".as_ref(),
        "--steps".as_ref(),
        "1".as_ref(),
    ]);
    eprintln!(
        "FIGURE other-user client: exit {:?}: {}",
        out.status.code(),
        last_error(&String::from_utf8_lossy(&out.stderr))
    );
    assert!(
        !out.status.success() && out.stdout.is_empty(),
        "the other user's client was served"
    );
    // 3. The other user cannot read any segment of the domain.
    for path in shm_files(&domain) {
        let out = as_other(&["head".as_ref(), "-c1".as_ref(), path.as_os_str()]);
        assert!(
            !out.status.success(),
            "{} is readable by {OTHER_USER}",
            path.display()
        );
    }
    // 4. Our client is still served, by our service.
    ep.render(1);
    let views = ep.views();
    client.step(&ep.observation(&views, false)).unwrap();
    assert_eq!(
        client.health().unwrap().get(samtm_client::Metric::Errors),
        0
    );
}

fn last_error(stderr: &str) -> &str {
    stderr
        .lines()
        .rev()
        .find(|l| l.contains("Error") || l.contains("error"))
        .unwrap_or("")
}

fn wait_output(mut child: std::process::Child, timeout: Duration) -> std::process::Output {
    let end = std::time::Instant::now() + timeout;
    while std::time::Instant::now() < end {
        if let Ok(Some(_)) = child.try_wait() {
            break;
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    let _ = child.kill();
    child.wait_with_output().expect("output")
}
