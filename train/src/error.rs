//! Errors of the training library.

use std::path::PathBuf;

/// Everything that can go wrong while training.
#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    #[error("tensor operation failed: {0}")]
    Candle(#[from] candle_core::Error),
    #[error("model: {0}")]
    Model(#[from] samtm_models::ModelError),
    #[error(transparent)]
    Episode(#[from] samtm_dataset::EpisodeError),
    #[error("ground truth: {0}")]
    GroundTruth(#[from] samtm_dataset::GtError),
    #[error("query points: {0}")]
    Sample(#[from] samtm_sampler::SampleError),
    #[error("sampling config: {0}")]
    SamplingConfig(#[from] samtm_sampler::ConfigError),
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}: invalid JSON: {source}")]
    Json {
        path: PathBuf,
        #[source]
        source: serde_json::Error,
    },
    #[error("invalid training configuration: {0}")]
    Config(String),
    #[error("optimiser state {path}: {detail}")]
    OptimizerState { path: PathBuf, detail: String },
    #[error("the gradient norm is not finite at step {step} (diverged; lower the learning rate)")]
    NonFiniteGradient { step: u64 },
    #[error("plot: {0}")]
    Plot(String),
}
