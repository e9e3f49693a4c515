//! samtm-dataset: the episode file format shared by the ManiSkill collector (Python writer)
//! and samtm-train (Rust reader).
//!
//! One safetensors file per episode (tensor names in [`names`], exact layout in
//! `docs/dataset.md`). [`Episode::open`] memory-maps a file and validates all of it (an error
//! names the file and the field), then hands out zero-copy per-step slices.
//! [`EpisodeWriter`] writes the same format atomically (used for synthetic data in tests).
//! [`ground_truth_track`] gives a sampled query point its ground-truth track.

mod error;
mod gt;
mod meta;
pub mod names;
mod reader;
mod storage;
mod validate;
mod writer;

pub use error::{EpisodeError, EpisodeErrorKind, GtError, WriteError};
pub use gt::{ground_truth_track, GtSource};
pub use meta::{ActionSpace, ClassMeta, EpisodeMeta, ViewMeta, FORMAT_NAME, FORMAT_VERSION};
pub use reader::{Episode, ViewData};
pub use samtm_sampler::ViewRole;
pub use writer::{EpisodeWriter, Frame};
