//! Typed errors of the dataset crate.

use std::path::PathBuf;

use thiserror::Error;

/// Opening or validating an episode failed; names the file and, via `kind`, the field.
#[derive(Debug, Error)]
#[error("episode {}: {kind}", path.display())]
pub struct EpisodeError {
    /// The episode file.
    pub path: PathBuf,
    /// What is wrong.
    #[source]
    pub kind: EpisodeErrorKind,
}

/// What is wrong with an episode file.
#[derive(Debug, Error)]
pub enum EpisodeErrorKind {
    #[error("cannot read the file: {0}")]
    Io(#[from] std::io::Error),
    #[error("not a valid safetensors file: {0}")]
    Safetensors(#[from] safetensors::SafeTensorError),
    #[error("__metadata__ lacks the key {key:?}")]
    MissingMetadata { key: &'static str },
    #[error("__metadata__[\"format\"] is {got:?}, expected \"samtm-episode\"")]
    Format { got: String },
    #[error("__metadata__[\"version\"] is {got:?}, this reader supports {supported}")]
    Version { got: String, supported: u32 },
    #[error("__metadata__[\"meta\"] is not valid episode JSON: {0}")]
    MetaJson(#[from] serde_json::Error),
    #[error("meta: {field}: {problem}")]
    Meta {
        field: &'static str,
        problem: MetaProblem,
    },
    #[error("missing tensor {name:?}")]
    MissingTensor { name: String },
    #[error("unexpected tensor {name:?} (not part of the format or of a listed view)")]
    UnexpectedTensor { name: String },
    #[error("tensor {name:?} has dtype {got}, expected {expected}")]
    Dtype {
        name: String,
        expected: &'static str,
        got: String,
    },
    #[error("tensor {name:?} has shape {got:?}, expected {expected}")]
    Shape {
        name: String,
        expected: String,
        got: Vec<usize>,
    },
    #[error("tensor {name:?} element {index} is label {label}, which is not in the class table")]
    LabelOutsideTable {
        name: String,
        index: usize,
        label: u8,
    },
    #[error("tensor {name:?} element {index} is {value}, expected 0 or 1")]
    NotBinary {
        name: String,
        index: usize,
        value: u8,
    },
    #[error("tensor {name:?} element {index} is not finite")]
    NonFinite { name: String, index: usize },
}

/// A problem inside the JSON metadata.
#[derive(Debug, Error, PartialEq, Eq)]
pub enum MetaProblem {
    #[error("must not be empty")]
    Empty,
    #[error("{value:?} is not a valid name ([A-Za-z0-9_-]+)")]
    BadName { value: String },
    #[error("{value:?} appears twice")]
    Duplicate { value: String },
    #[error("label 0 is reserved for background")]
    BackgroundLabel,
    #[error("{got} does not match the tensors' {expected}")]
    Mismatch { got: usize, expected: usize },
    #[error("is set but the file has no \"actions\" tensor")]
    SpaceWithoutActions,
    #[error("is missing but the file has an \"actions\" tensor")]
    ActionsWithoutSpace,
    #[error("must be positive and finite")]
    NotPositive,
}

/// Writing an episode failed.
#[derive(Debug, Error)]
pub enum WriteError {
    #[error("episode writer: frame count {got} != {expected} views")]
    FrameCount { got: usize, expected: usize },
    #[error("episode writer: view {view:?}: {field} has {got} values, expected {expected}")]
    FrameSize {
        view: String,
        field: &'static str,
        got: usize,
        expected: usize,
    },
    #[error("episode writer: {field} has {got} values, expected {expected}")]
    StepSize {
        field: &'static str,
        got: usize,
        expected: usize,
    },
    #[error("episode writer: track classes given for {got} views, expected {expected}")]
    TrackClassViews { got: usize, expected: usize },
    #[error("episode writer: {0}")]
    Serialize(#[from] safetensors::SafeTensorError),
    #[error("episode writer: metadata JSON: {0}")]
    Json(#[from] serde_json::Error),
    #[error("episode writer: {path}: {source}", path = path.display())]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("episode writer: the written file does not validate: {0}")]
    Invalid(#[from] Box<EpisodeError>),
}

/// A ground-truth lookup failed.
#[derive(Debug, Error, PartialEq)]
pub enum GtError {
    #[error("ground truth: step {t} outside the episode's {steps} steps")]
    Step { t: usize, steps: usize },
    #[error("ground truth: output holds {got} floats / {got_vis} flags, horizon {horizon} needs {} / {horizon}", 2 * horizon)]
    Output {
        got: usize,
        got_vis: usize,
        horizon: usize,
    },
    #[error("ground truth: query ({x}, {y}) is not finite")]
    Query { x: f32, y: f32 },
}

/// Sampling query points with ground truth failed.
#[derive(Debug, Error, PartialEq)]
pub enum QueryError {
    #[error("query targets: step {t} outside the episode's {steps} steps")]
    Step { t: usize, steps: usize },
    #[error("query targets: {0}")]
    Sample(#[from] samtm_sampler::SampleError),
    #[error("query targets: {0}")]
    Gt(#[from] GtError),
}
