//! `samtm-bench ipc`: round-trip overhead of the service path against other transports.

/// Arguments of `samtm-bench ipc`.
#[derive(Debug, clap::Args)]
pub struct IpcArgs {}

/// Runs the IPC benchmark.
pub fn run(_args: &IpcArgs) -> anyhow::Result<()> {
    anyhow::bail!("samtm-bench ipc is not built yet")
}
