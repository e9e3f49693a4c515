//! `samtm-bench ipc`: round-trip overhead of the samtm service path (validation, session
//! lookup, batching, ensembling; the network replaced by a no-op engine) over iceoryx2 shared
//! memory, against the same payloads over a Unix domain socket, TCP loopback and gRPC (tonic,
//! protobuf bytes), each with a minimal echo server, all in the same run. Then throughput of
//! the real (small) model with 1, 4 and 8 clients, batching on and off.

mod grpc;
mod samtm;
mod sockets;
mod stats;
mod throughput;

use std::path::PathBuf;

pub use stats::{Figures, Throughput};

/// Arguments of `samtm-bench ipc`.
#[derive(Debug, clap::Args)]
pub struct IpcArgs {
    /// One JSON object per line instead of a table.
    #[arg(long)]
    pub json: bool,
    /// Timed round trips per (transport, mode, payload).
    #[arg(long, default_value_t = 10_000)]
    pub iterations: usize,
    /// Untimed round trips first.
    #[arg(long, default_value_t = 1_000)]
    pub warmup: usize,
    /// Seconds per throughput configuration (0 skips the throughput part).
    #[arg(long, default_value_t = 2.0)]
    pub throughput_secs: f64,
    /// Checkpoint for the throughput part [default: a freshly initialised samtm-small one].
    #[arg(long)]
    pub checkpoint: Option<PathBuf>,
    /// Only these transports of the latency part (samtm-shm, samtm-shm-inplace, uds, tcp,
    /// grpc), e.g. for a profiler [default: all].
    #[arg(long, value_delimiter = ',')]
    pub only: Vec<String>,
    /// Blocking rows: how long service and client spin before sleeping (microseconds; their
    /// default is 50, 0 measures pure sleeping).
    #[arg(long, default_value_t = 50)]
    pub spin_us: u64,
}

/// Transport names of the latency part.
pub const TRANSPORTS: [&str; 5] = ["samtm-shm", "samtm-shm-inplace", "uds", "tcp", "grpc"];

/// The two payloads of the issue.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Payload {
    /// (a) two 128x128 RGB views with segmentation, 9 proprio values.
    TwoSmallViews,
    /// (b) one 640x480 RGB view, 9 proprio values.
    OneVga,
}

impl Payload {
    /// Both.
    pub const ALL: [Payload; 2] = [Payload::TwoSmallViews, Payload::OneVga];

    /// Name in the output.
    pub fn name(self) -> &'static str {
        match self {
            Payload::TwoSmallViews => "a:2x128x128rgb+seg+proprio",
            Payload::OneVga => "b:1x640x480rgb+proprio",
        }
    }

    /// (width, height, segmentation) per view.
    pub fn views(self) -> &'static [(u32, u32, bool)] {
        match self {
            Payload::TwoSmallViews => &[(128, 128, true), (128, 128, true)],
            Payload::OneVga => &[(640, 480, false)],
        }
    }

    /// Request bytes (images, masks, proprio).
    pub fn bytes(self) -> usize {
        self.views()
            .iter()
            .map(|&(w, h, s)| (w * h) as usize * (3 + s as usize))
            .sum::<usize>()
            + PROPRIO * 4
    }
}

/// Proprio values in every payload.
pub const PROPRIO: usize = 9;
/// Response bytes of the socket and gRPC echo servers: a samtm step response's size
/// (240-byte header + action + 8 x 7 chunk).
pub const RESPONSE_BYTES: usize = 240 + (7 + 8 * 7) * 4;

/// Runs the IPC benchmark.
pub fn run(args: &IpcArgs) -> anyhow::Result<()> {
    anyhow::ensure!(args.iterations >= 1, "--iterations must be at least 1");
    if let Some(bad) = args.only.iter().find(|t| !TRANSPORTS.contains(&t.as_str())) {
        anyhow::bail!(
            "--only: unknown transport {bad:?} (known: {})",
            TRANSPORTS.join(", ")
        );
    }
    let wanted = |t: &str| args.only.is_empty() || args.only.iter().any(|o| o == t);
    let mut all = Vec::new();
    let report = |f: &Figures| {
        if args.json {
            println!("{}", f.json());
        } else {
            println!("{}", f.row());
        }
    };
    if !args.json {
        println!(
            "samtm-bench ipc: {} timed round trips each (after {} warm-up)",
            args.iterations, args.warmup
        );
        println!("{}", Figures::header());
    }
    for payload in Payload::ALL {
        for fill in samtm::Fill::ALL {
            if !wanted(fill.transport()) {
                continue;
            }
            for mode in [samtm::Mode::Poll, samtm::Mode::Blocking] {
                let f = samtm::latency(
                    payload,
                    mode,
                    fill,
                    args.spin_us,
                    args.warmup,
                    args.iterations,
                )?;
                report(&f);
                all.push(f);
            }
        }
        type Baseline = fn(Payload, usize, usize) -> anyhow::Result<Figures>;
        let baselines: [(&str, Baseline); 3] = [
            ("uds", sockets::uds_latency),
            ("tcp", sockets::tcp_latency),
            ("grpc", grpc::latency),
        ];
        for (transport, bench) in baselines {
            if wanted(transport) {
                let f = bench(payload, args.warmup, args.iterations)?;
                report(&f);
                all.push(f);
            }
        }
    }
    if !args.json {
        stats::print_goals(&all);
    }
    if args.throughput_secs > 0.0 {
        for f in throughput::run(args.checkpoint.as_deref(), args.throughput_secs)? {
            report(&f);
        }
    }
    Ok(())
}
