//! LeRobot's ACT `config.json` (written by `save_pretrained`), read as it is: only the fields
//! inference needs, every one checked, and errors that name the file and the key.

use std::path::{Path, PathBuf};

use serde::de::{Deserializer, MapAccess, Visitor};
use serde::Deserialize;

use crate::error::{ModelError, Result};

/// The `config.json` of a LeRobot policy directory.
pub const ACT_CONFIG_FILE: &str = "config.json";

/// How LeRobot normalises one feature type (`normalization_mapping`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "SCREAMING_SNAKE_CASE")]
pub enum NormMode {
    /// Unchanged.
    Identity,
    /// `(x - mean) / (std + eps)`.
    MeanStd,
    /// To [-1, 1] by min and max.
    MinMax,
    /// To [-1, 1] by the 1st and 99th percentiles.
    Quantiles,
    /// To [-1, 1] by the 10th and 90th percentiles.
    Quantile10,
}

/// A feature's type in `input_features` / `output_features`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "SCREAMING_SNAKE_CASE")]
pub enum FeatureType {
    /// A camera image (3, H, W).
    Visual,
    /// The robot state.
    State,
    /// The environment state.
    Env,
    /// The action.
    Action,
    /// Anything else LeRobot knows (reward, language): not an ACT input.
    #[serde(other)]
    Other,
}

#[derive(Debug, Clone, Deserialize)]
struct Feature {
    #[serde(rename = "type")]
    kind: FeatureType,
    shape: Vec<usize>,
}

/// A JSON object read in document order (LeRobot's camera order is its dict order).
#[derive(Debug, Clone)]
struct Ordered<V>(Vec<(String, V)>);

impl<V> Default for Ordered<V> {
    fn default() -> Self {
        Self(Vec::new())
    }
}

impl<'de, V: Deserialize<'de>> Deserialize<'de> for Ordered<V> {
    fn deserialize<D: Deserializer<'de>>(d: D) -> std::result::Result<Self, D::Error> {
        struct V2<V>(std::marker::PhantomData<V>);
        impl<'de, V: Deserialize<'de>> Visitor<'de> for V2<V> {
            type Value = Ordered<V>;
            fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
                f.write_str("an object")
            }
            fn visit_map<A: MapAccess<'de>>(
                self,
                mut m: A,
            ) -> std::result::Result<Self::Value, A::Error> {
                let mut out = Vec::new();
                while let Some((k, v)) = m.next_entry::<String, V>()? {
                    out.push((k, v));
                }
                Ok(Ordered(out))
            }
        }
        d.deserialize_map(V2(std::marker::PhantomData))
    }
}

#[derive(Debug, Deserialize)]
struct RawConfig {
    #[serde(rename = "type")]
    kind: String,
    #[serde(default = "one")]
    n_obs_steps: usize,
    input_features: Ordered<Feature>,
    output_features: Ordered<Feature>,
    chunk_size: usize,
    n_action_steps: usize,
    #[serde(default)]
    normalization_mapping: Ordered<NormMode>,
    vision_backbone: String,
    #[serde(default)]
    replace_final_stride_with_dilation: serde_json::Value,
    pre_norm: bool,
    dim_model: usize,
    n_heads: usize,
    dim_feedforward: usize,
    feedforward_activation: String,
    n_encoder_layers: usize,
    n_decoder_layers: usize,
    latent_dim: usize,
    #[serde(default)]
    temporal_ensemble_coeff: Option<f64>,
}

fn one() -> usize {
    1
}

/// The feed-forward activation of the transformer layers.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Activation {
    /// ReLU.
    Relu,
    /// GELU (exact, erf).
    Gelu,
}

/// One camera input: its feature key and the (H, W) the model was trained on.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Camera {
    /// The feature key, e.g. `observation.images.top`.
    pub key: String,
    /// Image height.
    pub height: usize,
    /// Image width.
    pub width: usize,
}

impl Camera {
    /// The camera's name: the key after `observation.images.` (or the whole key).
    pub fn name(&self) -> &str {
        self.key
            .strip_prefix("observation.images.")
            .or_else(|| self.key.strip_prefix("observation."))
            .unwrap_or(&self.key)
    }
}

/// An ACT policy's configuration, checked.
#[derive(Debug, Clone, PartialEq)]
pub struct ActConfig {
    /// Cameras in LeRobot's order (the order of `input_features`).
    pub cameras: Vec<Camera>,
    /// `observation.state` size (None: the policy takes no robot state).
    pub state_dim: Option<usize>,
    /// `observation.environment_state` size.
    pub env_state_dim: Option<usize>,
    /// Action size.
    pub action_dim: usize,
    /// Actions per chunk (`chunk_size`).
    pub chunk: usize,
    /// Actions executed per chunk without ensembling (`n_action_steps`).
    pub n_action_steps: usize,
    /// `temporal_ensemble_coeff` (None: chunk execution).
    pub temporal_ensemble_coeff: Option<f64>,
    /// Backbone: ResNet block counts per stage ([2, 2, 2, 2] for resnet18).
    pub resnet_blocks: [usize; 4],
    /// The backbone's name, for messages.
    pub backbone: String,
    /// Pre-norm transformer layers (and a final encoder norm).
    pub pre_norm: bool,
    /// Transformer width.
    pub dim_model: usize,
    /// Attention heads.
    pub n_heads: usize,
    /// Feed-forward width.
    pub dim_feedforward: usize,
    /// Feed-forward activation.
    pub activation: Activation,
    /// Encoder layers.
    pub n_encoder_layers: usize,
    /// Decoder layers.
    pub n_decoder_layers: usize,
    /// VAE latent size (the latent is zero at inference).
    pub latent_dim: usize,
    /// Normalisation per feature type: (visual, state, env, action).
    pub norm_visual: NormMode,
    /// State normalisation.
    pub norm_state: NormMode,
    /// Environment state normalisation.
    pub norm_env: NormMode,
    /// Action normalisation.
    pub norm_action: NormMode,
}

fn bad(path: &Path, key: &str, reason: impl std::fmt::Display) -> ModelError {
    ModelError::LeRobot {
        path: path.to_path_buf(),
        key: key.to_owned(),
        reason: reason.to_string(),
    }
}

impl ActConfig {
    /// Whether `dir` looks like a LeRobot policy directory (a config.json with a `type`).
    pub fn is_lerobot_dir(dir: &Path) -> bool {
        let Ok(text) = std::fs::read_to_string(dir.join(ACT_CONFIG_FILE)) else {
            return false;
        };
        serde_json::from_str::<serde_json::Value>(&text)
            .ok()
            .and_then(|v| v.get("type").map(|t| t.is_string()))
            .unwrap_or(false)
            && !text.contains("\"samtm-checkpoint\"")
    }

    /// Reads and checks `dir/config.json`.
    pub fn load(dir: &Path) -> Result<Self> {
        let path: PathBuf = dir.join(ACT_CONFIG_FILE);
        let text = std::fs::read_to_string(&path).map_err(|source| ModelError::Io {
            path: path.clone(),
            source,
        })?;
        Self::parse(&text, &path)
    }

    /// Parses a config's text; `path` is named in errors.
    pub fn parse(text: &str, path: &Path) -> Result<Self> {
        let raw: RawConfig =
            serde_json::from_str(text).map_err(|source| ModelError::ConfigJson {
                path: path.to_path_buf(),
                source,
            })?;
        if raw.kind != "act" {
            return Err(bad(
                path,
                "type",
                format!("{:?} is not an ACT policy (\"act\")", raw.kind),
            ));
        }
        if raw.n_obs_steps != 1 {
            return Err(bad(
                path,
                "n_obs_steps",
                format!("{} (ACT takes 1)", raw.n_obs_steps),
            ));
        }
        let mut cameras = Vec::new();
        let (mut state_dim, mut env_state_dim) = (None, None);
        for (key, f) in &raw.input_features.0 {
            let at = format!("input_features.{key}.shape");
            match f.kind {
                FeatureType::Visual => match f.shape[..] {
                    [3, h, w] if h > 0 && w > 0 => cameras.push(Camera {
                        key: key.clone(),
                        height: h,
                        width: w,
                    }),
                    _ => {
                        return Err(bad(
                            path,
                            &at,
                            format!("{:?} (expected [3, H, W])", f.shape),
                        ))
                    }
                },
                FeatureType::State | FeatureType::Env => {
                    let [d] = f.shape[..] else {
                        return Err(bad(path, &at, format!("{:?} (expected [d])", f.shape)));
                    };
                    if d == 0 {
                        return Err(bad(path, &at, "a zero-sized state"));
                    }
                    if f.kind == FeatureType::State {
                        state_dim = Some(d);
                    } else {
                        env_state_dim = Some(d);
                    }
                }
                FeatureType::Action | FeatureType::Other => {}
            }
        }
        if cameras.is_empty() && env_state_dim.is_none() {
            return Err(bad(
                path,
                "input_features",
                "ACT needs a camera or the environment state",
            ));
        }
        let action = raw
            .output_features
            .0
            .iter()
            .find(|(k, _)| k == "action")
            .ok_or_else(|| bad(path, "output_features.action", "missing"))?;
        let action_dim = match action.1.shape[..] {
            [a] if a > 0 => a,
            _ => {
                return Err(bad(
                    path,
                    "output_features.action.shape",
                    format!("{:?} (expected [A])", action.1.shape),
                ))
            }
        };
        let resnet_blocks = match raw.vision_backbone.as_str() {
            "resnet18" => [2, 2, 2, 2],
            "resnet34" => [3, 4, 6, 3],
            other => {
                return Err(bad(
                    path,
                    "vision_backbone",
                    format!("{other:?} is not supported (resnet18, resnet34)"),
                ))
            }
        };
        let dilation = match &raw.replace_final_stride_with_dilation {
            serde_json::Value::Bool(b) => *b,
            serde_json::Value::Number(n) => n.as_i64() != Some(0),
            serde_json::Value::Null => false,
            _ => true,
        };
        if dilation {
            // torchvision's BasicBlock refuses dilation, so LeRobot cannot build it either.
            return Err(bad(
                path,
                "replace_final_stride_with_dilation",
                "dilation is not supported with a BasicBlock ResNet",
            ));
        }
        let activation = match raw.feedforward_activation.as_str() {
            "relu" => Activation::Relu,
            "gelu" => Activation::Gelu,
            other => {
                return Err(bad(
                    path,
                    "feedforward_activation",
                    format!("{other:?} is not supported (relu, gelu)"),
                ))
            }
        };
        if raw.dim_model == 0 || raw.n_heads == 0 || !raw.dim_model.is_multiple_of(raw.n_heads) {
            return Err(bad(
                path,
                "n_heads",
                format!(
                    "dim_model {} is not a multiple of n_heads {}",
                    raw.dim_model, raw.n_heads
                ),
            ));
        }
        if !cameras.is_empty() && !raw.dim_model.is_multiple_of(4) {
            return Err(bad(
                path,
                "dim_model",
                "the 2-D image position embedding needs a multiple of 4",
            ));
        }
        if raw.chunk_size == 0 || raw.n_action_steps == 0 || raw.n_action_steps > raw.chunk_size {
            return Err(bad(
                path,
                "n_action_steps",
                format!(
                    "{} with chunk_size {} (need 1 <= n_action_steps <= chunk_size)",
                    raw.n_action_steps, raw.chunk_size
                ),
            ));
        }
        if raw.temporal_ensemble_coeff.is_some() && raw.n_action_steps != 1 {
            return Err(bad(
                path,
                "temporal_ensemble_coeff",
                "temporal ensembling needs n_action_steps = 1",
            ));
        }
        if raw.dim_feedforward == 0 || raw.n_decoder_layers == 0 || raw.latent_dim == 0 {
            return Err(bad(path, "dim_feedforward", "zero-sized layers"));
        }
        let mode = |name: &str| -> NormMode {
            raw.normalization_mapping
                .0
                .iter()
                .find(|(k, _)| k == name)
                .map(|(_, m)| *m)
                .unwrap_or(NormMode::Identity)
        };
        Ok(Self {
            cameras,
            state_dim,
            env_state_dim,
            action_dim,
            chunk: raw.chunk_size,
            n_action_steps: raw.n_action_steps,
            temporal_ensemble_coeff: raw.temporal_ensemble_coeff,
            resnet_blocks,
            backbone: raw.vision_backbone,
            pre_norm: raw.pre_norm,
            dim_model: raw.dim_model,
            n_heads: raw.n_heads,
            dim_feedforward: raw.dim_feedforward,
            activation,
            n_encoder_layers: raw.n_encoder_layers,
            n_decoder_layers: raw.n_decoder_layers,
            latent_dim: raw.latent_dim,
            norm_visual: mode("VISUAL"),
            norm_state: mode("STATE"),
            norm_env: mode("ENV"),
            norm_action: mode("ACTION"),
        })
    }
}
