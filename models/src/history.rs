//! Per-session temporal history of the policy: the temporal tokens of the last `window` steps,
//! without position encoding (positions are re-assigned every step, oldest kept = 0), and the
//! newest step's proprio (for a head that reads the proprio's change, `head_proprio`).

use std::collections::VecDeque;

use candle_core::Tensor;

use crate::error::Result;

/// One session's history. Cheap to clone (tensors are reference counted). Start each episode
/// with [`PolicyHistory::new`] (or [`PolicyHistory::clear`]).
#[derive(Debug, Clone, Default)]
pub struct PolicyHistory {
    steps: VecDeque<Tensor>,
    /// (P,) normalised proprio of the newest step, all groups concatenated.
    last_proprio: Option<Tensor>,
}

impl PolicyHistory {
    /// An empty history (start of an episode).
    pub fn new() -> Self {
        Self::default()
    }

    /// Steps currently held (at most the policy's window).
    pub fn len(&self) -> usize {
        self.steps.len()
    }

    /// True at the start of an episode.
    pub fn is_empty(&self) -> bool {
        self.steps.is_empty()
    }

    /// Forgets every step.
    pub fn clear(&mut self) {
        self.steps.clear();
        self.last_proprio = None;
    }

    /// Shape of one stored step (tokens_per_step, temporal_width), if any.
    pub(crate) fn token_shape(&self) -> Option<&[usize]> {
        self.steps.front().map(|t| t.dims())
    }

    /// The newest step's proprio, if any step was pushed with one.
    pub(crate) fn last_proprio(&self) -> Option<&Tensor> {
        self.last_proprio.as_ref()
    }

    /// A copy with `step` appended and the oldest steps dropped to keep at most `window`;
    /// `proprio` becomes the newest step's proprio.
    pub(crate) fn pushed(&self, step: Tensor, proprio: Option<Tensor>, window: usize) -> Self {
        let mut steps = self.steps.clone();
        steps.push_back(step);
        while steps.len() > window {
            steps.pop_front();
        }
        Self {
            steps,
            last_proprio: proprio,
        }
    }

    /// (S, tokens_per_step, temporal_width).
    pub(crate) fn stacked(&self) -> Result<Tensor> {
        let v: Vec<&Tensor> = self.steps.iter().collect();
        Ok(Tensor::stack(&v, 0)?)
    }
}
