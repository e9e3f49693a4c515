//! The Track Transformer (planner): one frame, query points and a task embedding in, future
//! point tracks out. docs/atm-reference.md §1.

use candle_core::{DType, Tensor};
use candle_nn::{Init, VarBuilder};

use crate::config::PlannerConfig;
use crate::error::{expect_dims, ModelError, Result};
use crate::kernels;
use crate::nn::{sincos_2d, Buffers, Dense, MqaLayer};

/// What one planner pass returns.
#[derive(Debug, Clone)]
pub struct PlannerOutput {
    /// Predicted absolute normalised positions (B, T, N, 2), steps t0 .. t0 + T - 1.
    pub tracks: Tensor,
    /// Patch reconstruction (B, num_patches, patch * patch * 3) in [-1, 1] units, when asked.
    pub recon: Option<Tensor>,
    /// Training mode only: which patch tokens were replaced by the mask token (B, num_patches),
    /// 1.0 = replaced.
    pub patch_mask: Option<Tensor>,
}

/// The planner. Build with [`TrackPlanner::new`]; keys mirror the official state_dict.
#[derive(Debug, Clone)]
pub struct TrackPlanner {
    cfg: PlannerConfig,
    /// Conv1d over time, folded: every future step of the input track repeats the query point,
    /// so the kernel taps sum to one (D, 2) matrix. Kept as the raw weight for training.
    track_conv_weight: Tensor,
    track_conv_bias: Tensor,
    track_embed: Tensor,
    /// Patch embedding Conv2d as a (patch*patch*3 -> D) matrix over unfolded patches.
    img_proj: Dense,
    img_embed: Tensor,
    mask_token: Tensor,
    text_proj: Dense,
    layers: Vec<MqaLayer>,
    track_decoder: Dense,
    img_decoder: Dense,
    buffers: Buffers,
}

impl TrackPlanner {
    /// Builds the planner from `vb` (the planner's root: no prefix in `planner.safetensors`,
    /// `track` inside an official policy state_dict).
    pub fn new(cfg: &PlannerConfig, vb: VarBuilder) -> Result<Self> {
        cfg.validate()?;
        let d = cfg.width;
        let tp = cfg.track_patch;
        let p = cfg.patch_size;
        let mut buffers = Buffers::default();

        let tvb = vb.pp("track_proj_encoder").pp("conv");
        let track_conv_weight = tvb.get_with_hints((d, 2, tp), "weight", conv_init(2 * tp))?;
        let track_conv_bias = tvb.get_with_hints(d, "bias", conv_init(2 * tp))?;
        let track_embed = vb.get_with_hints(
            (1, cfg.track_tokens_per_point(), 1, d),
            "track_embed",
            Init::Randn {
                mean: 0.0,
                stdev: 0.02,
            },
        )?;

        let ivb = vb.pp("img_proj_encoder").pp("proj");
        let img_w = ivb.get_with_hints((d, 3, p, p), "weight", conv_init(3 * p * p))?;
        let img_b = ivb.get_with_hints(d, "bias", conv_init(3 * p * p))?;
        let img_proj = Dense::from_parts(img_w.reshape((d, 3 * p * p))?, Some(img_b));
        let side = cfg.image_size / p;
        let img_embed = buffers.get_or(&vb, "img_embed", &[1, side * side, d], |dev| {
            sincos_2d(side, d, dev)
        })?;
        let mask_token = vb.get_with_hints(
            (1, 1, d),
            "mask_token",
            Init::Randn {
                mean: 0.0,
                stdev: 0.02,
            },
        )?;
        let text_proj = Dense::new(
            cfg.task_dim,
            d,
            true,
            vb.pp("language_encoder").pp("projection").pp("0"),
        )?;
        let layers = (0..cfg.depth)
            .map(|i| {
                MqaLayer::new(
                    d,
                    cfg.heads,
                    cfg.head_dim,
                    cfg.mlp_dim,
                    cfg.dropout,
                    vb.pp("transformer").pp("layers").pp(i),
                    &mut buffers,
                )
            })
            .collect::<Result<Vec<_>>>()?;
        let track_decoder = Dense::new(d, 2 * tp, true, vb.pp("track_decoder"))?;
        let img_decoder = Dense::new(d, 3 * p * p, true, vb.pp("img_decoder"))?;
        Ok(Self {
            cfg: cfg.clone(),
            track_conv_weight,
            track_conv_bias,
            track_embed,
            img_proj,
            img_embed,
            mask_token,
            text_proj,
            layers,
            track_decoder,
            img_decoder,
            buffers,
        })
    }

    /// The dimensions this planner was built with.
    pub fn config(&self) -> &PlannerConfig {
        &self.cfg
    }

    /// Fixed tensors computed rather than loaded (saved along with the weights).
    pub fn buffers(&self) -> &Buffers {
        &self.buffers
    }

    /// Runs the planner.
    /// - `image`: (B, 3, H, W) f32 in 0..255 (H = W = `image_size`);
    /// - `points`: (B, N, 2) normalised (x / W, y / H), any N;
    /// - `task`: (B, E);
    /// - `train`: dropout and mask-token replacement on;
    /// - `reconstruct`: also decode the image patches.
    pub fn forward(
        &self,
        image: &Tensor,
        points: &Tensor,
        task: &Tensor,
        train: bool,
        reconstruct: bool,
    ) -> Result<PlannerOutput> {
        let _span = tracing::trace_span!("planner").entered();
        let cfg = &self.cfg;
        let b = image.dim(0)?;
        expect_dims(
            "planner image",
            image,
            &[b, 3, cfg.image_size, cfg.image_size],
        )?;
        let n = points.dim(1).map_err(|_| bad("planner points", points))?;
        expect_dims("planner points", points, &[b, n, 2])?;
        expect_dims("planner task", task, &[b, cfg.task_dim])?;
        let d = cfg.width;
        let tpp = cfg.track_tokens_per_point();

        // Track tokens (B, Tp*N, D), time-major.
        let w_eff = self.track_conv_weight.sum(2)?; // (D, 2)
        let pt = points
            .reshape((b * n, 2))?
            .matmul(&w_eff.t()?)?
            .broadcast_add(&self.track_conv_bias)?
            .reshape((b, 1, n, d))?;
        let track_tokens = pt
            .broadcast_add(&self.track_embed)?
            .reshape((b, tpp * n, d))?;

        // Image tokens (B, P, D).
        // Straight from the raw frames (0..255 -> [-1, 1] inside the kernel): no normalised copy
        // and no unfolded copy of the frames per step.
        let mut img_tokens = self.img_proj.add_bias(&kernels::patch_embed(
            image,
            self.img_proj.weight(),
            cfg.patch_size,
            2.0 / 255.0,
            -1.0,
        )?)?;
        let patch_mask = if train && cfg.mask_ratio > 0.0 {
            let np = img_tokens.dim(1)?;
            let m = Tensor::rand(0f32, 1f32, (b, np), image.device())?
                .lt(f64::from(cfg.mask_ratio))?
                .to_dtype(DType::F32)?;
            let m3 = m.unsqueeze(2)?;
            let keep = (1.0 - &m3)?;
            img_tokens =
                (img_tokens.broadcast_mul(&keep)? + m3.broadcast_mul(&self.mask_token)?)?;
            Some(m)
        } else {
            None
        };
        let img_tokens = img_tokens.broadcast_add(&self.img_embed)?;

        let text = self.text_proj.forward(task)?.unsqueeze(1)?;
        let mut x = Tensor::cat(&[&track_tokens, &img_tokens, &text], 1)?;
        for layer in &self.layers {
            x = layer.forward(&x, train)?;
        }

        let tp = cfg.track_patch;
        let tracks = self
            .track_decoder
            .forward(&x.narrow(1, 0, tpp * n)?)?
            .reshape((b, tpp, n, tp, 2))?
            .transpose(2, 3)?
            .reshape((b, cfg.horizon, n, 2))?;
        let recon = if reconstruct {
            let np = cfg.num_patches();
            Some(self.img_decoder.forward(&x.narrow(1, tpp * n, np)?)?)
        } else {
            None
        };
        Ok(PlannerOutput {
            tracks,
            recon,
            patch_mask,
        })
    }

    /// Reference patches for the reconstruction loss: (B, P, p*p*3) in [-1, 1], per-token order
    /// patch row, patch column, channel (the `img_decoder` output layout).
    pub fn target_patches(&self, image: &Tensor) -> Result<Tensor> {
        let b = image.dim(0)?;
        let p = self.cfg.patch_size;
        let side = self.cfg.image_size / p;
        let x = image.affine(2.0 / 255.0, -1.0)?;
        Ok(x.reshape((b, 3, side, p, side, p))?
            .permute((0, 2, 4, 3, 5, 1))?
            .contiguous()?
            .reshape((b, side * side, p * p * 3))?)
    }
}

fn conv_init(fan_in: usize) -> Init {
    crate::nn::linear_init(fan_in)
}

fn bad(name: &'static str, t: &Tensor) -> ModelError {
    ModelError::BadInput {
        name,
        expected: "rank 3 (B, N, 2)".into(),
        found: t.dims().to_vec(),
    }
}
