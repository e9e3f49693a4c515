//! Temporal ensembling of action chunks (as in ACT): every chunk predicted at step `t0` covers
//! steps `t0 .. t0 + k`; the action for step `t` averages the rows of all chunks still covering
//! `t` with weights `w_i = exp(-m * i)`, `i = 0` for the oldest of them.
//!
//! Storage is allocated once per session: at most `ceil(k / s)` chunks cover a step.
//!
//! What m means: with n chunks covering a step, the newest weighs `exp(-m (n - 1))` of the
//! oldest. m > 0 favours the older predictions (ACT's choice, smoother, with lag), m < 0 the
//! newer ones (more reactive), m = 0 is a plain mean. ACT's m = 0.01 was set for k = 100; for
//! k = 8, s = 1 it gives weights 1.00 .. 0.93, a near-uniform mean over 8 steps of predictions.
//! The accepted range is |m| <= [`MAX_DECAY`]; the weights are computed relative to the
//! heaviest one, so every m in range gives finite actions.

/// Largest |m| accepted. At |m| = 10 exactly one chunk is used: the oldest covering the step
/// for m = 10, the newest for m = -10 (LeRobot's `n_action_steps` chunk execution with period
/// s = n_action_steps); every |m| below it weighs all covering chunks.
pub const MAX_DECAY: f32 = 10.0;

/// Why an ensembler cannot be built or fed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum EnsembleError {
    /// k, s, A or m out of range.
    #[error("invalid ensembling parameters: k={chunk} s={period} A={action_dim} m={decay} (need 1 <= s <= k, A >= 1, |m| <= 10)")]
    Params {
        /// Chunk length.
        chunk: usize,
        /// Query period.
        period: usize,
        /// Action dimension.
        action_dim: usize,
        /// Decay.
        decay: f32,
    },
    /// A chunk of the wrong length was pushed.
    #[error("chunk has {got} values, expected k*A = {expected}")]
    ChunkLen {
        /// Got.
        got: usize,
        /// Expected.
        expected: usize,
    },
    /// No stored chunk covers the step.
    #[error("no chunk covers step {0}")]
    Uncovered(u64),
}

/// Chunk and ensembling parameters of one session.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EnsembleParams {
    /// Chunk length k.
    pub chunk: usize,
    /// Query period s (the model runs every s steps).
    pub period: usize,
    /// Action dimension A.
    pub action_dim: usize,
    /// Decay m of the weights.
    pub decay: f32,
}

impl EnsembleParams {
    /// Checks 1 <= s <= k, A >= 1, |m| <= [`MAX_DECAY`] (NaN is out of range).
    pub fn validate(&self) -> Result<(), EnsembleError> {
        let ok = self.chunk >= 1
            && self.period >= 1
            && self.period <= self.chunk
            && self.action_dim >= 1
            && self.decay.abs() <= MAX_DECAY;
        if ok {
            Ok(())
        } else {
            Err(EnsembleError::Params {
                chunk: self.chunk,
                period: self.period,
                action_dim: self.action_dim,
                decay: self.decay,
            })
        }
    }

    /// Most chunks that can cover one step.
    pub fn capacity(&self) -> usize {
        self.chunk.div_ceil(self.period)
    }
}

/// A session's recent chunks in a ring.
#[derive(Debug, Clone)]
pub struct Ensembler {
    params: EnsembleParams,
    /// `capacity` slots of k*A values.
    rows: Vec<f32>,
    /// Start step of each slot's chunk.
    starts: Vec<u64>,
    /// Slots in use (oldest first from `head`).
    len: usize,
    head: usize,
}

impl Ensembler {
    /// An empty ensembler.
    pub fn new(params: EnsembleParams) -> Result<Self, EnsembleError> {
        params.validate()?;
        let cap = params.capacity();
        Ok(Self {
            params,
            rows: vec![0.0; cap * params.chunk * params.action_dim],
            starts: vec![0; cap],
            len: 0,
            head: 0,
        })
    }

    /// The parameters.
    pub fn params(&self) -> &EnsembleParams {
        &self.params
    }

    /// Forgets every chunk.
    pub fn clear(&mut self) {
        self.len = 0;
        self.head = 0;
    }

    /// Stores the chunk predicted at step `start` (the newest), dropping the oldest when full.
    pub fn push(&mut self, start: u64, chunk: &[f32]) -> Result<(), EnsembleError> {
        let n = self.params.chunk * self.params.action_dim;
        if chunk.len() != n {
            return Err(EnsembleError::ChunkLen {
                got: chunk.len(),
                expected: n,
            });
        }
        let cap = self.starts.len();
        let slot = (self.head + self.len) % cap;
        if self.len == cap {
            self.head = (self.head + 1) % cap;
        } else {
            self.len += 1;
        }
        self.starts[slot] = start;
        self.rows[slot * n..(slot + 1) * n].copy_from_slice(chunk);
        Ok(())
    }

    /// The newest chunk and its start step.
    pub fn latest(&self) -> Option<(u64, &[f32])> {
        if self.len == 0 {
            return None;
        }
        let n = self.params.chunk * self.params.action_dim;
        let slot = (self.head + self.len - 1) % self.starts.len();
        Some((self.starts[slot], &self.rows[slot * n..(slot + 1) * n]))
    }

    /// Writes the ensembled action for `step` into `out` (A values).
    pub fn action(&self, step: u64, out: &mut [f32]) -> Result<(), EnsembleError> {
        let (k, a) = (self.params.chunk, self.params.action_dim);
        if out.len() != a {
            return Err(EnsembleError::ChunkLen {
                got: out.len(),
                expected: a,
            });
        }
        out.fill(0.0);
        let cap = self.starts.len();
        let covers = |slot: usize| {
            let start = self.starts[slot];
            step >= start && step - start < k as u64
        };
        let n = (0..self.len)
            .filter(|j| covers((self.head + j) % cap))
            .count();
        // Exponents relative to the heaviest weight (the oldest for m >= 0, the newest for
        // m < 0): the largest weight is 1, so the sum never overflows.
        let m = f64::from(self.params.decay);
        let shift = if m < 0.0 {
            n.saturating_sub(1) as f64
        } else {
            0.0
        };
        // At the limit one chunk only (exactly: e^-10 would still mix in 4.5e-5 of the others).
        let only =
            (m.abs() >= f64::from(MAX_DECAY))
                .then(|| if m > 0.0 { 0 } else { n.saturating_sub(1) });
        let mut total = 0.0f64;
        let mut i = 0usize; // index among covering chunks, 0 = oldest
        for j in 0..self.len {
            let slot = (self.head + j) % cap;
            if !covers(slot) {
                continue;
            }
            let start = self.starts[slot];
            let w = match only {
                Some(o) if o == i => 1.0,
                Some(_) => 0.0,
                None => (-m * (i as f64 - shift)).exp(),
            };
            let row = (step - start) as usize;
            let base = slot * k * a + row * a;
            for (o, v) in out.iter_mut().zip(&self.rows[base..base + a]) {
                *o += (w * *v as f64) as f32;
            }
            total += w;
            i += 1;
        }
        if i == 0 {
            return Err(EnsembleError::Uncovered(step));
        }
        let inv = (1.0 / total) as f32;
        out.iter_mut().for_each(|o| *o *= inv);
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn params(k: usize, s: usize, m: f32) -> EnsembleParams {
        EnsembleParams {
            chunk: k,
            period: s,
            action_dim: 2,
            decay: m,
        }
    }

    #[test]
    fn single_chunk_is_returned_row_by_row() {
        let mut e = Ensembler::new(params(3, 3, 0.5)).unwrap();
        e.push(10, &[1.0, 2.0, 3.0, 4.0, 5.0, 6.0]).unwrap();
        let mut out = [0.0; 2];
        e.action(11, &mut out).unwrap();
        assert_eq!(out, [3.0, 4.0]);
        assert_eq!(e.action(13, &mut out), Err(EnsembleError::Uncovered(13)));
    }

    #[test]
    fn weights_favour_the_oldest_chunk() {
        // k=2, s=1: step 1 is covered by the chunk of step 0 (i=0) and of step 1 (i=1).
        let m = 0.7f32;
        let mut e = Ensembler::new(params(2, 1, m)).unwrap();
        e.push(0, &[0.0, 0.0, 10.0, 20.0]).unwrap();
        e.push(1, &[30.0, 40.0, 0.0, 0.0]).unwrap();
        let mut out = [0.0; 2];
        e.action(1, &mut out).unwrap();
        let w1 = (-m as f64).exp();
        let x = (10.0 + w1 * 30.0) / (1.0 + w1);
        let y = (20.0 + w1 * 40.0) / (1.0 + w1);
        assert!((out[0] as f64 - x).abs() < 1e-5 && (out[1] as f64 - y).abs() < 1e-5);
    }

    #[test]
    fn ring_drops_chunks_that_no_longer_cover() {
        let mut e = Ensembler::new(params(4, 2, 0.0)).unwrap();
        assert_eq!(e.params().capacity(), 2);
        for t in [0u64, 2, 4] {
            e.push(t, &[t as f32; 8]).unwrap();
        }
        let mut out = [0.0; 2];
        e.action(5, &mut out).unwrap();
        assert_eq!(out, [3.0, 3.0]); // mean of chunks 2 and 4
        assert_eq!(e.latest().unwrap().0, 4);
    }

    #[test]
    fn bad_params_are_typed_errors() {
        assert!(Ensembler::new(params(2, 3, 0.1)).is_err());
        assert!(Ensembler::new(params(2, 1, f32::NAN)).is_err());
        assert!(Ensembler::new(params(2, 1, -MAX_DECAY - 0.01)).is_err());
        assert!(Ensembler::new(params(2, 1, f32::INFINITY)).is_err());
    }

    #[test]
    fn extreme_decays_in_range_give_finite_actions() {
        // -50 made exp(-m i) overflow to inf and the action NaN (issue 15); the range is now
        // |m| <= 10 and the weights are relative to the heaviest, so the extremes select the
        // newest (m = -10) or the oldest (m = 10) chunk.
        for (m, want) in [(-MAX_DECAY, 7.0f32), (MAX_DECAY, 0.0), (0.0, 3.5)] {
            let mut e = Ensembler::new(params(8, 1, m)).unwrap();
            for t in 0..8u64 {
                e.push(t, &[t as f32; 16]).unwrap();
            }
            let mut out = [0.0; 2];
            e.action(7, &mut out).unwrap();
            assert!(out.iter().all(|v| v.is_finite()), "m={m}: {out:?}");
            assert!((out[0] - want).abs() < 1e-3, "m={m}: {out:?} vs {want}");
        }
    }

    #[test]
    fn negative_decay_favours_the_newest_chunk() {
        let m = -0.7f32;
        let mut e = Ensembler::new(params(2, 1, m)).unwrap();
        e.push(0, &[0.0, 0.0, 10.0, 20.0]).unwrap();
        e.push(1, &[30.0, 40.0, 0.0, 0.0]).unwrap();
        let mut out = [0.0; 2];
        e.action(1, &mut out).unwrap();
        let w1 = (0.7f64).exp(); // weight of the newest relative to the oldest
        let x = (10.0 + w1 * 30.0) / (1.0 + w1);
        assert!((out[0] as f64 - x).abs() < 1e-4, "{out:?} vs {x}");
    }

    #[test]
    fn the_decay_limit_selects_one_chunk_exactly() {
        for (m, want) in [(-MAX_DECAY, 30.0f32), (MAX_DECAY, 10.0)] {
            let mut e = Ensembler::new(params(2, 1, m)).unwrap();
            e.push(0, &[0.0, 0.0, 10.0, 20.0]).unwrap();
            e.push(1, &[30.0, 40.0, 0.0, 0.0]).unwrap();
            let mut out = [0.0; 2];
            e.action(1, &mut out).unwrap();
            assert_eq!(out[0], want, "m = {m}");
        }
    }
}
