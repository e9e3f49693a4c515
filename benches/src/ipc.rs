//! `samtm-bench ipc`: round-trip overhead of the samtm service path (validation, session
//! lookup, query-point sampling, batching, ensembling; the network replaced by an engine that
//! only reads the payload) over iceoryx2 shared memory, against the same payload bytes over a
//! Unix domain socket, TCP loopback and gRPC (tonic, protobuf bytes), all in the same run.
//! Like for like: every server reads every byte of the payload into a checksum
//! ([`checksum`]) and answers it, the client checks it; each transport runs with both sides
//! polling (spinning) and both sides sleeping in the kernel where it can (gRPC only sleeps:
//! tokio waits in epoll). Then throughput of the real (small) model with 1, 4 and 8 clients,
//! batching on and off.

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
    /// Only these transports of the latency part (samtm-shm, samtm-shm-inplace,
    /// samtm-inplace+qp, uds, tcp, grpc), e.g. for a profiler [default: all].
    #[arg(long, value_delimiter = ',')]
    pub only: Vec<String>,
    /// The samtm spin-then-sleep rows: how long service and client spin before sleeping
    /// (microseconds; their default is 50).
    #[arg(long, default_value_t = 50)]
    pub spin_us: u64,
}

/// How both sides of a transport wait for the other.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Mode {
    /// Both spin (non-blocking reads in a loop; samtm: `WaitMode::Poll`, `ClientWait::Poll`).
    Poll,
    /// Both sleep in the kernel at once (blocking reads; samtm: events, no spinning).
    Sleep,
    /// samtm's default: spin `spin_us` before sleeping on the event, on both sides.
    SpinThenSleep,
}

impl Mode {
    /// Name in the output.
    pub fn name(self) -> &'static str {
        match self {
            Mode::Poll => "poll",
            Mode::Sleep => "sleep",
            Mode::SpinThenSleep => "spin+sleep",
        }
    }
}

/// The work every server does on a request: reads each byte once into a sum (wrapping, so it
/// does not depend on where the bytes lie or how they are split), as a model's preprocessing
/// reads each pixel. The samtm engine sums each view's image and labels and the proprio; the
/// other servers the same bytes in one buffer.
pub fn checksum(bytes: &[u8]) -> u32 {
    // Eight bytes at a time: the even and odd bytes of each word add into 16-bit lanes, which
    // cannot overflow within a block of 256 words (256 x 255 < 2^16); each block's lanes are
    // then added up. The same sum as byte by byte, several times faster.
    const LANES: u64 = 0x00FF_00FF_00FF_00FF;
    let fold = |acc: u64| {
        (0..4)
            .map(|i| ((acc >> (16 * i)) & 0xFFFF) as u32)
            .sum::<u32>()
    };
    let mut sum = 0u32;
    let mut blocks = bytes.chunks_exact(8 * 256);
    for block in &mut blocks {
        let (mut even, mut odd) = (0u64, 0u64);
        for word in block.chunks_exact(8) {
            let mut w = [0u8; 8];
            w.copy_from_slice(word);
            let w = u64::from_le_bytes(w);
            even += w & LANES;
            odd += (w >> 8) & LANES;
        }
        sum = sum.wrapping_add(fold(even)).wrapping_add(fold(odd));
    }
    blocks
        .remainder()
        .iter()
        .fold(sum, |sum, &b| sum.wrapping_add(u32::from(b)))
}

/// A checksum as the samtm engine answers it, in an f32 (exact below 2^24).
pub fn checksum_f32(sum: u32) -> f32 {
    (sum & 0x00FF_FFFF) as f32
}

/// Transport names of the latency part.
pub const TRANSPORTS: [&str; 6] = [
    "samtm-shm",
    "samtm-shm-inplace",
    "samtm-inplace+qp",
    "uds",
    "tcp",
    "grpc",
];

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
/// Response bytes of the socket and gRPC servers: a samtm step response's size (240-byte
/// header + action + 8 x 7 chunk); the checksum is in its first 4 bytes.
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
            for mode in [Mode::Poll, Mode::Sleep, Mode::SpinThenSleep] {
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
        type Baseline = fn(Payload, Mode, usize, usize) -> anyhow::Result<Figures>;
        let baselines: [(&str, Baseline, &[Mode]); 3] = [
            ("uds", sockets::uds_latency, &[Mode::Poll, Mode::Sleep]),
            ("tcp", sockets::tcp_latency, &[Mode::Poll, Mode::Sleep]),
            ("grpc", grpc::latency, &[Mode::Sleep]),
        ];
        for (transport, bench, modes) in baselines {
            if !wanted(transport) {
                continue;
            }
            for &mode in modes {
                let f = bench(payload, mode, args.warmup, args.iterations)?;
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

#[cfg(test)]
mod tests {
    use super::checksum;

    #[test]
    fn checksum_is_the_byte_sum_wherever_the_bytes_are_split() {
        let bytes: Vec<u8> = (0..10_000u32)
            .map(|i| (i * 131 % 251) as u8 | 0x80)
            .collect();
        let plain = |b: &[u8]| b.iter().fold(0u32, |s, &x| s.wrapping_add(u32::from(x)));
        assert_eq!(checksum(&bytes), plain(&bytes));
        let (a, b) = bytes.split_at(4_099);
        assert_eq!(
            checksum(a).wrapping_add(checksum(b)),
            checksum(&bytes),
            "a split buffer sums the same"
        );
        assert_eq!(checksum(&[255; 2048 * 3 + 5]), 255 * (2048 * 3 + 5));
    }
}
