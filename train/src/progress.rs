//! The progress bar: step count, loss and samples per second.

use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};

/// Creates a bar for `total` steps starting at `start`; hidden when `quiet` (tests, logs).
pub fn bar(total: u64, start: u64, label: &str, quiet: bool) -> ProgressBar {
    let pb = ProgressBar::with_draw_target(Some(total), ProgressDrawTarget::stderr_with_hz(4));
    if quiet {
        pb.set_draw_target(ProgressDrawTarget::hidden());
    }
    let style = ProgressStyle::with_template(
        "{prefix} [{elapsed_precise}] {bar:30} {pos}/{len} (eta {eta}) {msg}",
    )
    .unwrap_or_else(|_| ProgressStyle::default_bar());
    pb.set_style(style);
    pb.set_prefix(label.to_owned());
    pb.set_position(start);
    pb
}

/// The bar's message: loss, its parts and the throughput.
pub fn message(loss: f64, parts: &[(String, f64)], samples_per_s: f64, lr: f64) -> String {
    let mut s = format!("loss {loss:.5}");
    if parts.len() > 1 {
        for (name, v) in parts {
            s.push_str(&format!(" {name} {v:.5}"));
        }
    }
    s.push_str(&format!(" | {samples_per_s:.1} samples/s | lr {lr:.2e}"));
    s
}
