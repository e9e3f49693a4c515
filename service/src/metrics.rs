//! Counters and a window of recent step latencies for the health query. Recording is
//! allocation-free; percentiles are computed (with one copy) only when asked for.

use std::time::Instant;

use samtm_shm_schemas::{Metric, NUM_METRICS};

const WINDOW: usize = 8192;

/// Service metrics.
#[derive(Debug)]
pub struct Metrics {
    started: Instant,
    counters: [u64; NUM_METRICS],
    latencies_ns: Vec<u64>,
    next: usize,
    filled: usize,
}

impl Metrics {
    /// Empty metrics, the uptime clock starts now.
    pub fn new() -> Self {
        Self {
            started: Instant::now(),
            counters: [0; NUM_METRICS],
            latencies_ns: vec![0; WINDOW],
            next: 0,
            filled: 0,
        }
    }

    /// Adds `n` to a counter.
    pub fn add(&mut self, metric: Metric, n: u64) {
        self.counters[metric as usize] += n;
    }

    /// Records one step's service-side latency.
    pub fn record_latency(&mut self, ns: u64) {
        self.latencies_ns[self.next] = ns;
        self.next = (self.next + 1) % WINDOW;
        self.filled = (self.filled + 1).min(WINDOW);
    }

    /// A counter's value.
    pub fn get(&self, metric: Metric) -> u64 {
        self.counters[metric as usize]
    }

    /// All metrics in `Metric` order, with percentiles and uptime filled in.
    pub fn snapshot(&self, open_sessions: usize) -> [u64; NUM_METRICS] {
        let mut out = self.counters;
        out[Metric::OpenSessions as usize] = open_sessions as u64;
        out[Metric::UptimeMs as usize] = self.started.elapsed().as_millis() as u64;
        let mut window = self.latencies_ns[..self.filled].to_vec();
        window.sort_unstable();
        let pick = |q: f64| -> u64 {
            if window.is_empty() {
                return 0;
            }
            let idx = ((window.len() as f64 * q).ceil() as usize).clamp(1, window.len()) - 1;
            window[idx]
        };
        out[Metric::P50Ns as usize] = pick(0.5);
        out[Metric::P99Ns as usize] = pick(0.99);
        out[Metric::P999Ns as usize] = pick(0.999);
        out[Metric::MaxNs as usize] = window.last().copied().unwrap_or(0);
        out
    }
}

impl Default for Metrics {
    fn default() -> Self {
        Self::new()
    }
}
