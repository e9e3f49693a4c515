//! The track-guided policy (BCViLTPolicy generalised): per step a spatial transformer over image
//! tokens of every view, track tokens and an optional text token; a temporal transformer over
//! the window of past steps; an MLP head that outputs a chunk of k actions.
//! docs/atm-reference.md §2 and tools/reference/FIXTURES.md ("Generalisations").
//!
//! The model keeps no per-episode state. The step path takes one [`PolicyHistory`] per session
//! and updates it; the window path takes W steps at once (training).

use std::collections::BTreeMap;

use candle_core::{DType, Device, IndexOp, Tensor};
use candle_nn::{Init, VarBuilder};

use crate::config::{PolicyConfig, HEAD_VELOCITY_SCALE};
use crate::error::{expect_dims, ModelError, Result};
use crate::history::PolicyHistory;
use crate::nn::{block_causal_mask, sincos_1d, ChannelNorm, Dense, VitDims, VitStack};
use crate::patch_encoder::PatchEncoder;

/// One control step for a batch of B sessions.
#[derive(Debug, Clone, Copy)]
pub struct PolicyStepInput<'a> {
    /// Per view: (B, 3, H, W) f32 in 0..255.
    pub images: &'a [Tensor],
    /// Per view: (B, T, N_v, 2), the planner's prediction. May be empty in zero-track mode.
    pub tracks: &'a [Tensor],
    /// Per proprio group g: (B, d_g).
    pub proprio: &'a [Tensor],
    /// (B, E) task embedding (used only with the language token).
    pub task: &'a Tensor,
}

/// W consecutive steps for a batch of B samples (training-style forward).
#[derive(Debug, Clone, Copy)]
pub struct PolicyWindowInput<'a> {
    /// Per view: (B, W, 3, H, W) f32 in 0..255.
    pub images: &'a [Tensor],
    /// Per view: (B, W, T, N_v, 2). May be empty in zero-track mode.
    pub tracks: &'a [Tensor],
    /// Per proprio group g: (B, W, d_g).
    pub proprio: &'a [Tensor],
    /// Per proprio group g: (B, d_g), the step before the window (the window's first step
    /// again at an episode start, as serving sees it). Needed with `head_proprio` only; may be
    /// empty otherwise.
    pub prev_proprio: &'a [Tensor],
    /// (B, E).
    pub task: &'a Tensor,
}

/// The policy. Build with [`TrackPolicy::new`]; keys mirror the official state_dict.
#[derive(Debug, Clone)]
pub struct TrackPolicy {
    cfg: PolicyConfig,
    image_encoders: Vec<PatchEncoder>,
    img_patch_pos_embed: Tensor,
    /// Track Conv1d (kernel = stride = T) split: the (x, y) taps as a (2T -> D) matrix and the
    /// constant contribution of each view's one-hot channel folded into a per-view bias.
    track_w: Tensor,
    track_b: Tensor,
    track_patch_pos_embed: Tensor,
    modality_embed: Tensor,
    spatial_token: Tensor,
    spatial_text: Option<Dense>,
    spatial: VitStack,
    spatial_downsample: Dense,
    action_cls_token: Tensor,
    temporal_text: Option<Dense>,
    proprio_encoders: Vec<Dense>,
    temporal: VitStack,
    /// The action head: Dense, ReLU, Dense, ReLU, Dense; with `head_linear` one Dense.
    head: Vec<Dense>,
    /// With `head_track_norm`: a BatchNorm over the head's track input.
    head_track_norm: Option<ChannelNorm>,
    /// With `spatial_token_norm`: a BatchNorm over the spatial token.
    spatial_token_norm: Option<ChannelNorm>,
    /// Token order of the track tokens (point-major) as indices into the view-major list.
    track_order: Tensor,
    /// Modality index of every spatial token after the spatial token.
    modality_index: Tensor,
}

fn small_randn() -> Init {
    Init::Randn {
        mean: 0.0,
        stdev: 0.02,
    }
}

impl TrackPolicy {
    /// Builds the policy from `vb` (the root of `policy.safetensors` / an official policy
    /// state_dict; the planner under `track.*` is built separately).
    pub fn new(cfg: &PolicyConfig, vb: VarBuilder) -> Result<Self> {
        cfg.validate()?;
        let v = cfg.num_views;
        let w = cfg.spatial_width;
        let tw = cfg.temporal_width;
        let t = cfg.horizon;
        let dev = vb.device().clone();

        let image_encoders = (0..v)
            .map(|i| PatchEncoder::new(cfg.patch_mid_channels, w, vb.pp("image_encoders").pp(i)))
            .collect::<Result<Vec<_>>>()?;
        let img_patch_pos_embed = vb.get_with_hints(
            (1, v * cfg.patches_per_view(), w),
            "img_patch_pos_embed",
            small_randn(),
        )?;

        let cvb = vb.pp("track_proj_encoder").pp("conv");
        let in_ch = 2 + v;
        let conv_w =
            cvb.get_with_hints((w, in_ch, t), "weight", crate::nn::linear_init(in_ch * t))?;
        let conv_b = cvb.get_with_hints(w, "bias", crate::nn::linear_init(in_ch * t))?;
        let track_w = conv_w.narrow(1, 0, 2)?.reshape((w, 2 * t))?;
        // (V, D): bias + sum over time of the one-hot channel of view v.
        let onehot = conv_w.narrow(1, 2, v)?.sum(2)?.t()?;
        let track_b = onehot.broadcast_add(&conv_b)?;
        let track_patch_pos_embed = vb.get_with_hints(
            (1, v, w - cfg.shared_point_dims),
            "track_patch_pos_embed",
            small_randn(),
        )?;
        let modality_embed =
            vb.get_with_hints((1, 2 * v + 1, w), "modality_embed", small_randn())?;
        let spatial_token = vb.get_with_hints((1, 1, w), "spatial_token", small_randn())?;

        let text = |name: &str, out: usize| -> Result<Option<Dense>> {
            if cfg.language_token {
                Ok(Some(Dense::new(
                    cfg.task_dim,
                    out,
                    true,
                    vb.pp(name).pp("projection").pp("0"),
                )?))
            } else {
                Ok(None)
            }
        };
        let spatial_text = text("language_encoder_spatial", w)?;
        let temporal_text = text("language_encoder_temporal", tw)?;

        let spatial = VitStack::new(
            VitDims {
                width: w,
                depth: cfg.spatial_depth,
                heads: cfg.spatial_heads,
                head_dim: cfg.spatial_head_dim,
                mlp_dim: cfg.spatial_mlp_dim,
                dropout: cfg.dropout,
                drop_path: cfg.drop_path,
            },
            vb.pp("spatial_transformer"),
        )?;
        let spatial_downsample =
            Dense::new(w, cfg.spatial_out_dim, true, vb.pp("spatial_downsample"))?;
        let action_cls_token = vb.get_with_hints((1, 1, tw), "action_cls_token", small_randn())?;
        let proprio_encoders = cfg
            .proprio_dims
            .iter()
            .enumerate()
            .map(|(g, &d)| {
                Dense::new(
                    d,
                    tw,
                    true,
                    vb.pp("extra_encoder").pp("encoders").pp(g).pp("0"),
                )
            })
            .collect::<Result<Vec<_>>>()?;
        let temporal = VitStack::new(
            VitDims {
                width: tw,
                depth: cfg.temporal_depth,
                heads: cfg.temporal_heads,
                head_dim: cfg.temporal_head_dim,
                mlp_dim: cfg.temporal_mlp_dim,
                dropout: cfg.dropout,
                drop_path: cfg.drop_path,
            },
            vb.pp("temporal_transformer"),
        )?;
        let hvb = vb.pp("policy_head").pp("net");
        let outputs = cfg.chunk * cfg.action_dim;
        let head = if cfg.head_linear {
            vec![Dense::new(
                cfg.head_input_dim(),
                outputs,
                true,
                hvb.pp("linear"),
            )?]
        } else {
            vec![
                Dense::new(cfg.head_input_dim(), cfg.head_hidden, true, hvb.pp("0"))?,
                Dense::new(cfg.head_hidden, cfg.head_hidden, true, hvb.pp("2"))?,
                Dense::new(cfg.head_hidden, outputs, true, hvb.pp("4"))?,
            ]
        };
        let head_track_norm = if cfg.head_track_norm {
            Some(ChannelNorm::new(
                cfg.head_track_dim(),
                vb.pp("policy_head").pp("track_norm"),
            )?)
        } else {
            None
        };
        let spatial_token_norm = if cfg.spatial_token_norm {
            Some(ChannelNorm::new(
                cfg.spatial_out_dim,
                vb.pp("spatial_token_norm"),
            )?)
        } else {
            None
        };
        let (track_order, modality_index) = token_tables(cfg, &dev)?;
        Ok(Self {
            cfg: cfg.clone(),
            image_encoders,
            img_patch_pos_embed,
            track_w,
            track_b,
            track_patch_pos_embed,
            modality_embed,
            spatial_token,
            spatial_text,
            spatial,
            spatial_downsample,
            action_cls_token,
            temporal_text,
            proprio_encoders,
            temporal,
            head,
            head_track_norm,
            spatial_token_norm,
            track_order,
            modality_index,
        })
    }

    /// The dimensions this policy was built with.
    pub fn config(&self) -> &PolicyConfig {
        &self.cfg
    }

    /// Checks a step input for a batch of `b` and returns the tracks to use (zeros in
    /// zero-track mode).
    fn check_step(&self, x: &PolicyStepInput, b: usize) -> Result<Vec<Tensor>> {
        let cfg = &self.cfg;
        if x.images.len() != cfg.num_views {
            return Err(count_error("policy images", cfg.num_views, x.images.len()));
        }
        for img in x.images {
            expect_dims("policy image", img, &[b, 3, cfg.image_size, cfg.image_size])?;
        }
        if x.proprio.len() != cfg.proprio_dims.len() {
            return Err(count_error(
                "policy proprio groups",
                cfg.proprio_dims.len(),
                x.proprio.len(),
            ));
        }
        for (p, &d) in x.proprio.iter().zip(&cfg.proprio_dims) {
            expect_dims("policy proprio", p, &[b, d])?;
        }
        expect_dims("policy task", x.task, &[b, cfg.task_dim])?;
        let dev = x.task.device();
        let mut tracks = Vec::with_capacity(cfg.num_views);
        if x.tracks.is_empty() && cfg.zero_tracks {
            for n in cfg.points_per_view() {
                tracks.push(Tensor::zeros((b, cfg.horizon, n, 2), DType::F32, dev)?);
            }
            return Ok(tracks);
        }
        if x.tracks.len() != cfg.num_views {
            return Err(count_error("policy tracks", cfg.num_views, x.tracks.len()));
        }
        for (v, tr) in x.tracks.iter().enumerate() {
            expect_dims(
                "policy tracks",
                tr,
                &[b, cfg.horizon, cfg.points_of_view(v), 2],
            )?;
            tracks.push(if cfg.zero_tracks {
                tr.zeros_like()?
            } else {
                tr.clone()
            });
        }
        Ok(tracks)
    }

    /// Spatial part of one step: (B, tokens_per_step, temporal_width) temporal tokens without
    /// the position encoding, plus the flattened tracks for the head (B, sum T*N_v*2).
    fn encode_step(
        &self,
        x: &PolicyStepInput,
        tracks: &[Tensor],
        train: bool,
    ) -> Result<(Tensor, Tensor)> {
        let _span = tracing::trace_span!("policy_spatial").entered();
        let cfg = &self.cfg;
        let b = x.task.dim(0)?;
        let w = cfg.spatial_width;
        let tw = cfg.temporal_width;

        let mut img_tokens = Vec::with_capacity(cfg.num_views);
        for (enc, img) in self.image_encoders.iter().zip(x.images) {
            img_tokens.push(enc.forward(img, train)?);
        }
        let img_tokens = Tensor::cat(&img_tokens, 1)?.broadcast_add(&self.img_patch_pos_embed)?;

        // Track tokens, view-major, then reordered point-major.
        let t = cfg.horizon;
        let unshared = w - cfg.shared_point_dims;
        let mut per_view: Vec<Tensor> = Vec::with_capacity(cfg.num_views);
        for (v, tr) in tracks.iter().enumerate() {
            let n = tr.dim(2)?;
            let inp = tr
                .permute((0, 2, 3, 1))?
                .contiguous()?
                .reshape((b * n, 2 * t))?;
            let tok = inp
                .matmul(&self.track_w.t()?)?
                .broadcast_add(&self.track_b.i(v)?)?
                .reshape((b, n, w))?;
            let pos = self.track_patch_pos_embed.i((.., v..v + 1, ..))?;
            let head = tok.narrow(2, 0, unshared)?.broadcast_add(&pos)?;
            let tail = if v == 0 || cfg.shared_point_dims == 0 {
                tok.narrow(2, unshared, cfg.shared_point_dims)?
            } else {
                shared_from_view0(&per_view[0], &tok, unshared, cfg.shared_point_dims)?
            };
            per_view.push(Tensor::cat(&[&head, &tail], 2)?);
        }
        let track_tokens = Tensor::cat(&per_view, 1)?.index_select(&self.track_order, 1)?;

        let mut parts = vec![img_tokens, track_tokens];
        if let Some(text) = &self.spatial_text {
            parts.push(text.forward(x.task)?.unsqueeze(1)?);
        }
        let body = Tensor::cat(&parts, 1)?;
        let modality = self.modality_embed.index_select(&self.modality_index, 1)?;
        let body = body.broadcast_add(&modality)?;
        let cls = self.spatial_token.broadcast_as((b, 1, w))?;
        let seq = Tensor::cat(&[&cls, &body], 1)?;
        let out = self.spatial.forward(&seq, None, train)?;
        let spatial = self.spatial_downsample.forward(&out.i((.., 0, ..))?)?;
        let spatial = match &self.spatial_token_norm {
            Some(norm) if train => norm.forward_train(&spatial, false)?,
            Some(norm) => norm.forward_eval(&spatial)?,
            None => spatial,
        }
        .unsqueeze(1)?;

        let mut tokens = vec![self.action_cls_token.broadcast_as((b, 1, tw))?];
        if let Some(text) = &self.temporal_text {
            tokens.push(text.forward(x.task)?.unsqueeze(1)?);
        }
        tokens.push(spatial);
        for (enc, p) in self.proprio_encoders.iter().zip(x.proprio) {
            tokens.push(enc.forward(p)?.unsqueeze(1)?);
        }
        let tokens = Tensor::cat(&tokens, 1)?;
        Ok((tokens, self.head_tracks(tracks, b)?))
    }

    /// The head's track input (B, head_track_dim) from the per-view (B, T, N_v, 2) tracks: as
    /// they are, or with `head_plan` their displacement from the first step (per point, or
    /// per group of `head_plan_groups`).
    fn head_tracks(&self, tracks: &[Tensor], b: usize) -> Result<Tensor> {
        if self.cfg.head_plan && !self.cfg.head_plan_groups.is_empty() {
            return self.plan_summary(tracks, b);
        }
        let flat: Vec<Tensor> = tracks
            .iter()
            .map(|tr| {
                if self.cfg.head_plan {
                    tr.broadcast_sub(&tr.narrow(1, 0, 1)?)?.reshape((b, ()))
                } else {
                    tr.reshape((b, ()))
                }
            })
            .collect::<candle_core::Result<_>>()?;
        Ok(Tensor::cat(&flat, 1)?)
    }

    /// The temporal transformer's input tokens of one step in inference mode (B,
    /// tokens_per_step, tw), before the position encoding: the action CLS, the text token
    /// (BC), the spatial token, one per proprio group. For diagnosis (the scale of the spatial
    /// token against its change with the images: samtm-train's example
    /// `spatial_token_scale`).
    pub fn step_tokens(&self, x: &PolicyStepInput) -> Result<Tensor> {
        let tracks = self.check_step(x, x.task.dim(0)?)?;
        Ok(self.encode_step(x, &tracks, false)?.0)
    }

    /// Index of the spatial token in [`TrackPolicy::step_tokens`].
    pub fn spatial_token_index(&self) -> usize {
        1 + usize::from(self.cfg.language_token)
    }

    /// Temporal transformer over (B, S, tokens_per_step, tw); returns the action-CLS outputs of
    /// every step (B, S, tw).
    fn temporal(&self, steps: &Tensor, train: bool) -> Result<Tensor> {
        let _span = tracing::trace_span!("policy_temporal").entered();
        let (b, s, per, tw) = steps.dims4()?;
        let positions: Vec<f32> = (0..s).map(|i| i as f32).collect();
        let pos = Tensor::from_vec(
            sincos_1d(&positions, tw, 10.0),
            (1, s, 1, tw),
            steps.device(),
        )?;
        let x = steps.broadcast_add(&pos)?.reshape((b, s * per, tw))?;
        let mask = if s > 1 {
            Some(block_causal_mask(s, per, steps.device())?)
        } else {
            None
        };
        let y = self.temporal.forward(&x, mask.as_ref(), train)?;
        Ok(y.reshape((b, s, per, tw))?.i((.., .., 0, ..))?)
    }

    /// Per group of `head_plan_groups` (B, 3T): the group's mean displacement from the first
    /// step (T x 2) and the change of its spread (T), all groups side by side; with
    /// `head_plan_steps` only those T steps, with `head_plan_read_groups` only those groups.
    fn plan_summary(&self, tracks: &[Tensor], b: usize) -> Result<Tensor> {
        let t = self.cfg.plan_steps_read();
        let steps: Vec<u32> = self.cfg.head_plan_steps.iter().map(|&i| i as u32).collect();
        let mut parts = Vec::with_capacity(2 * self.cfg.head_plan_groups.len());
        let read = &self.cfg.head_plan_read_groups;
        // `check_step` has checked the tracks' shapes against the views' point counts.
        for (g, (v, start, size)) in self.cfg.plan_group_spans().into_iter().enumerate() {
            if !read.is_empty() && !read.contains(&g) {
                continue;
            }
            let tr = &tracks[v];
            let pos = tr.narrow(2, start, size)?; // (B, T, n, 2)
            let centroid = pos.mean_keepdim(2)?; // (B, T, 1, 2)
            let moved = centroid.broadcast_sub(&centroid.narrow(1, 0, 1)?)?;
            let spread = pos
                .broadcast_sub(&centroid)?
                .sqr()?
                .sum(3)?
                .mean(2)?
                .sqrt()?; // (B, T)
            let spread = spread.broadcast_sub(&spread.narrow(1, 0, 1)?)?;
            let (moved, spread) = if steps.is_empty() {
                (moved, spread)
            } else {
                let ix = Tensor::new(steps.as_slice(), tr.device())?;
                (moved.index_select(&ix, 1)?, spread.index_select(&ix, 1)?)
            };
            parts.push(moved.reshape((b, t * 2))?);
            parts.push(spread);
        }
        if self.cfg.head_plan_relative {
            parts.extend(self.plan_relative(tracks, b)?);
        }
        Ok(Tensor::cat(&parts, 1)?)
    }

    /// `head_plan_relative`: per group after the first of its view, (B, 2), the centroid of
    /// its points now (the tracks' first step) less the centroid of the view's first group.
    fn plan_relative(&self, tracks: &[Tensor], b: usize) -> Result<Vec<Tensor>> {
        let mut parts = Vec::new();
        let mut first: Option<(usize, Tensor)> = None;
        for (v, start, size) in self.cfg.plan_group_spans() {
            let centroid = tracks[v]
                .narrow(1, 0, 1)?
                .narrow(2, start, size)?
                .mean(2)?
                .reshape((b, 2))?;
            match &first {
                Some((view, reference)) if *view == v => parts.push(centroid.sub(reference)?),
                _ => first = Some((v, centroid)),
            }
        }
        Ok(parts)
    }

    /// Head: (R, tw) CLS outputs (none with `head_plan`), (R, head_track_dim) tracks and, with
    /// `head_proprio`, the (R, 2P) proprio features -> (R, k, A).
    fn head(
        &self,
        cls: Option<&Tensor>,
        tracks_flat: &Tensor,
        proprio: Option<&Tensor>,
        train: bool,
    ) -> Result<Tensor> {
        let r = tracks_flat.dim(0)?;
        let normed;
        let tracks_flat = match &self.head_track_norm {
            Some(norm) => {
                normed = if train {
                    norm.forward_train(tracks_flat, false)?
                } else {
                    norm.forward_eval(tracks_flat)?
                };
                &normed
            }
            None => tracks_flat,
        };
        let noisy;
        let tracks_flat = if train && self.cfg.head_plan_noise > 0.0 {
            let noise = Tensor::randn(
                0f32,
                self.cfg.head_plan_noise,
                tracks_flat.dims(),
                tracks_flat.device(),
            )?;
            noisy = tracks_flat.add(&noise)?;
            &noisy
        } else {
            tracks_flat
        };
        let plan_proprio;
        let proprio = match proprio {
            Some(p) if self.cfg.head_plan => {
                let hidden = self.cfg.plan_hidden_position_dims();
                plan_proprio = p.narrow(1, hidden, self.cfg.head_proprio_width())?;
                Some(&plan_proprio)
            }
            other => other,
        };
        let mut parts: Vec<&Tensor> = Vec::with_capacity(3);
        parts.extend(cls);
        parts.push(tracks_flat);
        parts.extend(proprio);
        let x = Tensor::cat(&parts, 1)?;
        let mut x = x;
        for (i, layer) in self.head.iter().enumerate() {
            x = layer.forward(&x)?;
            if i + 1 < self.head.len() {
                x = x.relu()?;
            }
        }
        Ok(x.reshape((r, self.cfg.chunk, self.cfg.action_dim))?)
    }

    /// Step-wise inference for a batch of B sessions, each with its own history (any lengths).
    ///
    /// The spatial part runs once for the whole batch; the temporal part runs once per group of
    /// sessions whose history (after appending this step, truncated to the window) has the
    /// same length. `histories` (one per session, in batch order) are updated only when the
    /// call succeeds. Returns the action chunks (B, k, A) in the policy's own (normalised)
    /// units, unclamped: a clamp belongs to the action space, after de-normalisation
    /// (`ActionSpace::clamp`), never to normalised units.
    pub fn step(&self, x: &PolicyStepInput, histories: &mut [PolicyHistory]) -> Result<Tensor> {
        let b = x.task.dim(0)?;
        if histories.len() != b {
            return Err(count_error("policy histories", b, histories.len()));
        }
        let tracks = self.check_step(x, b)?;
        let (tokens, tracks_flat) = self.serving_step_parts(x, &tracks, b)?;
        // (B, P) proprio now, for the head and the next step's change.
        let proprio_now = self.proprio_now(x)?;
        let updated = self.pushed_histories(histories, &tokens, proprio_now.as_ref())?;
        let proprio_features = match &proprio_now {
            // A session's first step has no change: its previous proprio is itself.
            Some(now) => {
                let prev = histories
                    .iter()
                    .enumerate()
                    .map(|(i, h)| match h.last_proprio() {
                        Some(p) => Ok(p.clone()),
                        None => now.i(i),
                    })
                    .collect::<std::result::Result<Vec<_>, _>>()?;
                let prev = Tensor::stack(&prev, 0)?;
                expect_dims("policy history proprio", &prev, now.dims())?;
                Some(head_proprio_features(now, &prev)?)
            }
            None => None,
        };
        // A plan head reads no CLS output: the temporal part is skipped.
        let cls = if self.cfg.head_plan {
            None
        } else {
            Some(self.temporal_cls(&updated, b)?)
        };
        let actions = self.head(cls.as_ref(), &tracks_flat, proprio_features.as_ref(), false)?;
        for (h, u) in histories.iter_mut().zip(updated) {
            *h = u;
        }
        Ok(actions)
    }

    /// A served step's history tokens (B, tokens_per_step, tw) and the head's track input. A
    /// plan head reads neither the images nor the history's tokens: its tokens are zeros (the
    /// history keeps the proprio it does read) and the image encoders and the spatial
    /// transformer are skipped, as in training.
    fn serving_step_parts(
        &self,
        x: &PolicyStepInput,
        tracks: &[Tensor],
        b: usize,
    ) -> Result<(Tensor, Tensor)> {
        if self.cfg.head_plan {
            let shape = (b, self.cfg.tokens_per_step(), self.cfg.temporal_width);
            let tokens = Tensor::zeros(shape, DType::F32, x.task.device())?;
            return Ok((tokens, self.head_tracks(tracks, b)?));
        }
        self.encode_step(x, tracks, false)
    }

    /// The temporal transformer's newest action-CLS output of every session (B, tw), run once
    /// per group of histories of the same length.
    fn temporal_cls(&self, updated: &[PolicyHistory], b: usize) -> Result<Tensor> {
        let mut groups: BTreeMap<usize, Vec<usize>> = BTreeMap::new();
        for (i, h) in updated.iter().enumerate() {
            groups.entry(h.len()).or_default().push(i);
        }
        let mut cls_rows: Vec<Option<Tensor>> = vec![None; b];
        for members in groups.values() {
            let stacked = members
                .iter()
                .map(|&i| updated[i].stacked())
                .collect::<Result<Vec<_>>>()?;
            let stacked = Tensor::stack(&stacked, 0)?;
            let cls = self.temporal(&stacked, false)?;
            let s = cls.dim(1)?;
            let last = cls.i((.., s - 1, ..))?;
            for (row, &i) in members.iter().enumerate() {
                cls_rows[i] = Some(last.i(row)?);
            }
        }
        let cls_rows: Vec<Tensor> = cls_rows.into_iter().flatten().collect();
        Ok(Tensor::stack(&cls_rows, 0)?)
    }

    /// Adds this step's frame to every session's history without the temporal part or the
    /// head, for a step between queries whose frame a later query's window holds: serving
    /// then feeds the policy consecutive frames, as training does, whatever the query period.
    /// `histories` are updated only when the call succeeds.
    pub fn observe(&self, x: &PolicyStepInput, histories: &mut [PolicyHistory]) -> Result<()> {
        let b = x.task.dim(0)?;
        if histories.len() != b {
            return Err(count_error("policy histories", b, histories.len()));
        }
        let tracks = self.check_step(x, b)?;
        let (tokens, _) = self.serving_step_parts(x, &tracks, b)?;
        let proprio_now = self.proprio_now(x)?;
        let updated = self.pushed_histories(histories, &tokens, proprio_now.as_ref())?;
        for (h, u) in histories.iter_mut().zip(updated) {
            *h = u;
        }
        Ok(())
    }

    /// (B, P) prepared proprio of this step, kept for the head's change (`head_proprio` only).
    fn proprio_now(&self, x: &PolicyStepInput) -> Result<Option<Tensor>> {
        if self.cfg.head_proprio {
            Ok(Some(Tensor::cat(x.proprio, 1)?))
        } else {
            Ok(None)
        }
    }

    /// Every session's history with this step's tokens (B, per, tw) appended, truncated to
    /// the window; the inputs are left as they were.
    fn pushed_histories(
        &self,
        histories: &[PolicyHistory],
        tokens: &Tensor,
        proprio_now: Option<&Tensor>,
    ) -> Result<Vec<PolicyHistory>> {
        let per = self.cfg.tokens_per_step();
        let tw = self.cfg.temporal_width;
        let mut updated: Vec<PolicyHistory> = Vec::with_capacity(histories.len());
        for (i, h) in histories.iter().enumerate() {
            if let Some(shape) = h.token_shape() {
                if shape != [per, tw] {
                    return Err(ModelError::BadInput {
                        name: "policy history",
                        expected: format!("steps of shape [{per}, {tw}]"),
                        found: shape.to_vec(),
                    });
                }
            }
            let now = proprio_now.map(|p| p.i(i)).transpose()?;
            updated.push(h.pushed(tokens.i(i)?, now, self.cfg.window));
        }
        Ok(updated)
    }

    /// Training-style forward over W steps at once with the block-causal mask. Returns the
    /// chunks of every step (B, W, k, A). W must be <= the window.
    pub fn forward_window(&self, x: &PolicyWindowInput, train: bool) -> Result<Tensor> {
        let cfg = &self.cfg;
        let (b, w) = match x.images.first() {
            Some(img) => (img.dim(0)?, img.dim(1)?),
            None => return Err(count_error("policy images", cfg.num_views, 0)),
        };
        if w == 0 || w > cfg.window {
            return Err(ModelError::BadInput {
                name: "policy window",
                expected: format!("1..={} steps", cfg.window),
                found: x.images[0].dims().to_vec(),
            });
        }
        let flat = |t: &Tensor| -> Result<Tensor> {
            let dims = t.dims();
            if dims.len() < 2 || dims[0] != b || dims[1] != w {
                return Err(ModelError::BadInput {
                    name: "policy window input",
                    expected: format!("leading dims [{b}, {w}]"),
                    found: dims.to_vec(),
                });
            }
            let mut rest = vec![b * w];
            rest.extend_from_slice(&dims[2..]);
            Ok(t.reshape(rest)?)
        };
        let images = x.images.iter().map(flat).collect::<Result<Vec<_>>>()?;
        let tracks = x.tracks.iter().map(flat).collect::<Result<Vec<_>>>()?;
        let proprio = x.proprio.iter().map(flat).collect::<Result<Vec<_>>>()?;
        expect_dims("policy task", x.task, &[b, cfg.task_dim])?;
        let task = x
            .task
            .unsqueeze(1)?
            .broadcast_as((b, w, cfg.task_dim))?
            .reshape((b * w, cfg.task_dim))?;
        let step = PolicyStepInput {
            images: &images,
            tracks: &tracks,
            proprio: &proprio,
            task: &task,
        };
        let tracks = self.check_step(&step, b * w)?;
        // A plan head reads neither the images nor the history: the spatial and temporal
        // parts are skipped (their weights get no gradient).
        let (cls, tracks_flat) = if cfg.head_plan {
            (None, self.head_tracks(&tracks, b * w)?)
        } else {
            let (tokens, tracks_flat) = self.encode_step(&step, &tracks, train)?;
            let per = cfg.tokens_per_step();
            let tokens = tokens.reshape((b, w, per, cfg.temporal_width))?;
            let cls = self
                .temporal(&tokens, train)?
                .reshape((b * w, cfg.temporal_width))?;
            (Some(cls), tracks_flat)
        };
        let proprio_features = if cfg.head_proprio {
            Some(self.window_proprio_features(x, &proprio, b, w)?)
        } else {
            None
        };
        let out = self.head(cls.as_ref(), &tracks_flat, proprio_features.as_ref(), train)?;
        Ok(out.reshape((b, w, cfg.chunk, cfg.action_dim))?)
    }

    /// The head's proprio features of every window step (B*W, 2P): each step's proprio and its
    /// change since the step before (`x.prev_proprio` for the first). `proprio` holds the
    /// window's groups already flattened to (B*W, d_g).
    fn window_proprio_features(
        &self,
        x: &PolicyWindowInput,
        proprio: &[Tensor],
        b: usize,
        w: usize,
    ) -> Result<Tensor> {
        let cfg = &self.cfg;
        if x.prev_proprio.len() != cfg.proprio_dims.len() {
            return Err(count_error(
                "policy prev_proprio groups (head_proprio)",
                cfg.proprio_dims.len(),
                x.prev_proprio.len(),
            ));
        }
        for (p, &d) in x.prev_proprio.iter().zip(&cfg.proprio_dims) {
            expect_dims("policy prev_proprio", p, &[b, d])?;
        }
        let pd = cfg.proprio_dim();
        let now = Tensor::cat(proprio, 1)?.reshape((b, w, pd))?;
        let first = Tensor::cat(x.prev_proprio, 1)?.unsqueeze(1)?;
        let prev = if w > 1 {
            Tensor::cat(&[&first, &now.narrow(1, 0, w - 1)?], 1)?
        } else {
            first
        };
        head_proprio_features(&now.reshape((b * w, pd))?, &prev.reshape((b * w, pd))?)
    }
}

/// (R, P) proprio now and before -> (R, 2P): [now, (now - before) x HEAD_VELOCITY_SCALE].
fn head_proprio_features(now: &Tensor, prev: &Tensor) -> Result<Tensor> {
    let change = ((now - prev)? * HEAD_VELOCITY_SCALE)?;
    Ok(Tensor::cat(&[now, &change], 1)?)
}

/// Overwrites the shared channels of `tok` (view v > 0) with those of view 0 for the points
/// both views have.
fn shared_from_view0(
    view0: &Tensor,
    tok: &Tensor,
    unshared: usize,
    shared: usize,
) -> Result<Tensor> {
    let n0 = view0.dim(1)?;
    let n = tok.dim(1)?;
    let common = n0.min(n);
    let from0 = view0.narrow(1, 0, common)?.narrow(2, unshared, shared)?;
    if common == n {
        return Ok(from0);
    }
    let own = tok
        .narrow(1, common, n - common)?
        .narrow(2, unshared, shared)?;
    Ok(Tensor::cat(&[&from0, &own], 1)?)
}

/// Point-major order of the track tokens and the modality index of every token after the
/// spatial token: image tokens of view v -> v; track tokens in V contiguous blocks -> V + j;
/// text token -> 2V.
fn token_tables(cfg: &PolicyConfig, dev: &Device) -> Result<(Tensor, Tensor)> {
    let counts = cfg.points_per_view();
    let offsets: Vec<usize> = counts
        .iter()
        .scan(0, |acc, &n| {
            let o = *acc;
            *acc += n;
            Some(o)
        })
        .collect();
    let max_n = counts.iter().copied().max().unwrap_or(0);
    let mut order = Vec::new();
    for p in 0..max_n {
        for (v, &n) in counts.iter().enumerate() {
            if p < n {
                order.push((offsets[v] + p) as u32);
            }
        }
    }
    let v = cfg.num_views;
    let total = order.len();
    let mut modality = Vec::new();
    for view in 0..v {
        modality.extend(std::iter::repeat_n(view as u32, cfg.patches_per_view()));
    }
    for i in 0..total {
        modality.push((v + i * v / total) as u32);
    }
    if cfg.language_token {
        modality.push((2 * v) as u32);
    }
    let order = Tensor::from_vec(order, total, dev)?;
    let len = modality.len();
    let modality = Tensor::from_vec(modality, len, dev)?;
    Ok((order, modality))
}

fn count_error(name: &'static str, expected: usize, found: usize) -> ModelError {
    ModelError::BadInput {
        name,
        expected: format!("{expected} tensors"),
        found: vec![found],
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::checkpoint::{Checkpoint, CheckpointConfig};
    use crate::presets::{Preset, Variant};

    /// With `spatial_token_norm` the spatial token of a training batch is standardised per
    /// feature (the BatchNorm's weight 1 and bias 0 at init): whatever offset the spatial
    /// transformer adds, the temporal transformer sees only the batch's variation.
    #[test]
    fn spatial_token_norm_standardises_the_spatial_token_over_the_batch() {
        let mut cfg = CheckpointConfig::for_preset(Preset::SamtmSmall, Variant::Samtm);
        cfg.policy.spatial_token_norm = true;
        let ck = Checkpoint::init_with_config(cfg, 3, &Device::Cpu).expect("init");
        let p = &ck.policy;
        let c = p.config().clone();
        let (images, tracks, proprio, task) = random_step(&c, 6);
        let x = PolicyStepInput {
            images: &images,
            tracks: &tracks,
            proprio: &proprio,
            task: &task,
        };
        let (tokens, _) = p.encode_step(&x, &tracks, true).expect("encode");
        let spatial = tokens
            .i((.., p.spatial_token_index(), ..))
            .expect("spatial");
        let mean = spatial.mean(0).expect("mean");
        let var = spatial
            .broadcast_sub(&mean)
            .and_then(|d| d.sqr())
            .and_then(|d| d.mean(0))
            .expect("var");
        let max_mean = mean.abs().and_then(|m| m.max(0)).expect("max");
        let (lo, hi) = (
            var.min(0).expect("min").to_scalar::<f32>().expect("lo"),
            var.max(0).expect("max").to_scalar::<f32>().expect("hi"),
        );
        assert!(
            max_mean.to_scalar::<f32>().expect("m") < 1e-4,
            "batch mean {max_mean}"
        );
        assert!(lo > 0.95 && hi < 1.0001, "batch variance in [{lo}, {hi}]");
        // Inference reads the running statistics the training call updated, not the batch's.
        let eval = p.step_tokens(&x).expect("eval");
        let eval_spatial = eval.i((.., p.spatial_token_index(), ..)).expect("spatial");
        let diff = (&eval_spatial - &spatial)
            .and_then(|d| d.abs())
            .and_then(|d| d.max_keepdim(0))
            .and_then(|d| d.max(1))
            .expect("diff")
            .to_vec1::<f32>()
            .expect("v")[0];
        assert!(diff > 1e-3, "eval mode used the batch statistics ({diff})");
    }
    /// Random step inputs for `c` (B = `b`): images, tracks, proprio, task.
    fn random_step(c: &PolicyConfig, b: usize) -> (Vec<Tensor>, Vec<Tensor>, Vec<Tensor>, Tensor) {
        let dev = Device::Cpu;
        let images = (0..c.num_views)
            .map(|_| {
                Tensor::rand(0f32, 255f32, (b, 3, c.image_size, c.image_size), &dev).expect("img")
            })
            .collect();
        let tracks = (0..c.num_views)
            .map(|v| {
                Tensor::rand(0f32, 1f32, (b, c.horizon, c.points_of_view(v), 2), &dev)
                    .expect("tracks")
            })
            .collect();
        let proprio = c
            .proprio_dims
            .iter()
            .map(|&d| Tensor::randn(0f32, 1f32, (b, d), &dev).expect("proprio"))
            .collect();
        let task = Tensor::zeros((b, c.task_dim), DType::F32, &dev).expect("task");
        (images, tracks, proprio, task)
    }

    fn max_abs_diff(a: &Tensor, b: &Tensor) -> f32 {
        (a - b)
            .and_then(|d| d.abs())
            .and_then(|d| d.flatten_all())
            .and_then(|d| d.max(0))
            .and_then(|d| d.to_scalar::<f32>())
            .expect("diff")
    }

    /// A plan head reads what the tracks say about the motion and nothing that locates the
    /// scene: its actions do not change with the images, with a shift of every track (the
    /// same displacement) or with the TCP position, and do change with the displacement and
    /// the orientation. The training path (which skips the images) gives the serving path's
    /// actions.
    #[test]
    fn plan_head_reads_the_motion_not_the_scene() {
        check_plan_head(Vec::new(), false);
    }

    /// The same with the per-group summary (SAMTM's quotas on the external view, the grid on
    /// the wrist view).
    #[test]
    fn grouped_plan_head_reads_the_motion_not_the_scene() {
        check_plan_head(vec![16, 8, 8, 32], false);
    }

    /// With `head_plan_height` the TCP's height is read and its x, y still are not.
    #[test]
    fn plan_head_with_height_reads_z_not_x_y() {
        check_plan_head(vec![16, 8, 8, 32], true);
    }

    /// A linear head's actions are affine in its inputs (here the proprio of a session's
    /// first step, whose change is zero): equal steps of the proprio give equal steps of the
    /// actions. The MLP head does not pass the same check, so the check sees the difference.
    /// Its weights sit under `policy_head.net.linear`.
    #[test]
    fn linear_head_is_affine_in_its_inputs() {
        let second_difference = |linear: bool| -> f32 {
            let ck = plan_head_checkpoint(|p| p.head_linear = linear);
            let p = &ck.policy;
            let c = p.config().clone();
            let (images, tracks, proprio, task) = random_step(&c, 2);
            let act = |k: f64| -> Tensor {
                let moved: Vec<Tensor> = proprio
                    .iter()
                    .map(|t| (t + 0.5 * k).expect("move"))
                    .collect();
                let x = PolicyStepInput {
                    images: &images,
                    tracks: &tracks,
                    proprio: &moved,
                    task: &task,
                };
                let mut h = vec![PolicyHistory::new(); 2];
                p.step(&x, &mut h).expect("step")
            };
            let (a0, a1, a2) = (act(0.0), act(1.0), act(2.0));
            let d = ((&a2 - &a1).expect("d") - (&a1 - &a0).expect("d")).expect("d");
            max_abs_diff(&d, &d.zeros_like().expect("zeros"))
        };
        assert!(second_difference(true) < 1e-4);
        assert!(second_difference(false) > 1e-4);
        let ck = plan_head_checkpoint(|p| p.head_linear = true);
        let keys: Vec<String> = ck.policy_tensors().keys().cloned().collect();
        assert!(keys.iter().any(|k| k == "policy_head.net.linear.weight"));
        assert!(!keys.iter().any(|k| k.starts_with("policy_head.net.0")));
    }

    /// With `head_plan_without_change` the actions do not depend on the step before (the
    /// proprio change is not read); without it they do.
    #[test]
    fn plan_head_without_change_ignores_the_step_before() {
        let change_matters = |without: bool| -> bool {
            let ck = plan_head_checkpoint(|p| p.head_plan_without_change = without);
            let p = &ck.policy;
            let (images, tracks, proprio, task) = random_step(p.config(), 2);
            let unsq = |v: &[Tensor]| -> Vec<Tensor> {
                v.iter()
                    .map(|t| t.unsqueeze(1).expect("unsqueeze"))
                    .collect()
            };
            let run = |prev: &[Tensor]| -> Tensor {
                let window = PolicyWindowInput {
                    images: &unsq(&images),
                    tracks: &unsq(&tracks),
                    proprio: &unsq(&proprio),
                    prev_proprio: prev,
                    task: &task,
                };
                p.forward_window(&window, false).expect("window")
            };
            let moved: Vec<Tensor> = proprio.iter().map(|t| (t + 0.3).expect("move")).collect();
            max_abs_diff(&run(&proprio), &run(&moved)) > 1e-4
        };
        assert!(!change_matters(true));
        assert!(change_matters(false));
    }

    #[test]
    fn plan_noise_moves_training_outputs_only() {
        let quiet_cfg = |p: &mut PolicyConfig| {
            p.head_track_norm = true;
            p.head_plan_without_change = true;
            p.dropout = 0.0;
            p.drop_path = 0.0;
        };
        let quiet = plan_head_checkpoint(quiet_cfg);
        let noisy = plan_head_checkpoint(|p| {
            quiet_cfg(p);
            p.head_plan_noise = 0.5;
        });
        let (images, tracks, proprio, task) = random_step(quiet.policy.config(), 4);
        let unsq = |v: &[Tensor]| -> Vec<Tensor> {
            v.iter()
                .map(|t| t.unsqueeze(1).expect("unsqueeze"))
                .collect()
        };
        let (step_images, step_tracks, step_proprio) =
            (unsq(&images), unsq(&tracks), unsq(&proprio));
        let window = PolicyWindowInput {
            images: &step_images,
            tracks: &step_tracks,
            proprio: &step_proprio,
            prev_proprio: &proprio,
            task: &task,
        };
        let run = |ck: &Checkpoint, train| ck.policy.forward_window(&window, train).expect("run");
        // Same weights (same init seed): only the noise tells the two apart.
        assert!(max_abs_diff(&run(&quiet, false), &run(&noisy, false)) < 1e-6);
        assert!(max_abs_diff(&run(&quiet, true), &run(&quiet, true)) < 1e-6);
        assert!(max_abs_diff(&run(&noisy, true), &run(&noisy, true)) > 1e-3);
    }

    #[test]
    fn plan_noise_needs_a_standardised_plan_head() {
        let mut cfg = CheckpointConfig::for_preset(Preset::SamtmSmall, Variant::Samtm);
        cfg.policy.head_plan_noise = 0.5;
        assert!(cfg.policy.validate().is_err());
        cfg.policy.head_proprio = true;
        cfg.policy.head_plan = true;
        cfg.policy.head_track_norm = true;
        assert!(cfg.policy.validate().is_ok());
        cfg.policy.head_plan_noise = f32::NAN;
        assert!(cfg.policy.validate().is_err());
    }

    /// `head_plan_steps` keeps exactly those steps' columns of the full plan summary (each
    /// group's mean displacement and spread change), and the head is built for the narrower
    /// input; steps out of order, step 0 or past the horizon are refused.
    #[test]
    fn plan_steps_select_the_summary_columns() {
        let groups = vec![16, 8, 8, 32];
        let full = plan_head_checkpoint(|p| p.head_plan_groups = groups.clone());
        let picked = [3usize, 7];
        let sel = plan_head_checkpoint(|p| {
            p.head_plan_groups = groups.clone();
            p.head_plan_steps = picked.to_vec();
        });
        let c = full.policy.config().clone();
        assert_eq!(
            sel.policy.config().head_input_dim() + 4 * 3 * 14,
            c.head_input_dim()
        );
        let b = 2;
        let (_, tracks, _, _) = random_step(&c, b);
        let all = full.policy.head_tracks(&tracks, b).expect("full");
        let some = sel.policy.head_tracks(&tracks, b).expect("selected");
        let (all, some) = (
            all.to_vec2::<f32>().expect("a"),
            some.to_vec2::<f32>().expect("s"),
        );
        let t = c.horizon;
        for (row_all, row_some) in all.iter().zip(&some) {
            let mut expected = Vec::new();
            for g in 0..groups.len() {
                let base = g * 3 * t;
                for &s in &picked {
                    expected.extend_from_slice(&row_all[base + 2 * s..base + 2 * s + 2]);
                }
                for &s in &picked {
                    expected.push(row_all[base + 2 * t + s]);
                }
            }
            assert_eq!(row_some, &expected);
        }
        let mut cfg = c.clone();
        for bad in [vec![7, 3], vec![0, 3], vec![3, t], vec![3, 3]] {
            cfg.head_plan_steps = bad;
            assert!(cfg.validate().is_err(), "{:?}", cfg.head_plan_steps);
        }
        cfg.head_plan_steps = vec![3, 7];
        cfg.head_plan_groups.clear();
        assert!(cfg.validate().is_err());
    }

    /// `head_plan_read_groups` keeps exactly those groups' columns of the full plan summary,
    /// the head is built for the narrower input, and indices out of order or past the groups
    /// are refused.
    #[test]
    fn read_groups_select_the_summary_columns() {
        let groups = vec![16, 8, 8, 32];
        let full = plan_head_checkpoint(|p| p.head_plan_groups = groups.clone());
        let picked = [0usize, 3];
        let sel = plan_head_checkpoint(|p| {
            p.head_plan_groups = groups.clone();
            p.head_plan_read_groups = picked.to_vec();
        });
        let c = full.policy.config().clone();
        let t = c.horizon;
        assert_eq!(
            sel.policy.config().head_input_dim() + 2 * 3 * t,
            c.head_input_dim()
        );
        let b = 2;
        let (_, tracks, _, _) = random_step(&c, b);
        let all = full.policy.head_tracks(&tracks, b).expect("full");
        let some = sel.policy.head_tracks(&tracks, b).expect("selected");
        let (all, some) = (
            all.to_vec2::<f32>().expect("a"),
            some.to_vec2::<f32>().expect("s"),
        );
        for (row_all, row_some) in all.iter().zip(&some) {
            let mut expected = Vec::new();
            for &g in &picked {
                expected.extend_from_slice(&row_all[g * 3 * t..(g + 1) * 3 * t]);
            }
            assert_eq!(row_some, &expected);
        }
        let mut cfg = c.clone();
        for bad in [vec![3, 0], vec![0, 4], vec![1, 1]] {
            cfg.head_plan_read_groups = bad;
            assert!(cfg.validate().is_err(), "{:?}", cfg.head_plan_read_groups);
        }
        cfg.head_plan_read_groups = vec![0];
        cfg.head_plan_groups.clear();
        assert!(cfg.validate().is_err());
    }

    /// `head_plan_relative` appends, per group after its view's first, the offset of the
    /// group's centroid now from the first group's (here the tool's and the cube's from the
    /// gripper's on the external view; the wrist grid adds none). A group moved as a whole
    /// over the horizon then changes the actions, which the displacement summary alone does
    /// not see; a shift of a whole view changes neither.
    #[test]
    fn relative_plan_reads_where_the_groups_lie() {
        let groups = vec![16, 8, 8, 32];
        let make = |relative: bool| {
            plan_head_checkpoint(|p| {
                p.head_track_norm = true;
                p.head_plan_groups = groups.clone();
                p.head_plan_relative = relative;
            })
        };
        let (plain, relative) = (make(false), make(true));
        let c = relative.policy.config().clone();
        assert_eq!(
            c.head_input_dim(),
            plain.policy.config().head_input_dim() + 4
        );
        let b = 2;
        let (images, tracks, proprio, task) = random_step(&c, b);
        let with = relative.policy.head_tracks(&tracks, b).expect("relative");
        let without = plain.policy.head_tracks(&tracks, b).expect("plain");
        let (with, without) = (
            with.to_vec2::<f32>().expect("w"),
            without.to_vec2::<f32>().expect("p"),
        );
        let ext: Vec<Vec<Vec<Vec<f32>>>> = (0..b)
            .map(|i| {
                let t = tracks[0].i(i).expect("row");
                (0..c.horizon)
                    .map(|s| t.i(s).expect("step").to_vec2::<f32>().expect("pts"))
                    .collect()
            })
            .collect();
        let centroid = |i: usize, range: std::ops::Range<usize>, d: usize| -> f32 {
            let n = range.len() as f32;
            range.map(|p| ext[i][0][p][d]).sum::<f32>() / n
        };
        for i in 0..b {
            let n = without[i].len();
            assert_eq!(&with[i][..n], &without[i][..]);
            let mut expected = Vec::new();
            for range in [16..24, 24..32] {
                for d in 0..2 {
                    expected.push(centroid(i, range.clone(), d) - centroid(i, 0..16, d));
                }
            }
            for (got, want) in with[i][n..].iter().zip(&expected) {
                assert!((got - want).abs() < 1e-5, "{got} vs {want}");
            }
        }
        let act = |ck: &Checkpoint, tracks: &[Tensor]| -> Tensor {
            let x = PolicyStepInput {
                images: &images,
                tracks,
                proprio: &proprio,
                task: &task,
            };
            let mut h = vec![PolicyHistory::new(); b];
            ck.policy.step(&x, &mut h).expect("step")
        };
        // The tool's points moved by 0.1 in x at every step of the horizon.
        let shift = Tensor::from_vec(
            (0..c.points_of_view(0))
                .flat_map(|p| [if (16..24).contains(&p) { 0.1f32 } else { 0.0 }, 0.0])
                .collect::<Vec<_>>(),
            (1, 1, c.points_of_view(0), 2),
            &Device::Cpu,
        )
        .expect("shift");
        let tool_moved = vec![
            tracks[0].broadcast_add(&shift).expect("moved"),
            tracks[1].clone(),
        ];
        let view_moved: Vec<Tensor> = tracks.iter().map(|t| (t + 0.2).expect("v")).collect();
        for (ck, sees_the_tool) in [(&plain, false), (&relative, true)] {
            let base = act(ck, &tracks);
            assert_eq!(
                max_abs_diff(&base, &act(ck, &tool_moved)) > 1e-4,
                sees_the_tool
            );
            assert!(max_abs_diff(&base, &act(ck, &view_moved)) < 1e-4);
        }
        let mut cfg = c.clone();
        cfg.head_plan_groups.clear();
        assert!(cfg.validate().is_err());
    }

    /// A samtm-small SAMTM checkpoint with a plan head, changed further by `set`.
    fn plan_head_checkpoint(set: impl FnOnce(&mut PolicyConfig)) -> Checkpoint {
        let mut cfg = CheckpointConfig::for_preset(Preset::SamtmSmall, Variant::Samtm);
        cfg.policy.head_proprio = true;
        cfg.policy.head_plan = true;
        set(&mut cfg.policy);
        Checkpoint::init_with_config(cfg, 5, &Device::Cpu).expect("init")
    }

    fn check_plan_head(groups: Vec<usize>, height: bool) {
        let ck = plan_head_checkpoint(|p| {
            p.head_track_norm = true;
            p.head_plan_groups = groups;
            p.head_plan_height = height;
        });
        let p = &ck.policy;
        let c = p.config().clone();
        let b = 3;
        let (images, tracks, proprio, task) = random_step(&c, b);
        let act = |images: &[Tensor], tracks: &[Tensor], proprio: &[Tensor]| -> Tensor {
            let x = PolicyStepInput {
                images,
                tracks,
                proprio,
                task: &task,
            };
            let mut h = vec![PolicyHistory::new(); b];
            p.step(&x, &mut h).expect("step")
        };
        let base = act(&images, &tracks, &proprio);
        let (other_images, _, _, _) = random_step(&c, b);
        assert!(max_abs_diff(&base, &act(&other_images, &tracks, &proprio)) < 1e-5);
        let shifted: Vec<Tensor> = tracks.iter().map(|t| (t + 0.2).expect("shift")).collect();
        assert!(max_abs_diff(&base, &act(&images, &shifted, &proprio)) < 1e-4);
        let offset = |dims: std::ops::Range<usize>| -> Vec<Tensor> {
            let mut g0 = proprio[0].to_vec2::<f32>().expect("p");
            for row in &mut g0 {
                for v in &mut row[dims.clone()] {
                    *v += 0.7;
                }
            }
            let mut out = proprio.clone();
            out[0] = Tensor::new(g0, &Device::Cpu).expect("p0");
            out
        };
        let moved_tcp = offset(0..2);
        assert!(max_abs_diff(&base, &act(&images, &tracks, &moved_tcp)) < 1e-5);
        let raised_tcp = offset(2..3);
        let height_read = max_abs_diff(&base, &act(&images, &tracks, &raised_tcp)) > 1e-4;
        assert_eq!(height_read, height);
        let turned = offset(3..5);
        assert!(max_abs_diff(&base, &act(&images, &tracks, &turned)) > 1e-4);
        let scaled: Vec<Tensor> = tracks.iter().map(|t| (t * 1.5).expect("scale")).collect();
        assert!(max_abs_diff(&base, &act(&images, &scaled, &proprio)) > 1e-4);

        // The training path over a window of one step, the step before = the step itself
        // (an episode start), gives the serving path's first chunk.
        let unsq = |v: &[Tensor]| -> Vec<Tensor> {
            v.iter()
                .map(|t| t.unsqueeze(1).expect("unsqueeze"))
                .collect()
        };
        let window = PolicyWindowInput {
            images: &unsq(&images),
            tracks: &unsq(&tracks),
            proprio: &unsq(&proprio),
            prev_proprio: &proprio,
            task: &task,
        };
        let trained = p.forward_window(&window, false).expect("window");
        let trained = trained.squeeze(1).expect("squeeze");
        assert!(max_abs_diff(&base, &trained) < 1e-5);
    }

    #[test]
    fn plan_head_is_refused_for_bc_and_without_head_proprio() {
        let mut cfg = CheckpointConfig::for_preset(Preset::SamtmSmall, Variant::Bc);
        cfg.policy.head_proprio = true;
        cfg.policy.head_plan = true;
        assert!(cfg.policy.validate().is_err(), "BC has no plan");
        let mut cfg = CheckpointConfig::for_preset(Preset::SamtmSmall, Variant::Samtm);
        cfg.policy.head_plan = true;
        assert!(
            cfg.policy.validate().is_err(),
            "the plan head needs head_proprio"
        );
        cfg.policy.head_proprio = true;
        assert!(cfg.policy.validate().is_ok());
        cfg.policy.head_plan_groups = vec![16, 8, 8, 32];
        assert!(cfg.policy.validate().is_ok());
        assert_eq!(cfg.policy.head_track_dim(), 4 * 3 * cfg.policy.horizon);
        cfg.policy.head_plan_groups = vec![16, 24, 24];
        assert!(cfg.policy.validate().is_err(), "a group spans two views");
        cfg.policy.head_plan_groups = vec![16, 8, 8, 16];
        assert!(cfg.policy.validate().is_err(), "points left out");
    }
}
