//! Percentiles and output formatting.

use std::time::Duration;

/// One measured configuration.
#[derive(Debug, Clone)]
pub struct Figures {
    /// samtm-shm, uds, tcp, grpc.
    pub transport: &'static str,
    /// poll or blocking.
    pub mode: &'static str,
    /// Payload name.
    pub payload: &'static str,
    /// Percentiles in microseconds.
    pub p50_us: f64,
    /// 99th.
    pub p99_us: f64,
    /// 99.9th.
    pub p999_us: f64,
    /// Maximum.
    pub max_us: f64,
    /// Throughput part only.
    pub throughput: Option<Throughput>,
}

/// A throughput configuration's result.
#[derive(Debug, Clone, Copy)]
pub struct Throughput {
    /// Clients stepping at once.
    pub clients: usize,
    /// Dynamic batching on.
    pub batching: bool,
    /// Served steps per second, all clients together.
    pub steps_per_s: f64,
    /// Model steps per forward pass (the service's ModelSteps / ModelRuns).
    pub mean_batch: f64,
}

impl Figures {
    /// From round-trip samples.
    pub fn from_samples(
        transport: &'static str,
        mode: &'static str,
        payload: &'static str,
        samples: &mut [Duration],
    ) -> Self {
        samples.sort_unstable();
        let pick = |q: f64| {
            if samples.is_empty() {
                return 0.0;
            }
            let idx = ((samples.len() as f64 * q).ceil() as usize).clamp(1, samples.len()) - 1;
            samples[idx].as_secs_f64() * 1e6
        };
        Self {
            transport,
            mode,
            payload,
            p50_us: pick(0.5),
            p99_us: pick(0.99),
            p999_us: pick(0.999),
            max_us: samples.last().map_or(0.0, |d| d.as_secs_f64() * 1e6),
            throughput: None,
        }
    }

    /// JSON line.
    pub fn json(&self) -> String {
        let mut v = serde_json::json!({
            "transport": self.transport, "mode": self.mode, "payload": self.payload,
            "p50_us": round(self.p50_us), "p99_us": round(self.p99_us),
            "p999_us": round(self.p999_us), "max_us": round(self.max_us),
        });
        if let Some(t) = self.throughput {
            v["clients"] = t.clients.into();
            v["batching"] = t.batching.into();
            v["steps_per_s"] = round(t.steps_per_s).into();
            v["mean_batch"] = round(t.mean_batch).into();
        }
        v.to_string()
    }

    /// Table header.
    pub fn header() -> String {
        format!(
            "{:<17} {:<10} {:<28} {:>9} {:>9} {:>9} {:>9}  {}",
            "transport", "mode", "payload", "p50 us", "p99 us", "p99.9 us", "max us", "throughput"
        )
    }

    /// Table row.
    pub fn row(&self) -> String {
        let tp = self.throughput.map_or(String::new(), |t| {
            format!(
                "{} clients, batching {}: {:.0} steps/s, mean batch {:.1}",
                t.clients,
                if t.batching { "on" } else { "off" },
                t.steps_per_s,
                t.mean_batch
            )
        });
        format!(
            "{:<17} {:<10} {:<28} {:>9.1} {:>9.1} {:>9.1} {:>9.1}  {tp}",
            self.transport,
            self.mode,
            self.payload,
            self.p50_us,
            self.p99_us,
            self.p999_us,
            self.max_us
        )
    }
}

fn round(x: f64) -> f64 {
    (x * 100.0).round() / 100.0
}

/// LeRobot's measured serving overhead at p50, lower end (ms; ../shared/docs/lerobot-act.md).
const LEROBOT_OVERHEAD_P50_MS: f64 = 7.5;

/// Prints the goals against this run's figures, each comparison like for like
/// (polling against polling, sleeping against sleeping).
pub fn print_goals(all: &[Figures]) {
    let find = |t: &str, m: &str, p: &str| {
        all.iter()
            .find(|f| f.transport == t && f.mode == m && f.payload == p)
    };
    println!();
    for payload in super::Payload::ALL.map(|p| p.name()) {
        for transport in
            [super::samtm::Fill::Copy, super::samtm::Fill::InPlace].map(|f| f.transport())
        {
            let (Some(poll), Some(sleep), Some(uds_poll), Some(uds_sleep), Some(grpc)) = (
                find(transport, "poll", payload),
                find(transport, "sleep", payload),
                find("uds", "poll", payload),
                find("uds", "sleep", payload),
                find("grpc", "sleep", payload),
            ) else {
                continue;
            };
            println!(
                "{payload} {transport}: polling p50 {:.1} us / p99 {:.1} us vs UDS polling {:.1} / {:.1}; \
                 sleeping p50 {:.1} us vs UDS sleeping {:.1}; gRPC p50 / samtm sleeping p50 = {:.0}x \
                 (goal >= 20x; / samtm polling {:.0}x); LeRobot's {LEROBOT_OVERHEAD_P50_MS} ms / samtm \
                 sleeping p50 = {:.0}x (goal >= 1000x)",
                poll.p50_us,
                poll.p99_us,
                uds_poll.p50_us,
                uds_poll.p99_us,
                sleep.p50_us,
                uds_sleep.p50_us,
                grpc.p50_us / sleep.p50_us.max(1e-9),
                grpc.p50_us / poll.p50_us.max(1e-9),
                LEROBOT_OVERHEAD_P50_MS * 1e3 / sleep.p50_us.max(1e-9),
            );
        }
    }
    println!();
}
