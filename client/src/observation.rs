//! What a client sends per step, borrowing the caller's buffers.

use samtm_shm_schemas::payload::{TaskSpec, ViewSpec};
use samtm_shm_schemas::ViewRole;

/// One camera view.
#[derive(Debug, Clone, Copy)]
pub struct View<'a> {
    /// Role.
    pub role: ViewRole,
    /// Width.
    pub width: u32,
    /// Height.
    pub height: u32,
    /// RGB8, row-major, `width * height * 3` bytes.
    pub rgb: &'a [u8],
    /// Optional class labels, `width * height` bytes (0 = background).
    pub segmentation: Option<&'a [u8]>,
}

impl View<'_> {
    /// The view's shape for layout planning.
    pub fn spec(&self) -> ViewSpec {
        ViewSpec {
            role: self.role,
            width: self.width,
            height: self.height,
            has_segmentation: self.segmentation.is_some(),
        }
    }
}

/// Task conditioning.
#[derive(Debug, Clone, Copy, Default)]
pub enum Task<'a> {
    /// None.
    #[default]
    None,
    /// An embedding.
    Embedding(&'a [f32]),
    /// Instruction text.
    Text(&'a str),
}

impl Task<'_> {
    /// Its shape for layout planning.
    pub fn spec(&self) -> TaskSpec {
        match self {
            Task::None => TaskSpec::None,
            Task::Embedding(e) => TaskSpec::Embedding(e.len()),
            Task::Text(t) => TaskSpec::Text(t.len()),
        }
    }
}

/// One control step's observation.
#[derive(Debug, Clone, Copy)]
pub struct Observation<'a> {
    /// 1 to 4 views.
    pub views: &'a [View<'a>],
    /// Proprioception.
    pub proprio: &'a [f32],
    /// Task.
    pub task: Task<'a>,
    /// Ask for the predicted tracks and query points (on steps where the model runs).
    pub want_tracks: bool,
}

/// Per-episode settings, applied at the episode's first step.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct EpisodeOptions {
    /// Episode id (echoed back).
    pub episode_id: u64,
    /// Query-point sampling seed.
    pub seed: u64,
    /// Chunk length k override (<= the checkpoint's).
    pub chunk: Option<u32>,
    /// Query period s override.
    pub period: Option<u32>,
    /// Ensembling decay m override.
    pub decay: Option<f32>,
}
