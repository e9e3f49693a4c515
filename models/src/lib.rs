//! samtm-models: the Track-Planner and the Track-guided Policy in candle, their presets and the
//! checkpoint directory.
//!
//! # Public API (stable; the service and the trainer build on it)
//! - Configs: [`PlannerConfig`], [`PolicyConfig`] (field names = the golden fixtures'
//!   `spec.json`), [`CheckpointConfig`] (`config.json`, versioned), [`Preset`] (`atm`,
//!   `samtm-small`), [`Variant`] (`samtm`, `atm`, `bc`), [`ViewSpec`], [`Ensembling`],
//!   [`Normalization`] / [`Stats`]. The sampling config is `samtm_sampler::SamplingConfig`.
//! - Networks: [`TrackPlanner::forward`]`(image (B,3,H,W) 0..255, points (B,N,2), task (B,E),
//!   train, reconstruct)` -> [`PlannerOutput`] `{tracks (B,T,N,2), recon, patch_mask}`.
//!   [`TrackPolicy::step`]`(&PolicyStepInput, &mut [PolicyHistory])` -> chunks (B,k,A) in
//!   normalised units, unclamped ([`CheckpointConfig::finish_action`] de-normalises and clamps
//!   to the action space); [`TrackPolicy::forward_window`]`(&PolicyWindowInput, train)` -> (B,W,k,A).
//!   The policy takes the planner's tracks as input; run the planner first (batch the views:
//!   concatenate the views of all sessions along the batch dim when they share a point count).
//! - State: [`PolicyHistory`], one per session/episode, owned by the caller.
//! - Checkpoints: [`Checkpoint::load`]`(dir, &Device)`, [`Checkpoint::save`]`(dir)`,
//!   [`Checkpoint::init_random`]`(preset, variant, seed)`; training export through
//!   [`save_parts`] + [`varmap_tensors`], training import through [`fill_varmap`].
//! - Errors: [`ModelError`].
//!
//! # Batching several sessions (the step path)
//! [`TrackPolicy::step`] runs the spatial transformer (the expensive part) once over the whole
//! batch, then groups the sessions by history length (after appending this step, truncated to
//! the window) and runs the temporal transformer once per group, because sequences of
//! different lengths cannot share one block-causal attention without padding. After the first
//! `window` steps of every episode all sessions fall into one group.
//!
//! # Training
//! Build the networks from `VarBuilder::from_varmap`. Layer norm, softmax and GELU are
//! samtm's fused kernels with analytic backward passes ([`kernels`]; candle's own fused ones
//! have none), the same code in training and inference. `train = true` turns on dropout, stochastic depth,
//! the planner's mask-token replacement and batch statistics in the policy's BatchNorms.
//!
//! # Checkpoint directory
//! `config.json` ([`CheckpointConfig`]), `planner.safetensors` (official Track Transformer
//! keys, no prefix) and `policy.safetensors` (official BCViLTPolicy keys without `track.*`).
//! All files are written to a temporary name and renamed.

pub mod act;
mod checkpoint;
mod config;
mod error;
mod history;
mod io_space;
pub mod kernels;
mod nn;
mod patch_encoder;
mod planner;
mod policy;
mod presets;
pub mod shard;
mod weights;

pub use checkpoint::{
    fill_varmap, save_parts, varmap_tensors, Checkpoint, CheckpointConfig, Ensembling,
    Normalization, Stats, ViewSpec, CHECKPOINT_FORMAT, CHECKPOINT_VERSION, CONFIG_FILE,
    PLANNER_FILE, POLICY_FILE,
};
pub use config::{validate_pair, PlannerConfig, PolicyConfig};
pub use error::{ModelError, Result};
pub use history::PolicyHistory;
pub use io_space::{canonicalize_quaternion, ActionSpace, QuaternionSpec, PANDA_TCP_DOWN};
pub use nn::Buffers;
pub use planner::{PlannerOutput, TrackPlanner};
pub use policy::{PolicyStepInput, PolicyWindowInput, TrackPolicy};
pub use presets::{Preset, Variant};
pub use samtm_sampler::double_grid;
pub use weights::{
    is_ignorable_atm_key, save_safetensors, strip_prefix, SeededWeights, TensorMap, WeightFile,
};
