//! LeRobot's normalisation statistics: from the processor files that `save_pretrained` writes
//! now (`policy_preprocessor.json` names the normaliser's safetensors file, keys
//! `<feature>.<stat>`), or from the buffers older checkpoints keep inside `model.safetensors`
//! (`normalize_inputs.buffer_<feature with _>.<stat>`, `unnormalize_outputs.buffer_action.*`).
//! The formulas are LeRobot's, element by element in f32.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use candle_core::{Device, Tensor};

use super::config::{ActConfig, NormMode};
use crate::error::{ModelError, Result};

/// The preprocessor pipeline's description.
pub const PREPROCESSOR_FILE: &str = "policy_preprocessor.json";
/// The postprocessor pipeline's description.
pub const POSTPROCESSOR_FILE: &str = "policy_postprocessor.json";

/// LeRobot's epsilon (the normaliser's `eps`).
const EPS: f32 = 1e-8;

/// One feature's statistics and mode.
#[derive(Debug, Clone, PartialEq)]
pub struct FeatureNorm {
    mode: NormMode,
    /// mean / min / q01 / q10, per element (per channel for images).
    lo: Vec<f32>,
    /// std / max / q99 / q90.
    hi: Vec<f32>,
    /// Older checkpoints put eps in the min-max denominator.
    legacy: bool,
}

impl FeatureNorm {
    /// The identity.
    pub fn identity() -> Self {
        Self {
            mode: NormMode::Identity,
            lo: Vec::new(),
            hi: Vec::new(),
            legacy: false,
        }
    }

    /// Statistics per element (`lo`, `hi` as the mode names them).
    pub fn new(mode: NormMode, lo: Vec<f32>, hi: Vec<f32>) -> Self {
        Self {
            mode,
            lo,
            hi,
            legacy: false,
        }
    }

    /// Values per feature element (1 for identity).
    pub fn len(&self) -> usize {
        self.lo.len()
    }

    /// No statistics (identity).
    pub fn is_empty(&self) -> bool {
        self.lo.is_empty()
    }

    fn range(&self, i: usize) -> f32 {
        let d = self.hi[i] - self.lo[i];
        if d == 0.0 {
            EPS
        } else {
            d
        }
    }

    /// Normalises `x`, whose element `j` uses statistic `j % len` (channel-major images pass
    /// one channel at a time through [`FeatureNorm::normalize_at`]).
    pub fn normalize(&self, x: &mut [f32]) {
        for (j, v) in x.iter_mut().enumerate() {
            *v = self.normalize_at(j, *v);
        }
    }

    /// Normalises one value with statistic `i`.
    pub fn normalize_at(&self, i: usize, v: f32) -> f32 {
        if self.lo.is_empty() {
            return v;
        }
        let i = i % self.lo.len();
        match self.mode {
            NormMode::Identity => v,
            NormMode::MeanStd => (v - self.lo[i]) / (self.hi[i] + EPS),
            NormMode::MinMax if self.legacy => {
                (v - self.lo[i]) / (self.hi[i] - self.lo[i] + EPS) * 2.0 - 1.0
            }
            NormMode::MinMax | NormMode::Quantiles | NormMode::Quantile10 => {
                2.0 * (v - self.lo[i]) / self.range(i) - 1.0
            }
        }
    }

    /// The inverse (for actions).
    pub fn unnormalize(&self, x: &mut [f32]) {
        if self.lo.is_empty() {
            return;
        }
        let n = self.lo.len();
        for (j, v) in x.iter_mut().enumerate() {
            let i = j % n;
            *v = match self.mode {
                NormMode::Identity => *v,
                NormMode::MeanStd => *v * self.hi[i] + self.lo[i],
                NormMode::MinMax if self.legacy => {
                    (*v + 1.0) / 2.0 * (self.hi[i] - self.lo[i]) + self.lo[i]
                }
                NormMode::MinMax => (*v + 1.0) / 2.0 * self.range(i) + self.lo[i],
                NormMode::Quantiles | NormMode::Quantile10 => {
                    (*v + 1.0) * self.range(i) / 2.0 + self.lo[i]
                }
            };
        }
    }
}

/// Every feature's normalisation.
#[derive(Debug, Clone, PartialEq)]
pub struct ActNormalization {
    /// Per camera, in the config's order (3 channel statistics each).
    pub cameras: Vec<FeatureNorm>,
    /// `observation.state`.
    pub state: FeatureNorm,
    /// `observation.environment_state`.
    pub env_state: FeatureNorm,
    /// `action` (applied inversely to the outputs).
    pub action: FeatureNorm,
    /// Where the statistics came from, for messages.
    pub source: String,
}

fn stat_names(mode: NormMode) -> Option<(&'static str, &'static str)> {
    match mode {
        NormMode::Identity => None,
        NormMode::MeanStd => Some(("mean", "std")),
        NormMode::MinMax => Some(("min", "max")),
        NormMode::Quantiles => Some(("q01", "q99")),
        NormMode::Quantile10 => Some(("q10", "q90")),
    }
}

fn bad(path: &Path, key: &str, reason: impl std::fmt::Display) -> ModelError {
    ModelError::LeRobot {
        path: path.to_path_buf(),
        key: key.to_owned(),
        reason: reason.to_string(),
    }
}

/// Statistics in one safetensors file, under `prefix(feature) + "." + stat`.
struct StatFile {
    path: PathBuf,
    tensors: HashMap<String, Tensor>,
    legacy: bool,
}

impl StatFile {
    fn open(path: PathBuf, legacy: bool) -> Result<Self> {
        if let Err(source) = std::fs::metadata(&path) {
            return Err(ModelError::Io { path, source });
        }
        let tensors = candle_core::safetensors::load(&path, &Device::Cpu).map_err(|e| {
            ModelError::WeightFile {
                path: path.clone(),
                reason: e.to_string(),
            }
        })?;
        Ok(Self {
            path,
            tensors,
            legacy,
        })
    }

    fn key(&self, feature: &str, stat: &str) -> String {
        if !self.legacy {
            return format!("{feature}.{stat}");
        }
        if feature == "action" {
            format!("unnormalize_outputs.buffer_action.{stat}")
        } else {
            format!(
                "normalize_inputs.buffer_{}.{stat}",
                feature.replace('.', "_")
            )
        }
    }

    fn vector(&self, feature: &str, stat: &str, len: usize, mode: NormMode) -> Result<Vec<f32>> {
        let key = self.key(feature, stat);
        let t = self.tensors.get(&key).ok_or_else(|| {
            bad(
                &self.path,
                &key,
                format!("missing (the config normalises `{feature}` with {mode:?})"),
            )
        })?;
        let v: Vec<f32> = t
            .to_dtype(candle_core::DType::F32)
            .and_then(|t| t.flatten_all())
            .and_then(|t| t.to_vec1())
            .map_err(|e| bad(&self.path, &key, e))?;
        if v.len() != len {
            return Err(bad(
                &self.path,
                &key,
                format!("{} values, expected {len} (shape {:?})", v.len(), t.dims()),
            ));
        }
        if v.iter().any(|x| !x.is_finite()) {
            return Err(bad(&self.path, &key, "holds a value that is not finite"));
        }
        Ok(v)
    }

    fn feature(&self, feature: &str, mode: NormMode, len: usize) -> Result<FeatureNorm> {
        let Some((lo, hi)) = stat_names(mode) else {
            return Ok(FeatureNorm::identity());
        };
        Ok(FeatureNorm {
            mode,
            lo: self.vector(feature, lo, len, mode)?,
            hi: self.vector(feature, hi, len, mode)?,
            legacy: self.legacy,
        })
    }
}

/// The `state_file` of the first step of `pipeline` whose `registry_name` is `name`.
fn state_file(dir: &Path, pipeline: &str, name: &str) -> Result<PathBuf> {
    let path = dir.join(pipeline);
    let text = std::fs::read_to_string(&path).map_err(|source| ModelError::Io {
        path: path.clone(),
        source,
    })?;
    let json: serde_json::Value =
        serde_json::from_str(&text).map_err(|source| ModelError::ConfigJson {
            path: path.clone(),
            source,
        })?;
    let steps = json
        .get("steps")
        .and_then(|s| s.as_array())
        .ok_or_else(|| bad(&path, "steps", "missing or not a list"))?;
    let step = steps
        .iter()
        .find(|s| s.get("registry_name").and_then(|n| n.as_str()) == Some(name))
        .ok_or_else(|| bad(&path, "steps", format!("no `{name}` step")))?;
    let file = step
        .get("state_file")
        .and_then(|f| f.as_str())
        .ok_or_else(|| bad(&path, &format!("steps[{name}].state_file"), "missing"))?;
    if file.contains('/') || file.contains("..") {
        return Err(bad(
            &path,
            &format!("steps[{name}].state_file"),
            "must name a file in the directory",
        ));
    }
    Ok(dir.join(file))
}

impl ActNormalization {
    /// Reads the statistics of the policy in `dir`: the processor files when
    /// `policy_preprocessor.json` exists, else the buffers in `model.safetensors`.
    pub fn load(dir: &Path, config: &ActConfig, weights: &Path) -> Result<Self> {
        let (inputs, outputs) = if dir.join(PREPROCESSOR_FILE).exists() {
            let pre = state_file(dir, PREPROCESSOR_FILE, "normalizer_processor")?;
            let post = state_file(dir, POSTPROCESSOR_FILE, "unnormalizer_processor")?;
            (StatFile::open(pre, false)?, StatFile::open(post, false)?)
        } else {
            (
                StatFile::open(weights.to_path_buf(), true)?,
                StatFile::open(weights.to_path_buf(), true)?,
            )
        };
        let cameras = config
            .cameras
            .iter()
            .map(|c| inputs.feature(&c.key, config.norm_visual, 3))
            .collect::<Result<Vec<_>>>()?;
        let state = match config.state_dim {
            Some(d) => inputs.feature("observation.state", config.norm_state, d)?,
            None => FeatureNorm::identity(),
        };
        let env_state = match config.env_state_dim {
            Some(d) => inputs.feature("observation.environment_state", config.norm_env, d)?,
            None => FeatureNorm::identity(),
        };
        let action = outputs.feature("action", config.norm_action, config.action_dim)?;
        let source = if inputs.legacy {
            format!("{} (in-model buffers)", inputs.path.display())
        } else {
            format!("{} and {}", inputs.path.display(), outputs.path.display())
        };
        Ok(Self {
            cameras,
            state,
            env_state,
            action,
            source,
        })
    }

    /// Whether a key of `model.safetensors` is one of the older format's statistics buffers.
    pub fn is_buffer_key(key: &str) -> bool {
        key.starts_with("normalize_inputs.")
            || key.starts_with("normalize_targets.")
            || key.starts_with("unnormalize_outputs.")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mean_std_and_min_max_round_trip_as_lerobot_writes_them() {
        let n = FeatureNorm::new(NormMode::MeanStd, vec![1.0, -2.0], vec![2.0, 0.5]);
        let mut x = [3.0f32, -1.0];
        n.normalize(&mut x);
        assert!(
            (x[0] - 1.0).abs() < 1e-6 && (x[1] - 2.0).abs() < 1e-6,
            "{x:?}"
        );
        n.unnormalize(&mut x);
        assert!(
            (x[0] - 3.0).abs() < 1e-6 && (x[1] + 1.0).abs() < 1e-6,
            "{x:?}"
        );
        let m = FeatureNorm::new(NormMode::MinMax, vec![0.0, 1.0], vec![4.0, 1.0]);
        let mut y = [1.0f32, 1.0];
        m.normalize(&mut y);
        // A constant feature (min = max) maps to -1, as LeRobot's eps denominator does.
        assert!(
            (y[0] + 0.5).abs() < 1e-6 && (y[1] + 1.0).abs() < 1e-6,
            "{y:?}"
        );
        let mut a = [-0.5f32];
        m.unnormalize(&mut a);
        assert!((a[0] - 1.0).abs() < 1e-6);
    }
}
