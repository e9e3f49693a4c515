//! samtm-tests: helpers for the end-to-end tests over real shared memory between processes.
//! Each test gets its own iceoryx2 domain (`global.prefix`), so tests run in parallel safely.

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, ChildStdout, Command, Stdio};
use std::sync::atomic::{AtomicU32, Ordering};
use std::sync::OnceLock;
use std::time::{Duration, Instant};

use samtm_client::{Client, ClientConfig, ClientWait, ConnectError, Observation, View};
use samtm_shm_schemas::ViewRole;

pub mod alloc_count;

/// An external and a wrist view of `side` pixels.
pub fn external_and_wrist<'a>(
    side: u32,
    rgb: &'a [Vec<u8>; 2],
    seg: &'a [Vec<u8>; 2],
) -> [View<'a>; 2] {
    let view = |role, i: usize| View {
        role,
        width: side,
        height: side,
        rgb: &rgb[i],
        segmentation: Some(&seg[i]),
    };
    [view(ViewRole::External, 0), view(ViewRole::Wrist, 1)]
}

/// A domain no other test (or test run) uses.
pub fn unique_domain(tag: &str) -> String {
    static NEXT: AtomicU32 = AtomicU32::new(0);
    let n = NEXT.fetch_add(1, Ordering::Relaxed);
    let tag: String = tag
        .chars()
        .filter(|c| c.is_ascii_alphanumeric())
        .take(12)
        .collect();
    format!("t{}{tag}{n}", std::process::id())
}

/// A freshly initialised samtm-small checkpoint, written once per test binary.
pub fn checkpoint() -> &'static Path {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| {
        let dir = std::env::temp_dir().join(format!("samtm-tests-ckpt-{}", std::process::id()));
        let ckpt = samtm_models::Checkpoint::init_random(
            samtm_models::Preset::SamtmSmall,
            samtm_models::Variant::Samtm,
            3,
        )
        .expect("init checkpoint");
        ckpt.save(&dir).expect("save checkpoint");
        dir
    })
}

/// Proprio values of the checkpoint in `dir` (default: the samtm-small preset's).
pub fn proprio_dim_of(dir: &Option<String>) -> usize {
    match dir {
        Some(d) => samtm_models::CheckpointConfig::read(Path::new(d))
            .map_or(9, |c| c.policy.proprio_dims.iter().sum()),
        None => samtm_models::CheckpointConfig::for_preset(
            samtm_models::Preset::SamtmSmall,
            samtm_models::Variant::Samtm,
        )
        .policy
        .proprio_dims
        .iter()
        .sum(),
    }
}

/// Proprio values the test checkpoint takes.
pub fn proprio_dim() -> usize {
    samtm_models::CheckpointConfig::read(checkpoint())
        .expect("config")
        .policy
        .proprio_dims
        .iter()
        .sum()
}

/// A `samtm-service serve` child process; killed when dropped.
#[derive(Debug)]
pub struct ServiceProcess {
    child: Child,
}

impl ServiceProcess {
    /// Starts `bin serve --checkpoint <test checkpoint> --domain D --name N <extra>`.
    pub fn spawn(bin: &str, domain: &str, name: &str, extra: &[&str]) -> Self {
        Self::spawn_with(bin, checkpoint(), domain, name, extra)
    }

    /// Starts `bin serve --checkpoint <dir> --domain D --name N <extra>`.
    pub fn spawn_with(bin: &str, dir: &Path, domain: &str, name: &str, extra: &[&str]) -> Self {
        Self::spawn_serving(bin, "--checkpoint", dir, domain, name, extra)
    }

    /// Starts `bin serve <what> <dir> --domain D --name N <extra>` (`what`: `--checkpoint`
    /// or `--models`).
    pub fn spawn_serving(
        bin: &str,
        what: &str,
        dir: &Path,
        domain: &str,
        name: &str,
        extra: &[&str],
    ) -> Self {
        let child = Command::new(bin)
            .args(["serve", what])
            .arg(dir)
            .args(["--domain", domain, "--name", name])
            .args(extra)
            .env("RUST_LOG", "warn")
            .stdout(Stdio::null())
            .stderr(Stdio::inherit())
            .spawn()
            .expect("spawn service");
        Self { child }
    }

    /// Process id.
    pub fn pid(&self) -> u32 {
        self.child.id()
    }

    /// Sends a signal.
    pub fn signal(&self, sig: i32) {
        // SAFETY: kill(2) on our own, not yet reaped child.
        #[allow(unsafe_code)]
        unsafe {
            libc::kill(self.child.id() as libc::pid_t, sig);
        }
    }

    /// Stops the process (SIGSTOP) and waits until the kernel reports it stopped, so that
    /// nothing sent afterwards is read before `SIGCONT`.
    pub fn pause(&self) {
        self.signal(libc::SIGSTOP);
        let stat = format!("/proc/{}/stat", self.pid());
        let deadline = Instant::now() + Duration::from_secs(10);
        while Instant::now() < deadline {
            // The state is the field after the parenthesised command name.
            let state = std::fs::read_to_string(&stat)
                .ok()
                .and_then(|s| s.rsplit_once(") ").map(|(_, rest)| rest.starts_with('T')));
            if state == Some(true) {
                return;
            }
            std::thread::sleep(Duration::from_millis(1));
        }
        panic!("the service did not stop within 10 s");
    }

    /// Waits for the exit (up to `timeout`); its status code if it exited.
    pub fn wait_exit(&mut self, timeout: Duration) -> Option<std::process::ExitStatus> {
        let end = std::time::Instant::now() + timeout;
        while std::time::Instant::now() < end {
            if let Ok(Some(status)) = self.child.try_wait() {
                return Some(status);
            }
            std::thread::sleep(Duration::from_millis(10));
        }
        None
    }
}

impl Drop for ServiceProcess {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// Connects a client (blocking mode) to `name` in `domain`.
pub fn connect(domain: &str, name: &str) -> Result<Client, ConnectError> {
    Client::connect(ClientConfig {
        name: name.to_owned(),
        domain: Some(domain.to_owned()),
        connect_timeout: Duration::from_secs(60),
        request_timeout: Duration::from_secs(10),
        wait: ClientWait::Blocking,
        ..ClientConfig::default()
    })
}

/// Deterministic synthetic observations: an external and a wrist 128x128 view, each with a
/// label map of three blocks (labels 1..=3), moving with the step; proprio from the seed.
#[derive(Debug, Clone)]
pub struct SyntheticEpisode {
    seed: u64,
    rgb: [Vec<u8>; 2],
    seg: [Vec<u8>; 2],
    proprio: Vec<f32>,
}

impl SyntheticEpisode {
    /// Side of the views.
    pub const SIDE: u32 = 128;

    /// A new episode for `seed`.
    pub fn new(seed: u64, proprio_dim: usize) -> Self {
        let px = (Self::SIDE * Self::SIDE) as usize;
        Self {
            seed,
            rgb: [vec![0; px * 3], vec![0; px * 3]],
            seg: [vec![0; px], vec![0; px]],
            proprio: vec![0.0; proprio_dim],
        }
    }

    /// Renders step `t` into the buffers.
    pub fn render(&mut self, t: u64) {
        let side = Self::SIDE as usize;
        for v in 0..2 {
            self.seg[v].fill(0);
            for (p, px) in self.rgb[v].chunks_exact_mut(3).enumerate() {
                let shade = ((p * 13 + self.seed as usize * 31) % 64) as u8 + 60;
                px.copy_from_slice(&[shade, shade, shade]);
            }
            for label in 1..=3u8 {
                let phase = t as f32 * 0.2 + label as f32 * 2.0 + self.seed as f32 * 0.7 + v as f32;
                let cx = (64.0 + 40.0 * phase.cos()) as usize;
                let cy = (64.0 + 35.0 * (0.8 * phase).sin()) as usize;
                for y in cy.saturating_sub(9)..(cy + 9).min(side) {
                    for x in cx.saturating_sub(9)..(cx + 9).min(side) {
                        let p = y * side + x;
                        self.seg[v][p] = label;
                        self.rgb[v][p * 3..p * 3 + 3].copy_from_slice(&[
                            80 * label,
                            250 - 60 * label,
                            40 * label,
                        ]);
                    }
                }
            }
        }
        for (i, x) in self.proprio.iter_mut().enumerate() {
            *x = ((t as f32) * 0.1 + i as f32 + self.seed as f32).sin() * 0.5;
        }
    }

    /// The proprio the next observation sends (to set a pose by hand after `render`).
    pub fn proprio_mut(&mut self) -> &mut [f32] {
        &mut self.proprio
    }

    /// The current views (external with mask, wrist with mask).
    pub fn views(&self) -> [View<'_>; 2] {
        let mk = |v: usize, role| View {
            role,
            width: Self::SIDE,
            height: Self::SIDE,
            rgb: &self.rgb[v],
            segmentation: Some(&self.seg[v]),
        };
        [mk(0, ViewRole::External), mk(1, ViewRole::Wrist)]
    }

    /// The wire image of the current observation as the client writes it: (header with the
    /// layout and `step_index` filled in, slice). For running the service's own engine
    /// in-process on the frames a test also serves.
    pub fn request(&self, step_index: u64) -> (samtm_shm_schemas::RequestHeader, Vec<u8>) {
        use samtm_shm_schemas::payload::{RequestLayout, TaskSpec};
        let views = self.views();
        let specs: Vec<_> = views.iter().map(|v| v.spec()).collect();
        let layout = RequestLayout::plan(&specs, self.proprio.len(), TaskSpec::None)
            .expect("the synthetic views fit the protocol");
        let mut header = samtm_shm_schemas::RequestHeader {
            step_index,
            ..Default::default()
        };
        layout.fill_header(&mut header);
        let mut slice = vec![0u8; layout.total_len];
        for (v, d) in views.iter().zip(&layout.views) {
            let at = d.image_offset as usize;
            slice[at..at + v.rgb.len()].copy_from_slice(v.rgb);
            if let Some(seg) = v.segmentation {
                let at = d.seg_offset as usize;
                slice[at..at + seg.len()].copy_from_slice(seg);
            }
        }
        for (i, x) in self.proprio.iter().enumerate() {
            let at = layout.proprio_offset + 4 * i;
            slice[at..at + 4].copy_from_slice(&x.to_le_bytes());
        }
        (header, slice)
    }

    /// The current observation.
    pub fn observation<'a>(&'a self, views: &'a [View<'a>], want_tracks: bool) -> Observation<'a> {
        Observation {
            views,
            proprio: &self.proprio,
            task: Default::default(),
            want_tracks,
        }
    }
}

/// A `samtm-test-client` child process printing one line per served step.
#[derive(Debug)]
pub struct ClientProcess {
    child: Child,
    lines: BufReader<ChildStdout>,
}

impl ClientProcess {
    /// Starts `bin --domain D --name N --seed S --steps K` (K = 0: until killed).
    pub fn spawn(bin: &str, domain: &str, name: &str, seed: u64, steps: u64) -> Self {
        let mut child = Command::new(bin)
            .args([
                "--domain",
                domain,
                "--name",
                name,
                "--seed",
                &seed.to_string(),
                "--steps",
                &steps.to_string(),
            ])
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .expect("spawn client");
        let lines = BufReader::new(child.stdout.take().expect("stdout"));
        Self { child, lines }
    }

    /// The next output line (None at end of output).
    pub fn next_line(&mut self) -> Option<String> {
        let mut s = String::new();
        match self.lines.read_line(&mut s) {
            Ok(0) | Err(_) => None,
            Ok(_) => Some(s.trim_end().to_owned()),
        }
    }

    /// kill -9.
    pub fn kill(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

impl Drop for ClientProcess {
    fn drop(&mut self) {
        self.kill();
    }
}
