//! `samtm-bench infer`: planner, policy and full-step latency.

/// Arguments of `samtm-bench infer`.
#[derive(Debug, clap::Args)]
pub struct InferArgs {}

/// Runs the inference benchmark.
pub fn run(_args: &InferArgs) -> anyhow::Result<()> {
    anyhow::bail!("samtm-bench infer is not built yet")
}
