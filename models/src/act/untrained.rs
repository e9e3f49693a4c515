//! An untrained ACT folder in LeRobot's current format, written by samtm itself: for the tests
//! that need a LeRobot folder without Python (refusals of bad files) and for the compute
//! benchmark at LeRobot's full size. Seeded random weights under LeRobot's key names, unit
//! statistics (mean 0, std 1, range [-1, 1]) in the processor files.

use std::path::Path;

use candle_core::{DType, Device, Tensor};

use super::config::ActConfig;
use super::normalize::{ActNormalization, FeatureNorm, POSTPROCESSOR_FILE, PREPROCESSOR_FILE};
use super::{ActPolicy, ACT_CONFIG_FILE, ACT_WEIGHTS_FILE};
use crate::checkpoint::write_atomic;
use crate::error::Result;
use crate::weights::{save_safetensors, SeededWeights, TensorMap};

/// The normaliser's statistics file the untrained folder's preprocessor names.
pub const UNTRAINED_PRE_STATS: &str = "policy_preprocessor_step_0_normalizer_processor.safetensors";
/// The unnormaliser's statistics file of the postprocessor.
pub const UNTRAINED_POST_STATS: &str =
    "policy_postprocessor_step_0_unnormalizer_processor.safetensors";

fn unit_stats(map: &mut TensorMap, feature: &str, shape: &[usize]) -> Result<()> {
    for (stat, v) in [
        ("mean", 0.0),
        ("std", 1.0),
        ("min", -1.0),
        ("max", 1.0),
        ("q01", -1.0),
        ("q99", 1.0),
        ("q10", -1.0),
        ("q90", 1.0),
    ] {
        let t = (Tensor::ones(shape, DType::F32, &Device::Cpu)? * v)?;
        map.insert(format!("{feature}.{stat}"), t);
    }
    Ok(())
}

fn pipeline(name: &str, step: &str, file: &str) -> String {
    serde_json::json!({
        "name": name,
        "steps": [{ "registry_name": step, "config": { "eps": 1e-8 }, "state_file": file }],
    })
    .to_string()
}

impl ActPolicy {
    /// Writes an untrained policy for `config_json` (a LeRobot ACT `config.json`) into `dir`:
    /// the config as given, `model.safetensors` from `seed`, and the processor files. Every
    /// file is written atomically.
    pub fn write_untrained(dir: &Path, config_json: &str, seed: u64) -> Result<()> {
        let config = ActConfig::parse(config_json, &dir.join(ACT_CONFIG_FILE))?;
        let identity = ActNormalization {
            cameras: vec![FeatureNorm::identity(); config.cameras.len()],
            state: FeatureNorm::identity(),
            env_state: FeatureNorm::identity(),
            action: FeatureNorm::identity(),
            source: String::new(),
        };
        let weights = SeededWeights::new(seed, &Device::Cpu);
        Self::assemble(weights.vb(), &config, &identity, &Device::Cpu)?;
        std::fs::create_dir_all(dir).map_err(|source| crate::ModelError::Io {
            path: dir.to_path_buf(),
            source,
        })?;
        let mut pre = TensorMap::new();
        for cam in &config.cameras {
            unit_stats(&mut pre, &cam.key, &[3, 1, 1])?;
        }
        if let Some(d) = config.state_dim {
            unit_stats(&mut pre, "observation.state", &[d])?;
        }
        if let Some(d) = config.env_state_dim {
            unit_stats(&mut pre, "observation.environment_state", &[d])?;
        }
        let mut post = TensorMap::new();
        unit_stats(&mut post, "action", &[config.action_dim])?;
        unit_stats(&mut pre, "action", &[config.action_dim])?;
        save_safetensors(&weights.tensors(), &dir.join(ACT_WEIGHTS_FILE))?;
        save_safetensors(&pre, &dir.join(UNTRAINED_PRE_STATS))?;
        save_safetensors(&post, &dir.join(UNTRAINED_POST_STATS))?;
        write_atomic(
            &dir.join(PREPROCESSOR_FILE),
            pipeline(
                "policy_preprocessor",
                "normalizer_processor",
                UNTRAINED_PRE_STATS,
            )
            .as_bytes(),
        )?;
        write_atomic(
            &dir.join(POSTPROCESSOR_FILE),
            pipeline(
                "policy_postprocessor",
                "unnormalizer_processor",
                UNTRAINED_POST_STATS,
            )
            .as_bytes(),
        )?;
        write_atomic(&dir.join(ACT_CONFIG_FILE), config_json.as_bytes())
    }
}
