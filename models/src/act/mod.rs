//! LeRobot's ACT policy (Action Chunking Transformer), for inference, loaded from the folder
//! that LeRobot's `save_pretrained` / `lerobot-train` writes, unchanged: `config.json`,
//! `model.safetensors` under LeRobot's own key names, and the normalisation statistics (the
//! processor files, or the older in-model buffers).
//!
//! The forward pass is LeRobot's `ACT.forward` without the VAE encoder (the latent is zero at
//! inference): per camera a ResNet feature map, a 1x1 projection and a 2-D sine position
//! embedding; tokens [latent, state, env state, image tokens...] through the encoder; `chunk`
//! zero queries with learnt position embeddings through the decoder; a linear action head.
//! Images arrive as RGB8 (H, W, 3), are scaled to [0, 1] and normalised as LeRobot's
//! preprocessor does; actions leave de-normalised.

mod config;
mod conv;
mod normalize;
mod resnet;
mod transformer;
mod untrained;
mod winograd;

use std::path::Path;

use candle_core::{Device, Module, Tensor};
use candle_nn::{LayerNorm, Linear, VarBuilder};

pub use config::{ActConfig, Activation, Camera, FeatureType, NormMode, ACT_CONFIG_FILE};
pub use normalize::{ActNormalization, FeatureNorm, POSTPROCESSOR_FILE, PREPROCESSOR_FILE};
pub use untrained::{UNTRAINED_POST_STATS, UNTRAINED_PRE_STATS};

use crate::error::{ModelError, Result};
use crate::weights::WeightFile;
use resnet::{PointwiseProjection, ResNet, FEATURE_CHANNELS};
use transformer::{final_norm, DecoderLayer, EncoderLayer};

/// The weights file of a LeRobot policy directory.
pub const ACT_WEIGHTS_FILE: &str = "model.safetensors";

/// One camera image, borrowed: RGB8 row-major (H, W, 3). Any size is accepted, as LeRobot's
/// ACT accepts it (its preprocessing does not resize; the image tokens and their position
/// embedding follow the feature map); every image of one camera in a batch has one size.
#[derive(Debug, Clone, Copy)]
pub struct ActImage<'a> {
    /// The pixels.
    pub rgb: &'a [u8],
    /// Height.
    pub height: usize,
    /// Width.
    pub width: usize,
}

/// One observation of one episode, borrowed, with its images in the config's camera order.
#[derive(Debug, Clone, Copy)]
pub struct ActObservation<'a> {
    /// One image per camera.
    pub images: &'a [ActImage<'a>],
    /// `observation.state` (empty when the policy takes none).
    pub state: &'a [f32],
    /// `observation.environment_state` (empty when the policy takes none).
    pub env_state: &'a [f32],
}

/// An ACT policy ready for inference.
#[derive(Debug)]
pub struct ActPolicy {
    config: ActConfig,
    norm: ActNormalization,
    backbone: Option<ResNet>,
    image_proj: Option<PointwiseProjection>,
    latent_token: Tensor,
    state_proj: Option<Linear>,
    env_proj: Option<Linear>,
    pos_1d: Tensor,
    /// 2-D position embeddings by feature-map size (h, w).
    camera_pos: std::sync::Mutex<Vec<((usize, usize), Tensor)>>,
    /// The normalised images of the current batch (reused: no allocation per step once the
    /// largest batch has been seen).
    input: std::sync::Mutex<Vec<f32>>,
    encoder: Vec<EncoderLayer>,
    encoder_norm: Option<LayerNorm>,
    decoder: Vec<DecoderLayer>,
    decoder_norm: LayerNorm,
    decoder_pos: Tensor,
    action_head: Linear,
    device: Device,
}

/// Keys of `model.safetensors` that inference does not use: the VAE encoder (training only)
/// and the older format's statistics buffers (read separately).
fn is_training_only_key(key: &str) -> bool {
    key.starts_with("model.vae_encoder")
        || ActNormalization::is_buffer_key(key)
        || key.ends_with("num_batches_tracked")
}

/// LeRobot's `ACTSinusoidalPositionEmbedding2d` for an (h, w) feature map and model width d:
/// (1, h*w, d) tokens, y embedding in the first d/2 channels, x in the rest.
fn sine_position_2d(h: usize, w: usize, d: usize, dev: &Device) -> Result<Tensor> {
    let half = d / 2;
    let two_pi = 2.0 * std::f32::consts::PI;
    let eps = 1e-6f32;
    let inv: Vec<f32> = (0..half)
        .map(|c| 10000f32.powf(2.0 * (c / 2) as f32 / half as f32))
        .collect();
    let mut out = vec![0f32; h * w * d];
    for i in 0..h {
        let y = (i + 1) as f32 / (h as f32 + eps) * two_pi;
        for j in 0..w {
            let x = (j + 1) as f32 / (w as f32 + eps) * two_pi;
            let row = &mut out[(i * w + j) * d..(i * w + j + 1) * d];
            for c in 0..half {
                let (ay, ax) = (y / inv[c], x / inv[c]);
                let (vy, vx) = if c % 2 == 0 {
                    (ay.sin(), ax.sin())
                } else {
                    (ay.cos(), ax.cos())
                };
                row[c] = vy;
                row[half + c] = vx;
            }
        }
    }
    Ok(Tensor::from_vec(out, (1, h * w, d), dev)?)
}

impl ActPolicy {
    /// Loads the policy in `dir` (see the module docs for the files).
    pub fn load(dir: &Path, device: &Device) -> Result<Self> {
        let config = ActConfig::load(dir)?;
        let weights_path = dir.join(ACT_WEIGHTS_FILE);
        let norm = ActNormalization::load(dir, &config, &weights_path)?;
        let file = WeightFile::open(&weights_path, device)?;
        let policy = file.build(|vb| Self::assemble(vb, &config, &norm, device))?;
        file.finish(is_training_only_key)?;
        Ok(policy)
    }

    /// Builds the networks from `vb` (LeRobot's key names).
    fn assemble(
        vb: VarBuilder,
        c: &ActConfig,
        norm: &ActNormalization,
        device: &Device,
    ) -> Result<Self> {
        let d = c.dim_model;
        let vb = vb.pp("model");
        let (backbone, image_proj) = if c.cameras.is_empty() {
            (None, None)
        } else {
            (
                Some(ResNet::new(vb.pp("backbone"), c.resnet_blocks)?),
                Some(PointwiseProjection::new(
                    vb.pp("encoder_img_feat_input_proj"),
                    FEATURE_CHANNELS,
                    d,
                )?),
            )
        };
        // The latent is zero at inference, so its projection is the bias (the weight is
        // still loaded, to check the file).
        let lp = vb.pp("encoder_latent_input_proj");
        let _ = lp.get_with_hints(
            (d, c.latent_dim),
            "weight",
            crate::nn::linear_init(c.latent_dim),
        )?;
        let latent_token = lp
            .get_with_hints(d, "bias", crate::nn::linear_init(c.latent_dim))?
            .reshape((1, 1, d))?;
        let lin = |name: &str, inp: usize| -> Result<Linear> {
            let v = vb.pp(name);
            Ok(Linear::new(
                v.get_with_hints((d, inp), "weight", crate::nn::linear_init(inp))?,
                Some(v.get_with_hints(d, "bias", crate::nn::linear_init(inp))?),
            ))
        };
        let state_proj = c
            .state_dim
            .map(|s| lin("encoder_robot_state_input_proj", s))
            .transpose()?;
        let env_proj = c
            .env_state_dim
            .map(|s| lin("encoder_env_state_input_proj", s))
            .transpose()?;
        let n_1d = 1 + usize::from(c.state_dim.is_some()) + usize::from(c.env_state_dim.is_some());
        let pos_1d = vb
            .pp("encoder_1d_feature_pos_embed")
            .get_with_hints(
                (n_1d, d),
                "weight",
                candle_nn::Init::Randn {
                    mean: 0.0,
                    stdev: 1.0,
                },
            )?
            .reshape((1, n_1d, d))?;
        let encoder = (0..c.n_encoder_layers)
            .map(|i| EncoderLayer::new(vb.pp(format!("encoder.layers.{i}")), c))
            .collect::<Result<Vec<_>>>()?;
        let encoder_norm = if c.pre_norm {
            Some(final_norm(vb.pp("encoder.norm"), d)?)
        } else {
            None
        };
        let decoder = (0..c.n_decoder_layers)
            .map(|i| DecoderLayer::new(vb.pp(format!("decoder.layers.{i}")), c))
            .collect::<Result<Vec<_>>>()?;
        let decoder_norm = final_norm(vb.pp("decoder.norm"), d)?;
        let decoder_pos = vb
            .pp("decoder_pos_embed")
            .get_with_hints(
                (c.chunk, d),
                "weight",
                candle_nn::Init::Randn {
                    mean: 0.0,
                    stdev: 1.0,
                },
            )?
            .reshape((1, c.chunk, d))?;
        let head = vb.pp("action_head");
        let action_head = Linear::new(
            head.get_with_hints((c.action_dim, d), "weight", crate::nn::linear_init(d))?,
            Some(head.get_with_hints(c.action_dim, "bias", crate::nn::linear_init(d))?),
        );
        Ok(ActPolicy {
            config: c.clone(),
            norm: norm.clone(),
            backbone,
            image_proj,
            latent_token,
            state_proj,
            env_proj,
            pos_1d,
            camera_pos: std::sync::Mutex::new(Vec::new()),
            input: std::sync::Mutex::new(Vec::new()),
            encoder,
            encoder_norm,
            decoder,
            decoder_norm,
            decoder_pos,
            action_head,
            device: device.clone(),
        })
    }

    /// The configuration.
    pub fn config(&self) -> &ActConfig {
        &self.config
    }

    /// The normalisation statistics.
    pub fn normalization(&self) -> &ActNormalization {
        &self.norm
    }

    fn check(&self, obs: &[ActObservation<'_>]) -> Result<()> {
        let c = &self.config;
        for o in obs {
            if o.images.len() != c.cameras.len() {
                return Err(ModelError::BadInput {
                    name: "images",
                    expected: format!("{} cameras", c.cameras.len()),
                    found: vec![o.images.len()],
                });
            }
            for (i, (img, cam)) in o.images.iter().zip(&c.cameras).enumerate() {
                let first = &obs[0].images[i];
                if img.height == 0
                    || img.width == 0
                    || img.rgb.len() != img.height * img.width * 3
                    || (img.height, img.width) != (first.height, first.width)
                {
                    return Err(ModelError::BadInput {
                        name: "image",
                        expected: format!(
                            "{}: {}x{}x3 RGB8 bytes, one size per camera in a batch",
                            cam.key, first.height, first.width
                        ),
                        found: vec![img.height, img.width, img.rgb.len()],
                    });
                }
            }
            for (name, got, want) in [
                ("observation.state", o.state.len(), c.state_dim.unwrap_or(0)),
                (
                    "observation.environment_state",
                    o.env_state.len(),
                    c.env_state_dim.unwrap_or(0),
                ),
            ] {
                if got != want {
                    return Err(ModelError::BadInput {
                        name,
                        expected: format!("{want} values"),
                        found: vec![got],
                    });
                }
            }
        }
        Ok(())
    }

    /// Camera `i`'s images of the batch, normalised, as (B, 3, H, W) f32 values written into
    /// `scratch` (read straight from the caller's RGB8, the service's shared memory); returns
    /// the dims.
    fn normalise_camera(
        &self,
        i: usize,
        obs: &[ActObservation<'_>],
        scratch: &mut Vec<f32>,
    ) -> (usize, usize, usize, usize) {
        let norm = &self.norm.cameras[i];
        let (h, w) = (obs[0].images[i].height, obs[0].images[i].width);
        let hw = h * w;
        scratch.resize(obs.len() * 3 * hw, 0.0);
        for (b, o) in obs.iter().enumerate() {
            let img = o.images[i].rgb;
            let out = &mut scratch[b * 3 * hw..(b + 1) * 3 * hw];
            for ch in 0..3 {
                let plane = &mut out[ch * hw..(ch + 1) * hw];
                for (p, v) in plane.iter_mut().enumerate() {
                    *v = norm.normalize_at(ch, f32::from(img[p * 3 + ch]) / 255.0);
                }
            }
        }
        (obs.len(), 3, h, w)
    }

    /// The image position embedding for an (h, w) feature map, computed once per size.
    fn position_embedding(&self, h: usize, w: usize) -> Result<Tensor> {
        let mut cache = self
            .camera_pos
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner);
        if let Some((_, t)) = cache.iter().find(|(size, _)| *size == (h, w)) {
            return Ok(t.clone());
        }
        let t = sine_position_2d(h, w, self.config.dim_model, &self.device)?;
        cache.push(((h, w), t.clone()));
        Ok(t)
    }

    /// Predicts one de-normalised chunk per observation: `out` gets B x chunk x A values.
    pub fn predict_chunks(&self, obs: &[ActObservation<'_>], out: &mut Vec<f32>) -> Result<()> {
        self.check(obs)?;
        out.clear();
        if obs.is_empty() {
            return Ok(());
        }
        let c = &self.config;
        let b = obs.len();
        let d = c.dim_model;
        let mut tokens = vec![self.latent_token.broadcast_as((b, 1, d))?.contiguous()?];
        let mut pos = vec![self.pos_1d.clone()];
        let mut flat = Vec::new();
        for (proj, norm, dim, pick) in [
            (&self.state_proj, &self.norm.state, c.state_dim, 0),
            (&self.env_proj, &self.norm.env_state, c.env_state_dim, 1),
        ] {
            let (Some(proj), Some(dim)) = (proj, dim) else {
                continue;
            };
            flat.clear();
            for o in obs {
                let start = flat.len();
                flat.extend_from_slice(if pick == 0 { o.state } else { o.env_state });
                norm.normalize(&mut flat[start..]);
            }
            let x = Tensor::from_slice(&flat, (b, dim), &self.device)?;
            tokens.push(proj.forward(&x)?.reshape((b, 1, d))?);
        }
        if let (Some(backbone), Some(image_proj)) = (&self.backbone, &self.image_proj) {
            // The normalised images: one buffer, reused from step to step.
            let mut scratch = self
                .input
                .lock()
                .unwrap_or_else(std::sync::PoisonError::into_inner);
            for i in 0..c.cameras.len() {
                let dims = self.normalise_camera(i, obs, &mut scratch);
                let features =
                    backbone.forward_slice(&scratch[..dims.0 * 3 * dims.2 * dims.3], dims)?;
                let t = image_proj.tokens(&features)?;
                let (_, _, fh, fw) = features.dims4()?;
                tokens.push(t);
                pos.push(self.position_embedding(fh, fw)?);
            }
        }
        let mut x = Tensor::cat(&tokens, 1)?;
        let pos = Tensor::cat(&pos, 1)?;
        for layer in &self.encoder {
            x = layer.forward(&x, &pos)?;
        }
        if let Some(n) = &self.encoder_norm {
            x = n.forward(&x)?;
        }
        let mut y = Tensor::zeros((b, c.chunk, d), candle_core::DType::F32, &self.device)?;
        for layer in &self.decoder {
            y = layer.forward(&y, &self.decoder_pos, &x, &pos)?;
        }
        let y = self.decoder_norm.forward(&y)?;
        let actions = self
            .action_head
            .forward(&y.reshape((b * c.chunk, d))?)?
            .flatten_all()?
            .to_vec1::<f32>()?;
        out.extend_from_slice(&actions);
        self.norm.action.unnormalize(out);
        Ok(())
    }
}
