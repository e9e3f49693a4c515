//! Loss history: every logged training step and every validation pass, saved with the
//! training state so plots and resumed runs see the whole curve.

use serde::{Deserialize, Serialize};

/// One training log point (averaged over `log_every` steps).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainPoint {
    pub step: u64,
    /// Total loss and its named parts, e.g. `[("track", ..), ("recon", ..)]`.
    pub loss: f64,
    pub parts: Vec<(String, f64)>,
    pub lr: f64,
    pub samples_per_s: f64,
}

/// One validation pass.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ValPoint {
    pub step: u64,
    pub loss: f64,
    pub parts: Vec<(String, f64)>,
}

#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct History {
    pub train: Vec<TrainPoint>,
    pub val: Vec<ValPoint>,
}

impl History {
    /// Drops points after `step` (a resumed run replays from its last checkpoint).
    pub fn truncate_after(&mut self, step: u64) {
        self.train.retain(|p| p.step <= step);
        self.val.retain(|p| p.step <= step);
    }

    pub fn last_val(&self) -> Option<&ValPoint> {
        self.val.last()
    }
}

/// Running mean of named loss parts between two log points.
#[derive(Debug, Default, Clone)]
pub struct Running {
    total: f64,
    parts: Vec<(String, f64)>,
    count: usize,
    samples: usize,
}

impl Running {
    pub fn add(&mut self, total: f64, parts: &[(&str, f64)], samples: usize) {
        if self.parts.is_empty() {
            self.parts = parts.iter().map(|(n, _)| ((*n).to_owned(), 0.0)).collect();
        }
        self.total += total;
        for (acc, (_, v)) in self.parts.iter_mut().zip(parts) {
            acc.1 += v;
        }
        self.count += 1;
        self.samples += samples;
    }

    pub fn is_empty(&self) -> bool {
        self.count == 0
    }

    pub fn samples(&self) -> usize {
        self.samples
    }

    /// The means, and resets.
    pub fn take(&mut self) -> (f64, Vec<(String, f64)>) {
        let n = self.count.max(1) as f64;
        let out = (
            self.total / n,
            self.parts.iter().map(|(k, v)| (k.clone(), v / n)).collect(),
        );
        *self = Self::default();
        out
    }
}
