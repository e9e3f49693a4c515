//! samtm-sampler: task-relevant query points for the track planner.
//!
//! One implementation is used at training time (samtm-train) and at serving time
//! (samtm-service), so a checkpoint sees the same point distribution in both.
//!
//! * [`SamplingConfig`] describes per-class quotas, the grid and the empty-mask rule.
//! * [`Sampler`] is a validated config; [`Sampler::sample_view`] fills caller-owned output
//!   buffers from a per-pixel class-label map ([`LabelMap`]), deterministically from a seed,
//!   using a reusable [`Scratch`] so a warm call does not allocate.
//! * [`double_grid`] is ATM's fixed grid.
//!
//! Points are normalised `(x / W, y / H)` of pixel centres, x = column. The rules are
//! documented in `docs/sampling.md`.

mod config;
mod error;
mod grid;
mod labels;
mod masks;
mod sampler;
mod seed;

pub use config::{ClassQuota, EmptyMaskRule, PointDraw, SamplingConfig, SamplingMode, ViewRole};
pub use error::{ConfigError, SampleError};
pub use grid::{double_grid, write_double_grid};
pub use labels::LabelMap;
pub use sampler::{SampleSummary, Sampler, Scratch, GRID_LABEL};
pub use seed::derive_seed;
