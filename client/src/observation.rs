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
    /// The model to serve the episode, for a service with a model repository (`serve
    /// --models`); None = the service's default.
    pub model: Option<ModelName>,
}

/// A model name for [`EpisodeOptions::model`]: up to 31 bytes of UTF-8 without NUL.
#[derive(Clone, Copy, PartialEq, Eq)]
pub struct ModelName([u8; samtm_shm_schemas::MODEL_NAME_LEN]);

impl ModelName {
    /// The name, or None if it does not fit the protocol's field.
    pub fn new(name: &str) -> Option<Self> {
        let mut header = samtm_shm_schemas::RequestHeader::default();
        header.set_model_name(name).then_some(Self(header.model))
    }

    /// The bytes of the request field.
    pub fn bytes(&self) -> [u8; samtm_shm_schemas::MODEL_NAME_LEN] {
        self.0
    }
}

impl std::fmt::Debug for ModelName {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let len = self.0.iter().position(|&b| b == 0).unwrap_or(self.0.len());
        write!(f, "{:?}", String::from_utf8_lossy(&self.0[..len]))
    }
}
