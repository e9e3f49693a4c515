//! samtm-bench: latency and throughput figures (see `--help`).

use clap::{Parser, Subcommand};
use samtm_benches::{act, infer, ipc};

// candle allocates a fresh buffer per op; glibc malloc maps and unmaps the large ones every
// time (docs/candle-cpu-notes.md), mimalloc keeps them.
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

#[derive(Debug, Parser)]
#[command(
    name = "samtm-bench",
    version,
    about = "samtm benchmarks, baselines measured in the same run"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Planner, policy and full control step latency (candle vs PyTorch reference).
    Infer(infer::InferArgs),
    /// Round-trip overhead through the service path vs UDS, TCP and gRPC.
    Ipc(ipc::IpcArgs),
    /// LeRobot ACT compute: candle vs LeRobot's PyTorch on the same weights.
    Act(act::ActArgs),
}

fn main() -> anyhow::Result<()> {
    match Cli::parse().command {
        Command::Infer(args) => infer::run(&args),
        Command::Ipc(args) => ipc::run(&args),
        Command::Act(args) => act::run(&args),
    }
}
