//! The checkpoint directory: `config.json` + `planner.safetensors` + `policy.safetensors`.
//! See ARCHITECTURE.md "Checkpoint directory".

use std::path::{Path, PathBuf};

use candle_core::{Device, Tensor};
use candle_nn::VarMap;
use samtm_sampler::{SamplingConfig, ViewRole};
use serde::{Deserialize, Serialize};

use crate::config::{validate_pair, PlannerConfig, PolicyConfig};
use crate::error::{ModelError, Result};
use crate::io_space::{ActionSpace, QuaternionSpec};
use crate::nn::Buffers;
use crate::planner::TrackPlanner;
use crate::policy::TrackPolicy;
use crate::presets::{Preset, Variant};
use crate::weights::{
    is_ignorable_atm_key, save_safetensors, tmp_path, SeededWeights, TensorMap, WeightFile,
};

/// `config.json`'s `format` value.
pub const CHECKPOINT_FORMAT: &str = "samtm-checkpoint";
/// `config.json`'s `version` this build writes and reads.
pub const CHECKPOINT_VERSION: u32 = 1;
/// File names inside a checkpoint directory.
pub const CONFIG_FILE: &str = "config.json";
/// Planner weights (official Track Transformer keys, no prefix).
pub const PLANNER_FILE: &str = "planner.safetensors";
/// Policy weights (official BCViLTPolicy keys, without `track.*`).
pub const POLICY_FILE: &str = "policy.safetensors";

/// One camera view.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ViewSpec {
    /// Name (as the client sends it), e.g. `"base_camera"`.
    pub name: String,
    /// External or wrist camera.
    pub role: ViewRole,
}

/// Temporal ensembling defaults: query every `period` steps, weights w_i = exp(-decay * i).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Ensembling {
    /// s: steps between policy queries.
    pub period: usize,
    /// m: decay of the weights.
    pub decay: f64,
}

/// Per-dimension mean and standard deviation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Stats {
    /// Mean per dimension.
    pub mean: Vec<f32>,
    /// Standard deviation per dimension (> 0).
    pub std: Vec<f32>,
}

impl Stats {
    /// Mean 0, std 1.
    pub fn identity(dim: usize) -> Self {
        Self {
            mean: vec![0.0; dim],
            std: vec![1.0; dim],
        }
    }
    /// (x - mean) / std, in place.
    pub fn normalize(&self, x: &mut [f32]) {
        for ((v, m), s) in x.iter_mut().zip(&self.mean).zip(&self.std) {
            *v = (*v - m) / s;
        }
    }
    /// x * std + mean, in place.
    pub fn denormalize(&self, x: &mut [f32]) {
        for ((v, m), s) in x.iter_mut().zip(&self.mean).zip(&self.std) {
            *v = *v * s + m;
        }
    }
    fn check(&self, what: &str, dim: usize) -> Result<()> {
        if self.mean.len() != dim || self.std.len() != dim {
            return Err(ModelError::InvalidConfig {
                reason: format!(
                    "normalization.{what}: {} means / {} stds for dimension {dim}",
                    self.mean.len(),
                    self.std.len()
                ),
            });
        }
        if self.std.iter().any(|s| !(s.is_finite() && *s > 0.0))
            || self.mean.iter().any(|m| !m.is_finite())
        {
            return Err(ModelError::InvalidConfig {
                reason: format!("normalization.{what}: std must be finite and > 0, mean finite"),
            });
        }
        Ok(())
    }
}

/// Normalisation applied outside the networks: the policy sees normalised proprio and outputs
/// normalised actions. ATM uses none (identity).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Normalization {
    /// One entry per proprio group (policy.proprio_dims order).
    pub proprio: Vec<Stats>,
    /// Actions (action_dim).
    pub actions: Stats,
}

/// `config.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CheckpointConfig {
    /// Always [`CHECKPOINT_FORMAT`].
    pub format: String,
    /// Always [`CHECKPOINT_VERSION`].
    pub version: u32,
    /// The preset whose dimensions these are, or `None` ("custom", the key is left out) when
    /// the planner or policy sizes differ from every preset's. Informative only: the
    /// dimensions below are binding. [`CheckpointConfig::write`] keeps it honest.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub preset: Option<Preset>,
    /// samtm | atm | bc.
    pub variant: Variant,
    /// Square frame side in pixels the networks expect.
    pub image_size: usize,
    /// The views in the order the policy expects them.
    pub views: Vec<ViewSpec>,
    /// Action chunk size k (equals policy.chunk).
    pub chunk: usize,
    /// Ensembling defaults.
    pub ensembling: Ensembling,
    /// How query points are chosen.
    pub sampling: SamplingConfig,
    /// Proprio and action statistics.
    pub normalization: Normalization,
    /// Planner dimensions.
    pub planner: PlannerConfig,
    /// Policy dimensions.
    pub policy: PolicyConfig,
    /// The proprio's orientation quaternion, whose sign is canonicalised before normalising
    /// (absent: no quaternion, nothing done).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub proprio_quaternion: Option<QuaternionSpec>,
    /// Proprio groups (indices into `policy.proprio_dims`) the policy is not shown: set to
    /// their training mean (0 after normalising) in training and serving alike, so clients
    /// still send every value. For state a demo's action copies (the finger widths follow
    /// the gripper command one step later), which the policy would otherwise key on.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub hidden_proprio_groups: Vec<usize>,
    /// The environment's action space: served actions are clamped into it after
    /// de-normalising (absent: no clamp).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub action_space: Option<ActionSpace>,
}

impl CheckpointConfig {
    /// The config of a preset and variant, with identity normalisation, an external and a
    /// wrist view, and the matching sampling (grid for atm/bc, PullCubeTool masks for samtm).
    pub fn for_preset(preset: Preset, variant: Variant) -> Self {
        let planner = preset.planner();
        let policy = preset.policy(variant);
        let sampling = match variant {
            Variant::Samtm => SamplingConfig::pull_cube_tool(),
            Variant::Atm | Variant::Bc => SamplingConfig::atm_grid(),
        };
        let normalization = Normalization {
            proprio: policy
                .proprio_dims
                .iter()
                .map(|&d| Stats::identity(d))
                .collect(),
            actions: Stats::identity(policy.action_dim),
        };
        let ensembling = if policy.chunk == 1 {
            Ensembling {
                period: 1,
                decay: 0.0,
            }
        } else {
            Ensembling {
                period: 1,
                decay: 0.01,
            }
        };
        Self {
            format: CHECKPOINT_FORMAT.into(),
            version: CHECKPOINT_VERSION,
            preset: Some(preset),
            variant,
            image_size: policy.image_size,
            views: vec![
                ViewSpec {
                    name: "base_camera".into(),
                    role: ViewRole::External,
                },
                ViewSpec {
                    name: "hand_camera".into(),
                    role: ViewRole::Wrist,
                },
            ],
            chunk: policy.chunk,
            ensembling,
            sampling,
            normalization,
            planner,
            policy,
            proprio_quaternion: None,
            hidden_proprio_groups: Vec::new(),
            action_space: None,
        }
    }

    /// Raw proprio (all groups, concatenated) -> what the policy sees, in place: the
    /// quaternion's sign canonicalised, then every group normalised, hidden groups zeroed.
    /// Training and serving both call this.
    pub fn prepare_proprio(&self, row: &mut [f32]) {
        self.canonicalize_proprio(row);
        let mut start = 0;
        for (i, (&g, stats)) in self
            .policy
            .proprio_dims
            .iter()
            .zip(&self.normalization.proprio)
            .enumerate()
        {
            if let Some(part) = row.get_mut(start..start + g) {
                if self.hidden_proprio_groups.contains(&i) {
                    part.fill(0.0);
                } else {
                    stats.normalize(part);
                }
            }
            start += g;
        }
    }

    /// The first half of [`CheckpointConfig::prepare_proprio`]: the quaternion's sign only
    /// (what the normalisation statistics are computed on).
    pub fn canonicalize_proprio(&self, row: &mut [f32]) {
        if let Some(q) = &self.proprio_quaternion {
            q.canonicalize(row);
        }
    }

    /// One policy output row (normalised units) -> the action to execute, in place:
    /// de-normalised, then clamped to the action space when the checkpoint has one.
    pub fn finish_action(&self, row: &mut [f32]) {
        self.normalization.actions.denormalize(row);
        if let Some(space) = &self.action_space {
            space.clamp(row);
        }
    }

    /// Checks the whole config for consistency.
    pub fn validate(&self) -> Result<()> {
        if self.format != CHECKPOINT_FORMAT || self.version != CHECKPOINT_VERSION {
            return Err(ModelError::UnsupportedFormat {
                format: self.format.clone(),
                version: self.version,
                expected_format: CHECKPOINT_FORMAT,
                expected_version: CHECKPOINT_VERSION,
            });
        }
        validate_pair(&self.planner, &self.policy)?;
        let bad = |reason: String| Err(ModelError::InvalidConfig { reason });
        if self.image_size != self.policy.image_size {
            return bad(format!(
                "image_size {} != policy.image_size {}",
                self.image_size, self.policy.image_size
            ));
        }
        if self.views.len() != self.policy.num_views {
            return bad(format!(
                "{} views listed for policy.num_views {}",
                self.views.len(),
                self.policy.num_views
            ));
        }
        if self.chunk != self.policy.chunk {
            return bad(format!(
                "chunk {} != policy.chunk {}",
                self.chunk, self.policy.chunk
            ));
        }
        if self.ensembling.period == 0 || self.ensembling.period > self.chunk {
            return bad(format!(
                "ensembling.period {} must be in 1..=chunk {}",
                self.ensembling.period, self.chunk
            ));
        }
        // The service's range (service/src/ensembler.rs MAX_DECAY; docs/protocol.md).
        if self.ensembling.decay.is_nan() || self.ensembling.decay.abs() > 10.0 {
            return bad(format!(
                "ensembling.decay {} must be in [-10, 10]",
                self.ensembling.decay
            ));
        }
        if let Err(e) = self.sampling.validate() {
            return bad(format!("sampling: {e}"));
        }
        for v in 0..self.policy.num_views {
            if self.policy.points_of_view(v) != self.sampling.points_per_view as usize {
                return bad(format!(
                    "view {v} has {} policy points but sampling.points_per_view is {}",
                    self.policy.points_of_view(v),
                    self.sampling.points_per_view
                ));
            }
        }
        if self.normalization.proprio.len() != self.policy.proprio_dims.len() {
            return bad(format!(
                "normalization.proprio has {} groups, policy.proprio_dims {}",
                self.normalization.proprio.len(),
                self.policy.proprio_dims.len()
            ));
        }
        for (g, (s, &d)) in self
            .normalization
            .proprio
            .iter()
            .zip(&self.policy.proprio_dims)
            .enumerate()
        {
            s.check(&format!("proprio[{g}]"), d)?;
        }
        self.normalization
            .actions
            .check("actions", self.policy.action_dim)?;
        if let Some(q) = &self.proprio_quaternion {
            q.check(self.policy.proprio_dims.iter().sum())?;
        }
        if let Some(&g) = self
            .hidden_proprio_groups
            .iter()
            .find(|&&g| g >= self.policy.proprio_dims.len())
        {
            return Err(ModelError::InvalidConfig {
                reason: format!(
                    "hidden_proprio_groups holds {g}, the policy has {} proprio groups",
                    self.policy.proprio_dims.len()
                ),
            });
        }
        if let Some(space) = &self.action_space {
            space.check(self.policy.action_dim)?;
        }
        Ok(())
    }

    /// Reads and validates `<dir>/config.json`.
    pub fn read(dir: &Path) -> Result<Self> {
        let path = dir.join(CONFIG_FILE);
        let text = std::fs::read_to_string(&path).map_err(|source| ModelError::Io {
            path: path.clone(),
            source,
        })?;
        let cfg: Self = serde_json::from_str(&text)
            .map_err(|source| ModelError::ConfigJson { path, source })?;
        cfg.validate()?;
        Ok(cfg)
    }

    /// The preset name to show: the preset's, or "custom".
    pub fn preset_name(&self) -> &'static str {
        self.preset.map_or("custom", Preset::name)
    }

    /// Whether the network sizes are exactly `preset`'s (what varies with the variant, the
    /// data or the task, such as the action and proprio sizes and the track inputs, is not
    /// compared).
    pub fn sizes_match(&self, preset: Preset) -> bool {
        let (p, q) = (preset.planner(), preset.policy(self.variant));
        let (a, b) = (&self.planner, &self.policy);
        let planner = (
            a.image_size,
            a.patch_size,
            a.num_points,
            a.horizon,
            a.track_patch,
        ) == (
            p.image_size,
            p.patch_size,
            p.num_points,
            p.horizon,
            p.track_patch,
        ) && (a.width, a.depth, a.heads, a.head_dim, a.mlp_dim)
            == (p.width, p.depth, p.heads, p.head_dim, p.mlp_dim);
        let spatial = (
            b.spatial_width,
            b.spatial_depth,
            b.spatial_heads,
            b.spatial_head_dim,
        ) == (
            q.spatial_width,
            q.spatial_depth,
            q.spatial_heads,
            q.spatial_head_dim,
        ) && b.spatial_mlp_dim == q.spatial_mlp_dim;
        let temporal = (b.temporal_width, b.temporal_depth, b.temporal_heads)
            == (q.temporal_width, q.temporal_depth, q.temporal_heads)
            && (
                b.temporal_head_dim,
                b.temporal_mlp_dim,
                b.window,
                b.head_hidden,
                b.chunk,
            ) == (
                q.temporal_head_dim,
                q.temporal_mlp_dim,
                q.window,
                q.head_hidden,
                q.chunk,
            );
        planner && spatial && temporal && b.patch_mid_channels == q.patch_mid_channels
    }

    /// Writes `<dir>/config.json` atomically; a preset whose sizes the networks do not have is
    /// written as custom (the key left out).
    pub fn write(&self, dir: &Path) -> Result<()> {
        let path = dir.join(CONFIG_FILE);
        let mut honest = self.clone();
        if let Some(p) = honest.preset {
            if !honest.sizes_match(p) {
                honest.preset = None;
            }
        }
        let text =
            serde_json::to_string_pretty(&honest).map_err(|source| ModelError::ConfigJson {
                path: path.clone(),
                source,
            })?;
        write_atomic(&path, text.as_bytes())
    }
}

/// A loaded checkpoint: config and both networks, ready for inference.
#[derive(Debug, Clone)]
pub struct Checkpoint {
    /// The parsed `config.json`.
    pub config: CheckpointConfig,
    /// The planner.
    pub planner: TrackPlanner,
    /// The policy.
    pub policy: TrackPolicy,
    planner_tensors: TensorMap,
    policy_tensors: TensorMap,
}

impl Checkpoint {
    /// Loads a checkpoint directory (mmaped safetensors). Every tensor is checked against the
    /// config before use: a missing or mismatched key is named with both shapes, and keys the
    /// networks do not use are rejected (except the ATM extras such as unused text encoders
    /// and `num_batches_tracked`).
    pub fn load(dir: &Path, device: &Device) -> Result<Self> {
        let _span = tracing::info_span!("checkpoint_load", dir = %dir.display()).entered();
        let config = CheckpointConfig::read(dir)?;
        let pf = WeightFile::open(&dir.join(PLANNER_FILE), device)?;
        let planner = pf.build(|vb| TrackPlanner::new(&config.planner, vb))?;
        let planner_tensors = pf.finish(is_ignorable_atm_key)?;
        let qf = WeightFile::open(&dir.join(POLICY_FILE), device)?;
        let policy = qf.build(|vb| TrackPolicy::new(&config.policy, vb))?;
        let policy_tensors = qf.finish(|k| is_ignorable_atm_key(k) || k.starts_with("track."))?;
        tracing::info!(preset = config.preset_name(), variant = ?config.variant, "checkpoint loaded");
        let planner_tensors = with_buffers(planner_tensors, planner.buffers().clone());
        Ok(Self {
            config,
            planner,
            policy,
            planner_tensors,
            policy_tensors,
        })
    }

    /// A freshly initialised checkpoint for `preset` / `variant`, deterministic in `seed`
    /// (for demos and tests; save it with [`Checkpoint::save`]).
    pub fn init_random(preset: Preset, variant: Variant, seed: u64) -> Result<Self> {
        Self::init_with_config(
            CheckpointConfig::for_preset(preset, variant),
            seed,
            &Device::Cpu,
        )
    }

    /// A freshly initialised checkpoint for any valid config.
    pub fn init_with_config(config: CheckpointConfig, seed: u64, device: &Device) -> Result<Self> {
        config.validate()?;
        let pw = SeededWeights::new(seed, device);
        let planner = TrackPlanner::new(&config.planner, pw.vb())?;
        let qw = SeededWeights::new(seed.wrapping_add(1), device);
        let policy = TrackPolicy::new(&config.policy, qw.vb())?;
        let planner_tensors = with_buffers(pw.tensors(), planner.buffers().clone());
        Ok(Self {
            config,
            planner,
            policy,
            planner_tensors,
            policy_tensors: qw.tensors(),
        })
    }

    /// Writes the checkpoint to `dir` (created if needed). Each file is written to a temporary
    /// name and renamed, config last, so a reader never sees a half-written file.
    pub fn save(&self, dir: &Path) -> Result<()> {
        save_parts(
            dir,
            &self.config,
            &self.planner_tensors,
            &self.policy_tensors,
        )
    }

    /// The planner's tensors by key (what `save` writes to `planner.safetensors`).
    pub fn planner_tensors(&self) -> &TensorMap {
        &self.planner_tensors
    }

    /// The policy's tensors by key.
    pub fn policy_tensors(&self) -> &TensorMap {
        &self.policy_tensors
    }
}

fn with_buffers(mut map: TensorMap, buffers: Buffers) -> TensorMap {
    for (k, t) in buffers.computed() {
        map.entry(k.clone()).or_insert_with(|| t.clone());
    }
    map
}

/// Writes a checkpoint directory from raw tensor maps (training export): `planner` and `policy`
/// keyed like the official state_dicts (no `track.` prefix on the planner).
pub fn save_parts(
    dir: &Path,
    config: &CheckpointConfig,
    planner: &TensorMap,
    policy: &TensorMap,
) -> Result<()> {
    config.validate()?;
    std::fs::create_dir_all(dir).map_err(|source| ModelError::Io {
        path: dir.to_path_buf(),
        source,
    })?;
    save_safetensors(planner, &dir.join(PLANNER_FILE))?;
    save_safetensors(policy, &dir.join(POLICY_FILE))?;
    config.write(dir)
}

/// The tensors of a training `VarMap` plus a model's computed buffers, ready for
/// [`save_parts`].
pub fn varmap_tensors(varmap: &VarMap, buffers: Option<&Buffers>) -> TensorMap {
    let mut map: TensorMap = varmap
        .data()
        .lock()
        .map(|d| {
            d.iter()
                .map(|(k, v)| (k.clone(), v.as_tensor().clone()))
                .collect()
        })
        .unwrap_or_default();
    if let Some(b) = buffers {
        map = with_buffers(map, b.clone());
    }
    map
}

/// Fills `varmap` with the tensors of a weight file (as trainable variables), so that a model
/// built from `VarBuilder::from_varmap` starts from the checkpoint. Fixed buffers
/// (`img_embed`, `*.norm.beta`) are left out: the model recomputes them.
pub fn fill_varmap(varmap: &VarMap, path: &Path, device: &Device) -> Result<()> {
    let tensors = candle_core::safetensors::load(path, device)?;
    let mut data = varmap
        .data()
        .lock()
        .map_err(|_| ModelError::InvalidConfig {
            reason: "VarMap lock poisoned".into(),
        })?;
    for (k, t) in tensors {
        if k == "img_embed" || k.ends_with(".norm.beta") || is_ignorable_atm_key(&k) {
            continue;
        }
        let t: Tensor = t.to_dtype(candle_core::DType::F32)?;
        data.insert(k, candle_core::Var::from_tensor(&t)?);
    }
    Ok(())
}

/// Writes `bytes` to `path` through a temporary file and a rename.
pub(crate) fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let tmp: PathBuf = tmp_path(path);
    let io = |source| ModelError::Io {
        path: path.to_path_buf(),
        source,
    };
    std::fs::write(&tmp, bytes).map_err(io)?;
    std::fs::rename(&tmp, path).map_err(io)
}
