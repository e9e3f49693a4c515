//! Shared support of the reliability tests: a service process whose readiness is observed (its
//! "serving" log line), the files of an iceoryx2 domain, process memory, checkpoint corruption.
//! Everything else comes from `samtm_tests` (domains, the test checkpoint, clients).

#![allow(dead_code, clippy::unwrap_used)]

use std::io::{BufRead, BufReader, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Output, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

/// The service binary of this package.
pub const SERVICE: &str = env!("CARGO_BIN_EXE_samtm-service-under-test");
/// The replaying client binary of this package.
pub const CLIENT: &str = env!("CARGO_BIN_EXE_samtm-test-client");

/// A `samtm-service serve` process on the test checkpoint, started and waited for until it logs
/// that it serves; killed when dropped.
#[derive(Debug)]
pub struct ReadyService {
    child: Child,
    spawned_at: Instant,
    ready_at: Instant,
}

impl ReadyService {
    /// Spawns the service and waits (up to 120 s) for its "serving" line.
    pub fn start(domain: &str, name: &str, extra: &[&str]) -> Self {
        Self::start_with(samtm_tests::checkpoint(), domain, name, extra)
    }

    /// Same, on checkpoint `dir`.
    pub fn start_with(dir: &Path, domain: &str, name: &str, extra: &[&str]) -> Self {
        let spawned_at = Instant::now();
        let mut child = Command::new(SERVICE)
            .args(["serve", "--checkpoint"])
            .arg(dir)
            .args(["--domain", domain, "--name", name])
            .args(extra)
            .env("RUST_LOG", "info")
            .env("NO_COLOR", "1")
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .expect("spawn service");
        let stderr = child.stderr.take().expect("stderr");
        let (tx, rx) = mpsc::channel();
        std::thread::spawn(move || {
            for line in BufReader::new(stderr).lines().map_while(Result::ok) {
                if line.ends_with("serving") || line.contains(" serving ") {
                    let _ = tx.send(Instant::now());
                } else if line.contains("WARN")
                    || line.contains("ERROR")
                    || line.contains("panicked")
                {
                    let _ = writeln!(std::io::stderr(), "service: {line}");
                }
            }
        });
        let ready_at = match rx.recv_timeout(Duration::from_secs(120)) {
            Ok(t) => t,
            Err(_) => {
                let _ = child.kill();
                panic!("the service did not log \"serving\" within 120 s");
            }
        };
        Self {
            child,
            spawned_at,
            ready_at,
        }
    }

    /// Process id.
    pub fn pid(&self) -> u32 {
        self.child.id()
    }

    /// When it logged "serving".
    pub fn ready_at(&self) -> Instant {
        self.ready_at
    }

    /// Spawn to "serving".
    pub fn startup(&self) -> Duration {
        self.ready_at - self.spawned_at
    }

    /// Sends `sig`.
    pub fn signal(&self, sig: i32) {
        // SAFETY: kill(2) on our own child, not yet reaped (we hold the `Child`).
        #[allow(unsafe_code)]
        unsafe {
            libc::kill(self.child.id() as libc::pid_t, sig);
        }
    }

    /// kill -9 and reap.
    pub fn kill9(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }

    /// Waits for the exit up to `timeout`.
    pub fn wait_exit(&mut self, timeout: Duration) -> Option<ExitStatus> {
        let end = Instant::now() + timeout;
        while Instant::now() < end {
            if let Ok(Some(status)) = self.child.try_wait() {
                return Some(status);
            }
            std::thread::sleep(Duration::from_millis(5));
        }
        None
    }
}

impl Drop for ReadyService {
    fn drop(&mut self) {
        // SIGTERM first, so the service removes its files; then make sure it is gone.
        self.signal(libc::SIGTERM);
        if self.wait_exit(Duration::from_secs(5)).is_none() {
            self.kill9();
        }
    }
}

fn walk(dir: &Path, prefix: &str, out: &mut Vec<PathBuf>) {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return;
    };
    for entry in entries.flatten() {
        let path = entry.path();
        if entry.file_name().to_string_lossy().starts_with(prefix) {
            out.push(path.clone());
        }
        if entry.file_type().is_ok_and(|t| t.is_dir()) {
            walk(&path, prefix, out);
        }
    }
}

/// iceoryx2's per-prefix node-id counter (`/dev/shm/<prefix>..._node.0_10_0.global_mgmt`,
/// 16 bytes, mode 0666): created on the first node, never removed, by iceoryx2's design.
pub const IOX2_NODE_ID_COUNTER: &str = "_node.0_10_0.global_mgmt";

fn all_domain_files(domain: &str) -> Vec<PathBuf> {
    let prefix = samtm_shm_schemas::domain::prefix(domain);
    let mut out = Vec::new();
    walk(Path::new("/dev/shm"), &prefix, &mut out);
    walk(Path::new("/tmp/iceoryx2"), &prefix, &mut out);
    out.sort();
    out
}

/// Every file of `domain` (shared memory in `/dev/shm`, metadata under `/tmp/iceoryx2`) except
/// iceoryx2's node-id counter, which outlives every node on purpose.
pub fn domain_files(domain: &str) -> Vec<PathBuf> {
    all_domain_files(domain)
        .into_iter()
        .filter(|p| !is_node_id_counter(p))
        .collect()
}

/// The node-id counter of `domain`, if it exists.
pub fn node_id_counter(domain: &str) -> Option<PathBuf> {
    all_domain_files(domain)
        .into_iter()
        .find(|p| is_node_id_counter(p))
}

/// Whether `path` is iceoryx2's node-id counter.
pub fn is_node_id_counter(path: &Path) -> bool {
    path.starts_with("/dev/shm") && path.to_string_lossy().ends_with(IOX2_NODE_ID_COUNTER)
}

/// The shared-memory segments of `domain` (`/dev/shm` only).
pub fn shm_files(domain: &str) -> Vec<PathBuf> {
    domain_files(domain)
        .into_iter()
        .filter(|p| p.starts_with("/dev/shm"))
        .collect()
}

/// `domain_files` once it has `want` entries (or, without `want`, once it stopped changing),
/// waiting up to 5 s for the dead-node cleanup.
pub fn settle_domain_files(domain: &str, want: Option<usize>) -> Vec<PathBuf> {
    let end = Instant::now() + Duration::from_secs(5);
    let mut last = domain_files(domain);
    loop {
        std::thread::sleep(Duration::from_millis(100));
        let now = domain_files(domain);
        let done = match want {
            Some(n) => now.len() == n,
            None => now == last,
        };
        if done || Instant::now() > end {
            return now;
        }
        last = now;
    }
}

/// Resident memory of process `pid` in KiB (`VmRSS`).
pub fn rss_kib(pid: u32) -> u64 {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).expect("proc status");
    status
        .lines()
        .find_map(|l| l.strip_prefix("VmRSS:"))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse().ok())
        .expect("VmRSS")
}

/// Copies the files of `src` into `dst`.
pub fn copy_dir(src: &Path, dst: &Path) {
    std::fs::create_dir_all(dst).unwrap();
    for entry in std::fs::read_dir(src).unwrap().flatten() {
        std::fs::copy(entry.path(), dst.join(entry.file_name())).unwrap();
    }
}

/// Keeps the first `fraction` of `path`.
pub fn truncate(path: &Path, fraction: f64) {
    let len = std::fs::metadata(path).unwrap().len();
    let f = std::fs::OpenOptions::new().write(true).open(path).unwrap();
    f.set_len((len as f64 * fraction) as u64).unwrap();
}

/// Overwrites `bytes` at `at` in `path`.
pub fn overwrite(path: &Path, at: usize, bytes: &[u8]) {
    let mut data = std::fs::read(path).unwrap();
    data[at..at + bytes.len()].copy_from_slice(bytes);
    std::fs::write(path, data).unwrap();
}

/// Runs `serve` on checkpoint `dir` until it exits (killed after `timeout`), capturing stderr.
pub fn run_service_to_exit(dir: &Path, domain: &str, name: &str, timeout: Duration) -> Output {
    let mut child = Command::new(SERVICE)
        .args(["serve", "--checkpoint"])
        .arg(dir)
        .args(["--domain", domain, "--name", name])
        .env("NO_COLOR", "1")
        .env("RUST_BACKTRACE", "0")
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .expect("spawn service");
    let end = Instant::now() + timeout;
    while Instant::now() < end {
        if let Ok(Some(_)) = child.try_wait() {
            break;
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    let _ = child.kill();
    child.wait_with_output().expect("service output")
}

/// A client port that sends requests exactly as given (any header, any slice), for requests the
/// real client would never build.
pub struct RawClient {
    _node: iceoryx2::node::Node<iceoryx2::prelude::ipc::Service>,
    step: samtm_shm_schemas::ports::StepService,
    port: iceoryx2::port::client::Client<
        iceoryx2::prelude::ipc::Service,
        [u8],
        samtm_shm_schemas::RequestHeader,
        [u8],
        samtm_shm_schemas::ResponseHeader,
    >,
    notifier: iceoryx2::port::notifier::Notifier<iceoryx2::prelude::ipc::Service>,
}

impl std::fmt::Debug for RawClient {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("RawClient")
    }
}

impl RawClient {
    /// Opens the step service of `name` in `domain` and waits (up to 30 s) for a server.
    pub fn connect(domain: &str, name: &str) -> Self {
        use iceoryx2::prelude::{AllocationStrategy, PortFactory};
        use samtm_shm_schemas::ports;
        let config = samtm_shm_schemas::domain::client_config(domain).unwrap();
        let node = iceoryx2::node::NodeBuilder::new()
            .config(&config)
            .create::<iceoryx2::prelude::ipc::Service>()
            .unwrap();
        let step = ports::open_step_service(&node, name).unwrap();
        let port = step
            .client_builder()
            .initial_max_slice_len(1 << 16)
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .create()
            .unwrap();
        let notifier = ports::open_request_ready(&node, name)
            .unwrap()
            .notifier_builder()
            .default_event_id(ports::request_ready_id())
            .create()
            .unwrap();
        let end = Instant::now() + Duration::from_secs(30);
        while step.dynamic_config().number_of_servers() == 0 {
            assert!(Instant::now() < end, "no service {name} in {domain}");
            std::thread::sleep(Duration::from_millis(5));
        }
        Self {
            _node: node,
            step,
            port,
            notifier,
        }
    }

    /// Sends one request; its (status, message), or None when no answer came within `timeout`.
    pub fn request(
        &self,
        header: samtm_shm_schemas::RequestHeader,
        slice: &[u8],
        timeout: Duration,
    ) -> Option<(u32, String)> {
        let mut loan = self.port.loan_slice_uninit(slice.len()).expect("loan");
        *loan.user_header_mut() = header;
        let pending = loan.write_from_slice(slice).send().expect("send");
        let _ = self.notifier.notify();
        let end = Instant::now() + timeout;
        while Instant::now() < end {
            if let Some(resp) = pending.receive().expect("receive") {
                let h = resp.user_header();
                return Some((h.status, h.message()));
            }
            std::thread::yield_now();
        }
        None
    }

    /// Whether a server is attached (after cleaning up dead nodes).
    pub fn service_alive(&self) -> bool {
        use iceoryx2::prelude::PortFactory;
        self._node.try_cleanup_dead_nodes();
        self.step.dynamic_config().number_of_servers() > 0
    }
}

/// The wire image of a synthetic observation of the test checkpoint's shape (external + wrist
/// view 128x128 with masks, proprio 0.1 everywhere): (header with the layout filled in, slice).
pub fn synthetic_request(
    ep: &samtm_tests::SyntheticEpisode,
) -> (samtm_shm_schemas::RequestHeader, Vec<u8>) {
    let mut ep = ep.clone();
    ep.proprio_mut().fill(0.1);
    ep.request(0)
}

/// Resident KiB of `pid`'s mappings of `/dev/shm` files that were already removed (segments of
/// peers that are gone), and how many such mappings there are (`/proc/<pid>/smaps`).
pub fn deleted_shm_mappings(pid: u32) -> (usize, u64) {
    let smaps = std::fs::read_to_string(format!("/proc/{pid}/smaps")).unwrap_or_default();
    let (mut count, mut kib, mut inside) = (0, 0, false);
    for line in smaps.lines() {
        if line.contains(" /dev/shm/") {
            inside = line.ends_with("(deleted)");
            count += usize::from(inside);
        } else if line.split_whitespace().count() > 5 && line.contains('-') {
            inside = false; // the header line of another mapping
        } else if let (true, Some(v)) = (inside, line.strip_prefix("Rss:")) {
            kib += v
                .trim()
                .trim_end_matches("kB")
                .trim()
                .parse::<u64>()
                .unwrap_or(0);
        }
    }
    (count, kib)
}

/// Sets the flag when dropped: the body of a `thread::scope` holds one so that a panicking
/// assertion stops the worker threads instead of leaving the scope waiting for them forever.
pub struct StopOnDrop<'a>(pub &'a std::sync::atomic::AtomicBool);

impl Drop for StopOnDrop<'_> {
    fn drop(&mut self) {
        self.0.store(true, std::sync::atomic::Ordering::Relaxed);
    }
}
