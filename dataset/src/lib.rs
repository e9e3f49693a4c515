//! samtm-dataset: the episode file format shared by the ManiSkill collector (Python writer)
//! and samtm-train (Rust reader).
//!
//! One safetensors file per episode (tensor names in [`names`], exact layout in
//! `docs/dataset.md`). [`Episode::open`] memory-maps a file and validates all of it (an error
//! names the file and the field), then hands out zero-copy per-step slices.
//! [`EpisodeWriter`] writes the same format atomically (used for synthetic data in tests).
//! [`ground_truth_track`] gives a sampled query point its ground-truth track;
//! [`sample_query_targets`] samples a view's query points and fills all their tracks.

mod error;
mod gt;
mod meta;
pub mod names;
mod queries;
mod reader;
mod storage;
mod validate;
mod writer;

pub use error::{EpisodeError, EpisodeErrorKind, GtError, MetaProblem, QueryError, WriteError};
pub use gt::{ground_truth_track, GtSource};
pub use meta::{ActionSpace, ClassMeta, EpisodeMeta, ViewMeta, FORMAT_NAME, FORMAT_VERSION};
pub use queries::{sample_query_targets, QueryTargets};
pub use reader::{Episode, ViewData};
pub use samtm_sampler::{Sampler, SamplingConfig, Scratch, ViewRole};
pub use writer::{EpisodeWriter, Frame};
