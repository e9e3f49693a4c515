//! Typed errors of the sampler.

use thiserror::Error;

/// An invalid [`crate::SamplingConfig`].
#[derive(Debug, Error, PartialEq, Eq)]
pub enum ConfigError {
    #[error("sampling config: points_per_view must be at least 1")]
    NoPoints,
    #[error("sampling config: min_mask_pixels must be at least 1")]
    ZeroMinPixels,
    #[error("sampling config: mode \"masks\" needs at least one class quota")]
    NoQuotas,
    #[error("sampling config: class {name:?} uses label 0, which is background")]
    BackgroundLabel { name: String },
    #[error("sampling config: label {label} appears in more than one quota")]
    DuplicateLabel { label: u8 },
    #[error("sampling config: quotas sum to {sum} but points_per_view is {points_per_view}")]
    QuotaSum { sum: u64, points_per_view: u32 },
}

/// A failed [`crate::Sampler::sample_view`] call or label map.
#[derive(Debug, Error, PartialEq, Eq)]
pub enum SampleError {
    #[error("label map: width and height must be at least 1 (got {width}x{height})")]
    EmptyLabelMap { width: usize, height: usize },
    #[error("label map: {len} labels for {width}x{height} pixels")]
    LabelMapSize {
        len: usize,
        width: usize,
        height: usize,
    },
    #[error("label map: {width}x{height} pixels exceed the sampler's limit of 2^32")]
    LabelMapTooLarge { width: usize, height: usize },
    #[error("output: {got} floats for points, expected {expected} (2 per point)")]
    PointsLen { got: usize, expected: usize },
    #[error("output: {got} labels, expected {expected} (1 per point)")]
    LabelsLen { got: usize, expected: usize },
}
