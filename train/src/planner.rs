//! Planner training (Eq. 1, the ATM loss): `track_weight` x track MSE + `recon_weight` x patch
//! reconstruction MSE, on samples (episode, step, view) with sampled query points.

use std::ops::Range;
use std::path::{Path, PathBuf};

use candle_core::{Device, Tensor};
use candle_nn::VarMap;
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use samtm_models::{
    save_safetensors, varmap_tensors, CheckpointConfig, TrackPlanner, PLANNER_FILE,
};
use samtm_sampler::SamplingConfig;
use serde::{Deserialize, Serialize};

use crate::augment::{AugmentConfig, SampleAugment};
use crate::episodes::EpisodeSet;
use crate::error::TrainError;
use crate::image_ops::{push_chw, rgb_to_f32};
use crate::queries::{query_seed, Queries, QueryBuilder};
use crate::split::split_episodes;
use crate::train_loop::{self, BatchLoss, LoopConfig, RunOptions, RunSummary, Task, ValLoss};

/// Everything a planner run needs (stored in the snapshot, so `--resume` continues the same run).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct PlannerArgs {
    /// Folder of episode files.
    pub data: PathBuf,
    /// Use only the first N episodes (by file name).
    pub max_episodes: Option<usize>,
    /// The checkpoint config to train for (dimensions, views, sampling).
    pub config: CheckpointConfig,
    pub batch: usize,
    /// Different query samplings drawn per image (the repetition index of the seed).
    pub samplings_per_image: u32,
    pub val_fraction: f64,
    pub max_val_samples: usize,
    pub augment: AugmentConfig,
    pub track_weight: f64,
    pub recon_weight: f64,
    /// Largest query-to-tracked-point distance for a supervised point (pixels).
    pub max_match_px: f32,
    /// Start from this planner folder's weights (fine-tuning) instead of a seeded init.
    #[serde(default)]
    pub init: Option<PathBuf>,
    /// Training-loss weight per mask class (quota name, factor) on the mask-sampled views,
    /// e.g. the gripper's points, which a plan-head policy reads most (validation figures
    /// stay unweighted). Empty: every point weighs the same, as in ATM.
    #[serde(default)]
    pub class_weights: Vec<(String, f32)>,
    pub train: LoopConfig,
}

impl PlannerArgs {
    /// ATM's loss weights, augmentation and clip; the caller sets the data and the loop.
    pub fn new(data: PathBuf, config: CheckpointConfig, train: LoopConfig) -> Self {
        Self {
            data,
            max_episodes: None,
            config,
            batch: 32,
            samplings_per_image: 4,
            val_fraction: 0.1,
            max_val_samples: 256,
            augment: AugmentConfig::default(),
            track_weight: 10.0,
            recon_weight: 1.0,
            max_match_px: 3.0,
            init: None,
            class_weights: Vec::new(),
            train,
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct Sample {
    episode: u32,
    t: u32,
    view: u8,
}

/// One assembled batch, host side.
#[derive(Debug, Default)]
struct HostBatch {
    images: Vec<f32>,
    points: Vec<f32>,
    tracks: Vec<f32>,
    weights: Vec<f32>,
    /// Per sample: its view; per point: its class label (0 = grid).
    views: Vec<u8>,
    labels: Vec<u8>,
    len: usize,
}

struct PlannerTask {
    args: PlannerArgs,
    set: EpisodeSet,
    train: Vec<Sample>,
    val: Vec<Sample>,
    planner: TrackPlanner,
    varmap: VarMap,
    queries: QueryBuilder,
    /// Loss factor per class label on mask-sampled views (`class_weights`; empty: none).
    label_weights: Vec<(u8, f32)>,
    /// Per view: whether its points come from masks (the class weights apply there only).
    mask_views: Vec<bool>,
    device: Device,
    // scratch
    rgb: Vec<f32>,
    q: Queries,
}

impl std::fmt::Debug for PlannerTask {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("PlannerTask")
            .field("train_samples", &self.train.len())
            .field("val_samples", &self.val.len())
            .finish()
    }
}

/// Final figures of a planner run.
#[derive(Debug, Clone)]
pub struct PlannerReport {
    pub run: RunSummary,
    /// Validation track MSE (normalised coordinates) and the "points stand still" baseline on
    /// the same samples.
    pub val_track_mse: Option<f64>,
    pub val_still_mse: Option<f64>,
    pub val_recon_mse: Option<f64>,
}

/// At most `max` samples of `episodes`, evenly strided over all their steps (validation).
fn spread_samples(set: &EpisodeSet, episodes: &[usize], max: usize) -> Vec<Sample> {
    if episodes.is_empty() {
        return Vec::new();
    }
    let total = samples_of(set, episodes, 1).len();
    let mut out = samples_of(set, episodes, total.div_ceil(max.max(1)));
    out.truncate(max);
    out
}

fn samples_of(set: &EpisodeSet, episodes: &[usize], stride: usize) -> Vec<Sample> {
    let mut out = Vec::new();
    for &e in episodes {
        let ep = &set.episodes[e];
        for t in (0..ep.num_steps()).step_by(stride.max(1)) {
            for v in 0..ep.num_views() {
                out.push(Sample {
                    episode: e as u32,
                    t: t as u32,
                    view: v as u8,
                });
            }
        }
    }
    out
}

impl PlannerTask {
    fn new(args: PlannerArgs, device: Device) -> Result<Self, TrainError> {
        let set = EpisodeSet::open_dir(&args.data, args.max_episodes)?;
        check_views(&args.config, &set)?;
        check_sampling(&args.config, &set)?;
        let split = split_episodes(set.len(), args.val_fraction, args.train.seed);
        let train = samples_of(&set, &split.train, 1);
        let val = spread_samples(&set, &split.val, args.max_val_samples);
        if train.is_empty() {
            return Err(TrainError::Config("no training samples".into()));
        }
        tracing::info!(
            episodes = set.len(),
            train_episodes = split.train.len(),
            val_episodes = split.val.len(),
            train_samples = train.len(),
            val_samples = val.len(),
            "planner data"
        );
        let cfg = args.config.planner.clone();
        let (varmap, planner) = crate::model_init::seeded_varmap(args.train.seed, &device, |vb| {
            TrackPlanner::new(&cfg, vb)
        })?;
        if let Some(init) = &args.init {
            // Same dimensions required: every variable must be in the file with its shape.
            let mut vm = varmap.clone();
            vm.load(init.join(PLANNER_FILE))?;
            tracing::info!(init = %init.display(), "planner initialised from a checkpoint");
        }
        let mut queries = QueryBuilder::new(args.config.sampling.clone())?;
        queries.max_match_px = args.max_match_px;
        let label_weights = label_weights(&args.config.sampling, &args.class_weights)?;
        let mask_views = args
            .config
            .views
            .iter()
            .map(|v| !args.config.sampling.uses_grid(v.role))
            .collect();
        Ok(Self {
            args,
            set,
            train,
            val,
            planner,
            varmap,
            queries,
            label_weights,
            mask_views,
            device,
            rgb: Vec::new(),
            q: Queries::default(),
        })
    }

    /// Appends one sample (image, queries, ground truth) to `batch`, augmented when `aug`.
    fn push_sample(
        &mut self,
        s: Sample,
        repetition: u32,
        aug: &SampleAugment,
        batch: &mut HostBatch,
    ) -> Result<(), TrainError> {
        let size = self.args.config.planner.image_size;
        let horizon = self.args.config.planner.horizon;
        let ep = &self.set.episodes[s.episode as usize];
        let view = ep.view(usize::from(s.view)).ok_or_else(|| {
            TrainError::Config(format!("{}: no view {}", ep.path().display(), s.view))
        })?;
        let t = s.t as usize;
        let rgb = view
            .rgb(t)
            .ok_or_else(|| TrainError::Config(format!("{}: no step {t}", ep.path().display())))?;
        rgb_to_f32(rgb, view.height(), view.width(), size, size, &mut self.rgb);
        let seed = query_seed(
            self.args.train.seed,
            s.episode as usize,
            t,
            usize::from(s.view),
            repetition,
        );
        self.queries.sample(&view, t, seed, &mut self.q)?;
        let track_start = batch.tracks.len();
        self.queries.ground_truth(
            &view,
            t,
            &self.q,
            horizon,
            &mut batch.tracks,
            &mut batch.weights,
        )?;
        aug.apply_image(0, &mut self.rgb, size, size);
        let points_start = batch.points.len();
        batch.points.extend_from_slice(&self.q.xy);
        batch.labels.extend_from_slice(&self.q.labels);
        batch.views.push(s.view);
        // Points are normalised, so the shift in pixels of the network image applies as is.
        aug.apply_points(0, &mut batch.points[points_start..], size, size);
        aug.apply_points(0, &mut batch.tracks[track_start..], size, size);
        push_chw(&self.rgb, size, size, &mut batch.images);
        batch.len += 1;
        Ok(())
    }

    /// Rows `rows` of a host batch as tensors.
    fn tensors(&self, b: &HostBatch, rows: Range<usize>) -> Result<[Tensor; 5], TrainError> {
        let c = &self.args.config.planner;
        let n = self.queries.points_per_view();
        let d = &self.device;
        let len = rows.len();
        let per = |each: usize| rows.start * each..rows.end * each;
        let px = 3 * c.image_size * c.image_size;
        let image =
            Tensor::from_slice(&b.images[per(px)], (len, 3, c.image_size, c.image_size), d)?;
        let points = Tensor::from_slice(&b.points[per(n * 2)], (len, n, 2), d)?;
        let tracks =
            Tensor::from_slice(&b.tracks[per(c.horizon * n * 2)], (len, c.horizon, n, 2), d)?;
        let weights = Tensor::from_slice(&b.weights[per(n)], (len, 1, n, 1), d)?;
        let task = Tensor::zeros((len, c.task_dim), candle_core::DType::F32, d)?;
        Ok([image, points, tracks, weights, task])
    }

    /// Weighted MSE over (B, T, N, 2) with per-point weights (B, 1, N, 1).
    fn track_mse(pred: &Tensor, target: &Tensor, weights: &Tensor) -> Result<Tensor, TrainError> {
        let (_, t, _, _) = pred.dims4()?;
        let weight_sum = f64::from(weights.sum_all()?.to_scalar::<f32>()?);
        Self::track_se(pred, target, weights, weight_sum * (2 * t) as f64)
    }

    /// The weighted squared error over (B, T, N, 2) divided by `denom` (clamped to 1e-6).
    fn track_se(
        pred: &Tensor,
        target: &Tensor,
        weights: &Tensor,
        denom: f64,
    ) -> Result<Tensor, TrainError> {
        let se = (pred - target)?.sqr()?.broadcast_mul(weights)?.sum_all()?;
        Ok((se / denom.max(1e-6))?)
    }
}

/// `class_weights` (quota name, factor) as (label, factor), each name one of the sampling's
/// quotas and each factor finite and >= 0.
fn label_weights(
    sampling: &SamplingConfig,
    class_weights: &[(String, f32)],
) -> Result<Vec<(u8, f32)>, TrainError> {
    class_weights
        .iter()
        .map(|(name, w)| {
            let quota = sampling.quotas.iter().find(|q| &q.name == name).ok_or_else(|| {
                let known: Vec<&str> = sampling.quotas.iter().map(|q| q.name.as_str()).collect();
                TrainError::Config(format!(
                    "class weight for {name:?}: the sampling has no such class (its classes: {known:?})"
                ))
            })?;
            if !w.is_finite() || *w < 0.0 {
                return Err(TrainError::Config(format!(
                    "class weight for {name:?} must be finite and >= 0, got {w}"
                )));
            }
            Ok((quota.label, *w))
        })
        .collect()
}

/// Multiplies the point weight of each mask-view point of a weighted class by its class's
/// factor (grid views, where a label only says what the grid point lies on, unchanged).
fn apply_class_weights(batch: &mut HostBatch, label_weights: &[(u8, f32)], mask_views: &[bool]) {
    if label_weights.is_empty() {
        return;
    }
    let n = batch.weights.len() / batch.len.max(1);
    for (b, &view) in batch.views.iter().enumerate() {
        if !mask_views.get(usize::from(view)).copied().unwrap_or(false) {
            continue;
        }
        let labels = &batch.labels[b * n..(b + 1) * n];
        for (w_out, label) in batch.weights[b * n..(b + 1) * n].iter_mut().zip(labels) {
            if let Some(&(_, w)) = label_weights.iter().find(|(l, _)| l == label) {
                *w_out *= w;
            }
        }
    }
}

/// The batch's point weights (B, 1, N, 1 flattened), zeroed for points whose ground-truth track
/// stays within `min_travel` (normalised units) of its start over the whole horizon.
fn moving_weights(batch: &HostBatch, horizon: usize, min_travel: f32) -> Vec<f32> {
    let n = batch.weights.len() / batch.len.max(1);
    let mut out = batch.weights.clone();
    for b in 0..batch.len {
        let track = |t: usize, p: usize| {
            let i = ((b * horizon + t) * n + p) * 2;
            (batch.tracks[i], batch.tracks[i + 1])
        };
        for p in 0..n {
            let (x0, y0) = track(0, p);
            let travel = (1..horizon)
                .map(|t| {
                    let (x, y) = track(t, p);
                    (x - x0).abs().max((y - y0).abs())
                })
                .fold(0f32, f32::max);
            if travel <= min_travel {
                out[b * n + p] = 0.0;
            }
        }
    }
    out
}

/// Error of a group's mean displacement from its first step (what a plan-summary policy head
/// reads), per (view, class label) of the query points, beside the "no motion" baseline.
#[derive(Debug, Default)]
struct GroupDisplacement {
    /// (view, label) -> its sums.
    sums: std::collections::BTreeMap<(u8, u8), GroupSums>,
}

/// Per image axis (x, y) the squared error and the squared true displacement, and the samples.
type GroupSums = ([f64; 2], [f64; 2], usize);

impl GroupDisplacement {
    /// `pred` is the batch's (B, T, N, 2) prediction, flattened like `batch.tracks`.
    fn add(&mut self, batch: &HostBatch, pred: &[f32], horizon: usize) {
        let n = batch.weights.len() / batch.len.max(1);
        for b in 0..batch.len {
            let labels = &batch.labels[b * n..(b + 1) * n];
            let mut seen: Vec<u8> = labels.to_vec();
            seen.sort_unstable();
            seen.dedup();
            for label in seen {
                let members: Vec<usize> = (0..n)
                    .filter(|&p| labels[p] == label && batch.weights[b * n + p] > 0.0)
                    .collect();
                if members.is_empty() {
                    continue;
                }
                let k = members.len() as f64;
                let mean = |v: &[f32], t: usize, c: usize| -> f64 {
                    members
                        .iter()
                        .map(|&p| {
                            let at = |t: usize| f64::from(v[((b * horizon + t) * n + p) * 2 + c]);
                            at(t) - at(0)
                        })
                        .sum::<f64>()
                        / k
                };
                let (mut se, mut zero) = ([0f64; 2], [0f64; 2]);
                for t in 0..horizon {
                    for c in 0..2 {
                        let truth = mean(&batch.tracks, t, c);
                        se[c] += (mean(pred, t, c) - truth).powi(2);
                        zero[c] += truth.powi(2);
                    }
                }
                let e = self.sums.entry((batch.views[b], label)).or_default();
                let denom = horizon as f64;
                for c in 0..2 {
                    e.0[c] += se[c] / denom;
                    e.1[c] += zero[c] / denom;
                }
                e.2 += 1;
            }
        }
    }

    fn parts(&self, name: impl Fn(u8, u8) -> String) -> Vec<(String, f64)> {
        let mut out = Vec::new();
        for (&(view, label), &(se, zero, count)) in &self.sums {
            // Both axes averaged, and each image axis on its own (x to the right, y down).
            let c = count.max(1) as f64;
            let group = name(view, label);
            out.push((
                format!("group_displacement_mse:{group}"),
                (se[0] + se[1]) / (2.0 * c),
            ));
            out.push((
                format!("group_no_motion_displacement_mse:{group}"),
                (zero[0] + zero[1]) / (2.0 * c),
            ));
            for (axis, a) in [("x", 0), ("y", 1)] {
                out.push((format!("group_displacement_mse_{axis}:{group}"), se[a] / c));
                out.push((
                    format!("group_no_motion_displacement_mse_{axis}:{group}"),
                    zero[a] / c,
                ));
            }
        }
        out
    }
}

impl PlannerTask {
    /// "view/class" for a validation group (the grid's label is 0).
    fn group_name(&self, view: u8, label: u8) -> String {
        let cfg = &self.args.config;
        let view_name = cfg
            .views
            .get(usize::from(view))
            .map_or_else(|| format!("view{view}"), |v| v.name.clone());
        let class = if label == 0 {
            "grid".to_string()
        } else {
            cfg.sampling
                .quota_name(label)
                .map_or_else(|| format!("label{label}"), str::to_string)
        };
        format!("{view_name}/{class}")
    }
}

impl Task for PlannerTask {
    type Batch = HostBatch;

    fn kind(&self) -> &'static str {
        "planner"
    }

    fn draw_batch(&mut self, rng: &mut ChaCha8Rng) -> Result<HostBatch, TrainError> {
        let _span = tracing::debug_span!("planner_batch").entered();
        let mut batch = HostBatch::default();
        for _ in 0..self.args.batch {
            let s = self.train[rng.random_range(0..self.train.len())];
            let rep = rng.random_range(0..self.args.samplings_per_image.max(1));
            let aug = SampleAugment::sample(rng, &self.args.augment, 1);
            self.push_sample(s, rep, &aug, &mut batch)?;
        }
        apply_class_weights(&mut batch, &self.label_weights, &self.mask_views);
        Ok(batch)
    }

    fn batch_rows(&self, batch: &HostBatch) -> usize {
        batch.len
    }

    fn shard_loss(&self, batch: &HostBatch, rows: Range<usize>) -> Result<BatchLoss, TrainError> {
        let _span = tracing::debug_span!("planner_shard").entered();
        let share = rows.len() as f64 / batch.len.max(1) as f64;
        let samples = rows.len();
        let [image, points, tracks, weights, task] = self.tensors(batch, rows)?;
        let out = self.planner.forward(&image, &points, &task, true, true)?;
        // The whole batch's denominators: the shards' losses add up to the batch's loss.
        let weight_sum: f64 = batch.weights.iter().map(|&w| f64::from(w)).sum();
        let horizon = self.args.config.planner.horizon;
        let track = Self::track_se(
            &out.tracks,
            &tracks,
            &weights,
            weight_sum * (2 * horizon) as f64,
        )?;
        let recon = match &out.recon {
            Some(r) => {
                ((r - self.planner.target_patches(&image)?)?
                    .sqr()?
                    .mean_all()?
                    * share)?
            }
            None => Tensor::new(0f32, &self.device)?,
        };
        let loss = ((&track * self.args.track_weight)? + (&recon * self.args.recon_weight)?)?;
        Ok(BatchLoss {
            parts: vec![
                (
                    "track",
                    f64::from(track.to_scalar::<f32>()?) * self.args.track_weight,
                ),
                (
                    "recon",
                    f64::from(recon.to_scalar::<f32>()?) * self.args.recon_weight,
                ),
            ],
            loss,
            samples,
        })
    }

    fn validate(&mut self) -> Result<Option<ValLoss>, TrainError> {
        if self.val.is_empty() {
            return Ok(None);
        }
        let _span = tracing::debug_span!("planner_validate").entered();
        let (mut track, mut still, mut recon, mut n) = (0f64, 0f64, 0f64, 0usize);
        // The same two errors on the moving points only (ground truth travels > 2 px over the
        // horizon): most points of a scene stand still, which flatters "points stand still".
        let (mut moving, mut moving_still, mut moving_w) = (0f64, 0f64, 0f64);
        // What a plan-head policy reads: the displacement from the track's first step (the
        // start's own error cancels), on the moving points. Its "no motion" baseline is
        // `moving_still_track_mse`: a true track starts exactly at its query point.
        let (mut moving_disp, mut start) = (0f64, 0f64);
        let mut groups = GroupDisplacement::default();
        let val = self.val.clone();
        let none = SampleAugment::none(1);
        for chunk in val.chunks(self.args.batch.max(1)) {
            let mut batch = HostBatch::default();
            for &s in chunk {
                self.push_sample(s, 0, &none, &mut batch)?;
            }
            let [image, points, tracks, weights, task] = self.tensors(&batch, 0..batch.len)?;
            let out = self.planner.forward(&image, &points, &task, false, true)?;
            let k = chunk.len() as f64;
            track +=
                k * f64::from(Self::track_mse(&out.tracks, &tracks, &weights)?.to_scalar::<f32>()?);
            let horizon = self.args.config.planner.horizon;
            let still_pred = points.unsqueeze(1)?.repeat((1, horizon, 1, 1))?;
            still +=
                k * f64::from(Self::track_mse(&still_pred, &tracks, &weights)?.to_scalar::<f32>()?);
            let size = self.args.config.planner.image_size as f32;
            let mw = moving_weights(&batch, horizon, 2.0 / size);
            let w_sum: f64 = mw.iter().map(|w| f64::from(*w)).sum();
            if w_sum > 0.0 {
                let mwt = Tensor::from_slice(&mw, weights.dims(), &self.device)?;
                moving += w_sum
                    * f64::from(Self::track_mse(&out.tracks, &tracks, &mwt)?.to_scalar::<f32>()?);
                moving_still += w_sum
                    * f64::from(Self::track_mse(&still_pred, &tracks, &mwt)?.to_scalar::<f32>()?);
                moving_w += w_sum;
                let disp = |t: &Tensor| -> candle_core::Result<Tensor> {
                    t.broadcast_sub(&t.narrow(1, 0, 1)?)
                };
                moving_disp += w_sum
                    * f64::from(
                        Self::track_mse(&disp(&out.tracks)?, &disp(&tracks)?, &mwt)?
                            .to_scalar::<f32>()?,
                    );
            }
            start += k * f64::from(
                Self::track_mse(
                    &out.tracks.narrow(1, 0, 1)?,
                    &tracks.narrow(1, 0, 1)?,
                    &weights,
                )?
                .to_scalar::<f32>()?,
            );
            let pred = out.tracks.flatten_all()?.to_vec1::<f32>()?;
            groups.add(&batch, &pred, horizon);
            if let Some(r) = &out.recon {
                let e = (r - self.planner.target_patches(&image)?)?
                    .sqr()?
                    .mean_all()?;
                recon += k * f64::from(e.to_scalar::<f32>()?);
            }
            n += chunk.len();
        }
        let n = n.max(1) as f64;
        let (track, still, recon) = (track / n, still / n, recon / n);
        let group_parts = groups.parts(|view, label| self.group_name(view, label));
        Ok(Some(ValLoss {
            loss: self.args.track_weight * track + self.args.recon_weight * recon,
            parts: [
                ("track_mse".into(), track),
                ("recon_mse".into(), recon),
                ("still_track_mse".into(), still),
                ("moving_track_mse".into(), moving / moving_w.max(1e-12)),
                (
                    "moving_still_track_mse".into(),
                    moving_still / moving_w.max(1e-12),
                ),
                ("start_track_mse".into(), start / n),
                (
                    "moving_displacement_mse".into(),
                    moving_disp / moving_w.max(1e-12),
                ),
            ]
            .into_iter()
            .chain(group_parts)
            .collect(),
        }))
    }

    fn export(&self, out: &Path) -> Result<(), TrainError> {
        std::fs::create_dir_all(out).map_err(|source| TrainError::Io {
            path: out.to_path_buf(),
            source,
        })?;
        let tensors = varmap_tensors(&self.varmap, Some(self.planner.buffers()));
        save_safetensors(&tensors, &out.join(PLANNER_FILE))?;
        self.args.config.write(out)?;
        Ok(())
    }
}

/// The checkpoint's views must be the episodes' views (names and roles, in order).
pub(crate) fn check_views(config: &CheckpointConfig, set: &EpisodeSet) -> Result<(), TrainError> {
    let ours: Vec<_> = config.views.iter().map(|v| (&v.name, v.role)).collect();
    let theirs: Vec<_> = set.views.iter().map(|v| (&v.name, v.role)).collect();
    if ours != theirs {
        return Err(TrainError::Config(format!(
            "checkpoint views {ours:?} differ from the episodes' views {theirs:?}"
        )));
    }
    Ok(())
}

/// Every quota label must exist in the episodes' class table.
pub(crate) fn check_sampling(
    config: &CheckpointConfig,
    set: &EpisodeSet,
) -> Result<(), TrainError> {
    let meta = set.episodes[0].meta();
    for q in &config.sampling.quotas {
        if meta.class(q.label).is_none() {
            return Err(TrainError::Config(format!(
                "sampling quota {:?} uses label {}, which {} does not define (classes: {:?})",
                q.name,
                q.label,
                set.episodes[0].path().display(),
                meta.classes
            )));
        }
    }
    Ok(())
}

/// Trains (or resumes) a planner; writes `config.json`, `planner.safetensors`, `loss.png`
/// and the training snapshots into `out`.
pub fn train_planner(
    args: PlannerArgs,
    out: &Path,
    opts: RunOptions,
) -> Result<PlannerReport, TrainError> {
    let _span = tracing::info_span!("train_planner", out = %out.display()).entered();
    let mut args = crate::resume::resumed_args(out, "planner", args, opts.resume)?;
    args.train = opts.extended(args.train)?;
    args.config.validate()?;
    let device = Device::Cpu;
    let mut task = PlannerTask::new(args.clone(), device)?;
    let varmap = task.varmap.clone();
    let run = train_loop::run_task(&mut task, &varmap, &args.train, &args, out, opts)?;
    Ok(PlannerReport {
        val_track_mse: run.final_val_part("track_mse"),
        val_still_mse: run.final_val_part("still_track_mse"),
        val_recon_mse: run.final_val_part("recon_mse"),
        run,
    })
}

/// Scores a trained planner folder on the validation samples of the run that trained it (its
/// stored arguments: the same split, sampling and seeds), without training: what
/// [`PlannerTask::validate`] reports at the end of a run. `data` replaces the stored data folder
/// (the episodes moved); the split needs the same episode files. `episodes` scores these
/// episode indices (file-name order) instead of the run's validation split, e.g. the policies'
/// few action-labelled demos, which the planner may have trained on.
pub fn score_planner(
    dir: &Path,
    data: Option<PathBuf>,
    episodes: Option<std::ops::Range<usize>>,
) -> Result<ValLoss, TrainError> {
    let _span = tracing::info_span!("score_planner", dir = %dir.display()).entered();
    let mut args: PlannerArgs = crate::resume::stored_args(dir, "planner")?.ok_or_else(|| {
        TrainError::Config(format!(
            "{} has no training snapshot (training/latest): its validation split is unknown",
            dir.display()
        ))
    })?;
    if let Some(data) = data {
        args.data = data;
    }
    // The exported weights, not the stored run's initialisation.
    args.config = CheckpointConfig::read(dir)?;
    args.init = Some(dir.to_path_buf());
    let max_samples = args.max_val_samples;
    let mut task = PlannerTask::new(args, Device::Cpu)?;
    if let Some(range) = episodes {
        if range.is_empty() || range.end > task.set.len() {
            return Err(TrainError::Config(format!(
                "episodes {range:?}: the folder has {} episodes",
                task.set.len()
            )));
        }
        let chosen: Vec<usize> = range.collect();
        task.val = spread_samples(&task.set, &chosen, max_samples);
    }
    task.validate()?.ok_or_else(|| {
        TrainError::Config(format!(
            "{}: the run has no validation episodes",
            dir.display()
        ))
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The metric is about a group's mean motion: two gripper points whose errors cancel give a
    /// perfect group, a point without ground truth (weight 0) is left out, and the baseline is the
    /// true mean displacement's square.
    #[test]
    fn group_displacement_scores_the_mean_motion_of_each_class() {
        // One sample, horizon 2, points: gripper (1), gripper (1), grid (0), gripper without
        // ground truth; layout (B, T, N, 2).
        let at0 = [0.5f32, 0.5, 0.3, 0.3, 0.7, 0.7, 0.1, 0.1];
        let truth_t1 = [0.6f32, 0.5, 0.4, 0.3, 0.7, 0.7, 0.1, 0.1];
        let pred_t1 = [0.7f32, 0.5, 0.3, 0.3, 0.7, 0.7, 0.9, 0.9];
        let batch = HostBatch {
            tracks: [at0, truth_t1].concat(),
            weights: vec![1.0, 1.0, 1.0, 0.0],
            views: vec![0],
            labels: vec![1, 1, 0, 1],
            len: 1,
            ..HostBatch::default()
        };
        let mut groups = GroupDisplacement::default();
        groups.add(&batch, &[at0, pred_t1].concat(), 2);
        let parts: std::collections::HashMap<_, _> = groups
            .parts(|view, label| format!("{view}/{label}"))
            .into_iter()
            .collect();
        let get = |k: &str| parts.get(k).copied().unwrap_or(f64::NAN);
        assert!(get("group_displacement_mse:0/1").abs() < 1e-12);
        // The true mean motion: +0.1 in x at t = 1, over 2 steps x 2 coordinates.
        assert!((get("group_no_motion_displacement_mse:0/1") - 0.01 / 4.0).abs() < 1e-9);
        assert_eq!(get("group_no_motion_displacement_mse:0/0"), 0.0);
        // Per image axis: all of the motion is along x.
        assert!((get("group_no_motion_displacement_mse_x:0/1") - 0.01 / 2.0).abs() < 1e-9);
        assert_eq!(get("group_no_motion_displacement_mse_y:0/1"), 0.0);
        // A wrong mean motion is scored.
        let mut wrong = GroupDisplacement::default();
        wrong.add(&batch, &[at0, at0].concat(), 2);
        let parts = wrong.parts(|view, label| format!("{view}/{label}"));
        let mse = parts
            .iter()
            .find(|p| p.0 == "group_displacement_mse:0/1")
            .map(|p| p.1);
        assert!(mse.is_some_and(|m| (m - 0.01 / 4.0).abs() < 1e-9));
    }

    /// A class weight multiplies the weighted class's points on mask views only; a point
    /// without ground truth stays at 0; an unknown class or a negative factor is refused.
    #[test]
    fn class_weights_apply_to_the_named_class_on_mask_views() {
        let sampling = SamplingConfig::pull_cube_tool();
        let lw = label_weights(&sampling, &[("gripper".into(), 4.0)]).expect("weights");
        assert_eq!(lw, vec![(1, 4.0)]);
        // Two samples of 4 points: view 0 (masks), view 1 (the wrist grid).
        let mut batch = HostBatch {
            weights: vec![1.0, 1.0, 0.0, 1.0, 1.0, 1.0, 1.0, 1.0],
            views: vec![0, 1],
            labels: vec![1, 2, 1, 3, 1, 1, 0, 2],
            len: 2,
            ..HostBatch::default()
        };
        apply_class_weights(&mut batch, &lw, &[true, false]);
        assert_eq!(batch.weights, vec![4.0, 1.0, 0.0, 1.0, 1.0, 1.0, 1.0, 1.0]);
        let unknown = label_weights(&sampling, &[("hand".into(), 2.0)]);
        assert!(matches!(unknown, Err(TrainError::Config(m)) if m.contains("gripper")));
        assert!(label_weights(&sampling, &[("cube".into(), -1.0)]).is_err());
    }
}
