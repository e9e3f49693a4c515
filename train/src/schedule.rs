//! Learning-rate schedule: linear warm-up, then cosine decay to a floor.

use serde::{Deserialize, Serialize};

/// Linear warm-up from `warmup_start * peak` to `peak` over `warmup_steps`, then a half cosine
/// from `peak` to `floor * peak` at `total_steps` (constant afterwards).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct CosineSchedule {
    pub peak: f64,
    pub warmup_steps: u64,
    pub total_steps: u64,
    /// Fraction of the peak at the start of the warm-up (ATM warms up from lr / 10).
    pub warmup_start: f64,
    /// Fraction of the peak at the end of the cosine.
    pub floor: f64,
}

impl CosineSchedule {
    /// A schedule with ATM's warm-up start (peak / 10) and a floor of peak / 100.
    pub fn new(peak: f64, warmup_steps: u64, total_steps: u64) -> Self {
        Self {
            peak,
            warmup_steps,
            total_steps,
            warmup_start: 0.1,
            floor: 0.01,
        }
    }

    /// Learning rate for the optimiser step with index `step` (0-based).
    pub fn lr(&self, step: u64) -> f64 {
        if step < self.warmup_steps {
            let frac = step as f64 / self.warmup_steps as f64;
            return self.peak * (self.warmup_start + (1.0 - self.warmup_start) * frac);
        }
        let decay_steps = self.total_steps.saturating_sub(self.warmup_steps).max(1);
        let progress = ((step - self.warmup_steps) as f64 / decay_steps as f64).min(1.0);
        let cosine = 0.5 * (1.0 + (std::f64::consts::PI * progress).cos());
        self.peak * (self.floor + (1.0 - self.floor) * cosine)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn warms_up_then_decays() {
        let s = CosineSchedule::new(1e-3, 10, 110);
        assert!((s.lr(0) - 1e-4).abs() < 1e-12);
        assert!((s.lr(5) - 5.5e-4).abs() < 1e-12);
        assert!((s.lr(10) - 1e-3).abs() < 1e-12);
        assert!((s.lr(60) - 1e-3 * (0.01 + 0.99 * 0.5)).abs() < 1e-12);
        assert!((s.lr(110) - 1e-5).abs() < 1e-12);
        assert!((s.lr(1000) - 1e-5).abs() < 1e-12);
        for step in 10..110 {
            assert!(s.lr(step + 1) <= s.lr(step));
        }
    }

    #[test]
    fn no_warmup_starts_at_the_peak() {
        let s = CosineSchedule::new(2e-4, 0, 100);
        assert!((s.lr(0) - 2e-4).abs() < 1e-12);
    }
}
