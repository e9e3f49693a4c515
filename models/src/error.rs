//! The one error type of this crate.

use std::path::PathBuf;

/// Everything that can go wrong when building, loading, saving or running the networks.
#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    /// A file or directory could not be read or written.
    #[error("{path}: {source}")]
    Io {
        /// The path involved.
        path: PathBuf,
        /// The underlying error.
        #[source]
        source: std::io::Error,
    },
    /// `config.json` is not valid JSON or does not match the schema.
    #[error("{path}: invalid checkpoint config: {source}")]
    ConfigJson {
        /// The config file.
        path: PathBuf,
        /// The underlying error.
        #[source]
        source: serde_json::Error,
    },
    /// `config.json` declares a format or version this build cannot read.
    #[error("unsupported checkpoint format {format:?} version {version} (expected {expected_format:?} version {expected_version})")]
    UnsupportedFormat {
        /// The format string found.
        format: String,
        /// The version found.
        version: u32,
        /// The format this build reads.
        expected_format: &'static str,
        /// The version this build reads.
        expected_version: u32,
    },
    /// A LeRobot policy directory holds a file or key that cannot be served.
    #[error("{path}: `{key}`: {reason}")]
    LeRobot {
        /// The file.
        path: PathBuf,
        /// The key in it.
        key: String,
        /// What is wrong.
        reason: String,
    },
    /// The dimensions in a config are inconsistent or out of range.
    #[error("invalid model config: {reason}")]
    InvalidConfig {
        /// What is wrong.
        reason: String,
    },
    /// A weight file is not a valid safetensors file.
    #[error("{path}: not a readable safetensors file: {reason}")]
    WeightFile {
        /// The weight file.
        path: PathBuf,
        /// The reason given by the reader.
        reason: String,
    },
    /// A weight the network needs is absent from the file.
    #[error("{path}: missing tensor `{key}` (expected shape {expected:?})")]
    MissingTensor {
        /// The weight file.
        path: PathBuf,
        /// The state_dict key.
        key: String,
        /// The shape the network expects.
        expected: Vec<usize>,
    },
    /// A weight has a different shape in the file than the config implies.
    #[error(
        "{path}: tensor `{key}` has shape {found:?} in the file but the config needs {expected:?}"
    )]
    ShapeMismatch {
        /// The weight file.
        path: PathBuf,
        /// The state_dict key.
        key: String,
        /// The shape the network expects.
        expected: Vec<usize>,
        /// The shape stored in the file.
        found: Vec<usize>,
    },
    /// A weight is stored in a dtype the loader does not convert (only f32, f16, bf16 are).
    #[error("{path}: tensor `{key}` has unsupported dtype {dtype}")]
    UnsupportedDtype {
        /// The weight file.
        path: PathBuf,
        /// The state_dict key.
        key: String,
        /// The dtype found.
        dtype: String,
    },
    /// The file holds tensors the network does not use (a sign of a config/weights mismatch).
    #[error("{path}: {count} unexpected tensor(s), first: `{first}`")]
    UnexpectedTensors {
        /// The weight file.
        path: PathBuf,
        /// How many unused keys there are.
        count: usize,
        /// The first unused key (sorted).
        first: String,
    },
    /// An input tensor has the wrong rank, shape or count.
    #[error("bad input `{name}`: expected {expected}, got {found:?}")]
    BadInput {
        /// Which input.
        name: &'static str,
        /// What was expected, in words.
        expected: String,
        /// The shape received.
        found: Vec<usize>,
    },
    /// A tensor operation failed.
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
}

/// Shorthand used across the crate.
pub type Result<T> = std::result::Result<T, ModelError>;

/// Checks that `t` has exactly the `expected` dims; names the input in the error.
pub(crate) fn expect_dims(
    name: &'static str,
    t: &candle_core::Tensor,
    expected: &[usize],
) -> Result<()> {
    if t.dims() != expected {
        return Err(ModelError::BadInput {
            name,
            expected: format!("shape {expected:?}"),
            found: t.dims().to_vec(),
        });
    }
    Ok(())
}
