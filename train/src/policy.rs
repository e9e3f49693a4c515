//! Policy training (Eq. 2) with the planner frozen: windows of W steps, action chunks of k,
//! MSE on normalised actions. Variants: `samtm` (mask query points), `atm` (grid), `bc`
//! (tracks zeroed).
//!
//! The frozen planner's tracks depend only on the un-augmented frame and the query points, so
//! they are computed once per (episode, step, view) before training (one sampling, repetition
//! 0, as the service samples one set per step) and cached.

use std::ops::Range;
use std::path::{Path, PathBuf};

use candle_core::{DType, Device, IndexOp, Tensor};
use candle_nn::VarMap;
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use samtm_dataset::Episode;
use samtm_models::{
    is_ignorable_atm_key, save_parts, varmap_tensors, CheckpointConfig, Normalization,
    PolicyConfig, PolicyWindowInput, QuaternionSpec, Stats, TensorMap, TrackPlanner, TrackPolicy,
    Variant, WeightFile, PLANNER_FILE, POLICY_FILE,
};
use samtm_sampler::{SamplingConfig, SamplingMode};
use serde::{Deserialize, Serialize};

use crate::augment::{AugmentConfig, SampleAugment};
use crate::episodes::EpisodeSet;
use crate::error::TrainError;
use crate::image_ops::{push_chw, rgb_to_f32};
use crate::queries::{query_seed, Queries, QueryBuilder};
use crate::train_loop::{self, BatchLoss, LoopConfig, RunOptions, RunSummary, Task, ValLoss};

/// Everything a policy run needs (stored in the snapshot for `--resume`).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct PolicyArgs {
    pub data: PathBuf,
    /// The planner checkpoint folder (`config.json` + `planner.safetensors`).
    pub planner: PathBuf,
    pub variant: Variant,
    /// Train on the first D action-labelled episodes only (by file name).
    pub demos: Option<usize>,
    /// Action-labelled episodes after the training ones held out for validation.
    pub val_episodes: usize,
    /// Policy dimensions; `None` takes the checkpoint preset's for the variant.
    pub policy: Option<PolicyConfig>,
    /// Windows per batch.
    pub batch: usize,
    /// Steps per training window (<= policy.window).
    pub window: usize,
    pub augment: AugmentConfig,
    pub max_val_windows: usize,
    /// Smallest standard deviation used for normalisation (constant dimensions).
    pub min_std: f32,
    /// Floor of the action std in the normalisation (`min_std` floors proprio); a larger one
    /// keeps dimensions the demos hardly move (rotation wobble) from dominating the loss.
    #[serde(default = "default_min_std")]
    pub min_action_std: f32,
    /// Proprio groups the policy is not shown (`CheckpointConfig::hidden_proprio_groups`).
    #[serde(default)]
    pub hidden_proprio_groups: Vec<usize>,
    /// Sets `PolicyConfig::head_proprio` (the head reads the proprio and its change).
    #[serde(default)]
    pub head_proprio: bool,
    /// Query-point samplings per frame whose planner tracks are cached (mask sampling only;
    /// a grid is the same every time). Each training step takes one at random, as serving
    /// samples afresh at every step; validation uses the first.
    #[serde(default = "one_sampling")]
    pub track_samplings: usize,
    /// Sets `PolicyConfig::head_track_norm` (a BatchNorm on the head's track input).
    #[serde(default)]
    pub head_track_norm: bool,
    /// Sets `PolicyConfig::spatial_token_norm` (a BatchNorm on the spatial token).
    #[serde(default)]
    pub spatial_token_norm: bool,
    /// Sets `PolicyConfig::head_plan` (the head reads the tracks' displacement, the proprio
    /// change and the proprio without the TCP position; not the images).
    #[serde(default)]
    pub head_plan: bool,
    /// With `head_plan`: the head reads per group of query points (the sampling's class quotas
    /// per mask view, one group per grid view) their mean displacement and spread change.
    #[serde(default)]
    pub head_plan_summary: bool,
    /// Sets `PolicyConfig::head_plan_height` (with `head_plan`, the TCP's height is read).
    #[serde(default)]
    pub head_plan_height: bool,
    /// Sets `PolicyConfig::head_linear` (one linear layer as the head).
    #[serde(default)]
    pub head_linear: bool,
    /// Sets `PolicyConfig::head_plan_without_change` (the plan head skips the proprio change).
    #[serde(default)]
    pub head_plan_without_change: bool,
    /// Sets `PolicyConfig::head_plan_noise` (noise on the head's plan input in training).
    #[serde(default)]
    pub head_plan_noise: f32,
    /// Sets `PolicyConfig::head_plan_steps` (the horizon steps of the plan summary the head
    /// reads; empty: all).
    #[serde(default)]
    pub head_plan_steps: Vec<usize>,
    /// Sets `PolicyConfig::head_plan_read_groups` (the plan summary's groups the head reads;
    /// empty: all).
    #[serde(default)]
    pub head_plan_read_groups: Vec<usize>,
    /// Sets `PolicyConfig::head_plan_relative` (with the plan summary, the head reads where
    /// each mask group lies relative to its view's first group).
    #[serde(default)]
    pub head_plan_relative: bool,
    /// Diagnosis only: train and validate on the ground-truth tracks of the query points
    /// (what a perfect planner would predict) instead of the frozen planner's. Served, the
    /// checkpoint still runs its planner, so its closed-loop figures are not the oracle's.
    #[serde(default)]
    pub oracle_tracks: bool,
    /// The training demos get the ground-truth tracks of their query points, the validation
    /// demos the frozen planner's (as served): the head learns the inverse model from clean
    /// plans and is scored on the planner's.
    #[serde(default)]
    pub oracle_tracks_in_training: bool,
    /// Pseudo-labels: a policy run trained with `oracle_tracks` (an inverse model: the true
    /// tracks' motion -> the action) labels the episodes outside the training and validation
    /// demos, which then train this policy beside the demos (their own actions are never
    /// read). The 250 videos teach the head how the planner's plans look in 250 scenes, with
    /// actions inferred from the 5 demos (findings.md, session 27).
    #[serde(default)]
    pub pseudo_labels: Option<PathBuf>,
    /// With `pseudo_labels`: at most this many episodes are labelled (the first, by file
    /// name, after the training and validation demos); `None`: all of them.
    #[serde(default)]
    pub pseudo_videos: Option<usize>,
    pub train: LoopConfig,
}

fn default_min_std() -> f32 {
    1e-2
}

impl PolicyArgs {
    pub fn new(data: PathBuf, planner: PathBuf, variant: Variant, train: LoopConfig) -> Self {
        Self {
            data,
            planner,
            variant,
            demos: None,
            val_episodes: 2,
            policy: None,
            batch: 16,
            window: 10,
            augment: AugmentConfig::default(),
            max_val_windows: 128,
            min_std: 1e-2,
            min_action_std: 1e-2,
            hidden_proprio_groups: Vec::new(),
            head_proprio: false,
            track_samplings: 1,
            head_track_norm: false,
            spatial_token_norm: false,
            head_plan: false,
            head_plan_summary: false,
            head_plan_height: false,
            head_linear: false,
            head_plan_without_change: false,
            head_plan_noise: 0.0,
            head_plan_steps: Vec::new(),
            head_plan_read_groups: Vec::new(),
            head_plan_relative: false,
            oracle_tracks: false,
            oracle_tracks_in_training: false,
            pseudo_labels: None,
            pseudo_videos: None,
            train,
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct WindowStart {
    /// Index into `PolicyTask::episodes`.
    episode: u32,
    start: u32,
}

/// One used episode and its cached planner tracks, (sampling, step, view) -> T x N x 2.
struct UsedEpisode {
    index: usize,
    steps: usize,
    /// Per view: samplings * steps * T * N * 2 (empty for BC).
    tracks: Vec<Vec<f32>>,
    /// Query-point samplings cached per frame.
    samplings: usize,
    /// Steps x A actions inferred by the inverse model (`pseudo_labels`), read in place of
    /// the episode's own; `None`: the episode's.
    pseudo_actions: Option<Vec<f32>>,
}

struct PolicyTask {
    args: PolicyArgs,
    config: CheckpointConfig,
    set: EpisodeSet,
    episodes: Vec<UsedEpisode>,
    train: Vec<WindowStart>,
    val: Vec<WindowStart>,
    policy: TrackPolicy,
    varmap: VarMap,
    planner_tensors: TensorMap,
    device: Device,
    rgb: Vec<f32>,
    /// Episodes trained on with pseudo-labels, and the labels' error where they are known.
    pseudo_labelled: usize,
    pseudo_label_mse: Option<f64>,
}

/// Final figures of a policy run.
#[derive(Debug, Clone)]
pub struct PolicyReport {
    pub run: RunSummary,
    pub config: CheckpointConfig,
    /// Validation MSE of the normalised actions, and of always predicting the training mean.
    pub val_action_mse: Option<f64>,
    pub val_mean_action_mse: Option<f64>,
    /// Validation action MSE with each window's images taken from another window (half the
    /// validation list away): about `val_action_mse` when the policy ignores its images.
    pub val_swapped_images_mse: Option<f64>,
    /// The same with each window's tracks taken from that other window (track-guided variants
    /// only): about `val_action_mse` when the policy ignores its tracks.
    pub val_swapped_tracks_mse: Option<f64>,
    /// Episodes trained on with pseudo-labels (`pseudo_labels`; 0 without).
    pub pseudo_labelled: usize,
    /// Diagnosis: the pseudo-labels' MSE against the actions those episodes recorded (where
    /// they did), in the inverse model's normalised units.
    pub pseudo_label_mse: Option<f64>,
}

/// Mean and std per dimension of `rows` (each of length `dim`), std floored at `min_std`.
fn stats(rows: impl Iterator<Item = Vec<f32>>, dim: usize, min_std: f32) -> Stats {
    let (mut sum, mut sq, mut n) = (vec![0f64; dim], vec![0f64; dim], 0usize);
    for r in rows {
        for (i, v) in r.iter().enumerate().take(dim) {
            sum[i] += f64::from(*v);
            sq[i] += f64::from(*v) * f64::from(*v);
        }
        n += 1;
    }
    let n = n.max(1) as f64;
    let mean: Vec<f32> = sum.iter().map(|s| (s / n) as f32).collect();
    let std = sq
        .iter()
        .zip(&sum)
        .map(|(q, s)| {
            let var = (q / n - (s / n) * (s / n)).max(0.0);
            (var.sqrt() as f32).max(min_std)
        })
        .collect();
    Stats { mean, std }
}

/// The proprio's TCP quaternion, found by the collector's names (`tcp_qw`, `tcp_qx`, `tcp_qy`,
/// `tcp_qz` in a row), with the Panda's pointing-down pose as the sign reference.
fn quaternion_of(names: &[String]) -> Option<QuaternionSpec> {
    const WXYZ: [&str; 4] = ["tcp_qw", "tcp_qx", "tcp_qy", "tcp_qz"];
    let offset = names
        .windows(4)
        .position(|w| w.iter().zip(WXYZ).all(|(n, want)| n == want))?;
    Some(QuaternionSpec {
        offset,
        ..QuaternionSpec::panda_tcp()
    })
}

/// Proprio of step `t` as the policy sees it before normalisation (quaternion sign
/// canonicalised), or None past the end.
fn canonical_proprio(cfg: &CheckpointConfig, ep: &Episode, t: usize) -> Option<Vec<f32>> {
    let mut row = ep.proprio(t)?.to_vec();
    cfg.canonicalize_proprio(&mut row);
    Some(row)
}

/// The groups of query points a plan summary averages over, in view order: the class quotas
/// on a view sampled from masks, the whole grid on a grid view.
fn plan_groups(cfg: &CheckpointConfig) -> Vec<usize> {
    let s = &cfg.sampling;
    let mut groups = Vec::new();
    for view in &cfg.views {
        if !s.uses_grid(view.role) {
            groups.extend(s.quotas.iter().map(|q| q.count as usize));
        } else {
            groups.push(s.points_per_view as usize);
        }
    }
    groups
}

/// The checkpoint config of the policy run: the planner's config with the variant's policy
/// dimensions and sampling, checked against the data (normalisation is filled in later).
fn resolve_config(
    args: &PolicyArgs,
    planner_cfg: &CheckpointConfig,
    set: &EpisodeSet,
) -> Result<CheckpointConfig, TrainError> {
    let mut cfg = planner_cfg.clone();
    cfg.variant = args.variant;
    // The planner run's config carries policy dimensions too (its preset's, or --dims).
    let mut policy = args
        .policy
        .clone()
        .unwrap_or_else(|| planner_cfg.policy.clone());
    // BC: tracks zeroed and the language token on (as ATM's BC baseline).
    policy.zero_tracks = args.variant == Variant::Bc;
    policy.language_token = args.variant == Variant::Bc;
    policy.head_proprio |= args.head_proprio;
    policy.head_track_norm |= args.head_track_norm;
    policy.spatial_token_norm |= args.spatial_token_norm;
    policy.head_plan |= args.head_plan;
    policy.head_plan_height |= args.head_plan_height;
    policy.head_linear |= args.head_linear;
    policy.head_plan_without_change |= args.head_plan_without_change;
    if args.head_plan_noise > 0.0 {
        policy.head_plan_noise = args.head_plan_noise;
    }
    if !args.head_plan_steps.is_empty() {
        policy.head_plan_steps = args.head_plan_steps.clone();
    }
    if !args.head_plan_read_groups.is_empty() {
        policy.head_plan_read_groups = args.head_plan_read_groups.clone();
    }
    policy.image_size = cfg.planner.image_size;
    policy.horizon = cfg.planner.horizon;
    policy.task_dim = cfg.planner.task_dim;
    policy.num_views = cfg.views.len();
    cfg.sampling = match args.variant {
        Variant::Samtm if planner_cfg.sampling.mode == SamplingMode::Masks => {
            planner_cfg.sampling.clone()
        }
        Variant::Samtm => SamplingConfig::pull_cube_tool(),
        Variant::Atm | Variant::Bc => SamplingConfig::atm_grid(),
    };
    policy.num_points = cfg.sampling.points_per_view as usize;
    if args.head_plan_summary {
        policy.head_plan_groups = plan_groups(&cfg);
    }
    policy.head_plan_relative |= args.head_plan_relative;
    let ep = &set.episodes[0];
    let proprio_dim = ep.proprio_dim();
    let groups = policy.proprio_dim();
    if groups != proprio_dim {
        return Err(TrainError::Config(format!(
            "policy.proprio_dims {:?} sum to {groups}, the episodes have {proprio_dim} proprio values",
            policy.proprio_dims
        )));
    }
    if let Some(a) = ep.action_dim() {
        policy.action_dim = a;
    }
    cfg.chunk = policy.chunk;
    cfg.image_size = policy.image_size;
    if cfg.ensembling.period > cfg.chunk {
        cfg.ensembling.period = 1;
    }
    if cfg.chunk == 1 {
        cfg.ensembling.decay = 0.0;
    }
    cfg.normalization = Normalization {
        proprio: policy
            .proprio_dims
            .iter()
            .map(|&d| Stats::identity(d))
            .collect(),
        actions: Stats::identity(policy.action_dim),
    };
    let meta = ep.meta();
    cfg.proprio_quaternion = quaternion_of(&meta.proprio_names);
    cfg.hidden_proprio_groups = args.hidden_proprio_groups.clone();
    cfg.action_space = meta
        .action_space
        .as_ref()
        .map(|space| samtm_models::ActionSpace {
            control_mode: space.control_mode.clone(),
            low: space.low.clone(),
            high: space.high.clone(),
        });
    cfg.policy = policy;
    cfg.validate()?;
    Ok(cfg)
}

impl PolicyTask {
    fn new(args: PolicyArgs, device: Device, quiet: bool) -> Result<Self, TrainError> {
        let planner_cfg = CheckpointConfig::read(&args.planner)?;
        let set = EpisodeSet::open_dir(&args.data, None)?;
        crate::planner::check_views(&planner_cfg, &set)?;
        let labelled: Vec<usize> = (0..set.len())
            .filter(|&i| set.episodes[i].has_actions())
            .collect();
        let n_train = args.demos.unwrap_or(labelled.len()).min(labelled.len());
        if n_train == 0 {
            return Err(TrainError::Config(format!(
                "{}: no action-labelled episodes",
                args.data.display()
            )));
        }
        let train_eps = labelled[..n_train].to_vec();
        let mut val_eps: Vec<usize> = labelled[n_train..]
            .iter()
            .take(args.val_episodes)
            .copied()
            .collect();
        // Nothing held out (all demos used): validate on the last training demo rather than
        // not at all, and say so.
        if val_eps.is_empty() && args.val_episodes > 0 {
            tracing::warn!("no held-out action-labelled episode: validating on a training demo");
            val_eps.push(train_eps[train_eps.len() - 1]);
        }
        let mut config = resolve_config(&args, &planner_cfg, &set)?;
        crate::planner::check_sampling(&config, &set)?;
        let window = args.window.clamp(1, config.policy.window);

        // Normalisation statistics from the training demos.
        let dims = config.policy.proprio_dims.clone();
        let mut proprio_stats = Vec::new();
        let mut offset = 0;
        for &d in &dims {
            let cfg = &config;
            let rows = train_eps.iter().flat_map(|&e| {
                let ep = &set.episodes[e];
                (0..ep.num_steps()).filter_map(move |t| {
                    canonical_proprio(cfg, ep, t).map(|p| p[offset..offset + d].to_vec())
                })
            });
            proprio_stats.push(stats(rows, d, args.min_std));
            offset += d;
        }
        let a_dim = config.policy.action_dim;
        let rows = train_eps.iter().flat_map(|&e| {
            let ep = &set.episodes[e];
            (0..ep.num_steps()).filter_map(move |t| ep.action(t).map(|a| a.to_vec()))
        });
        config.normalization = Normalization {
            proprio: proprio_stats,
            actions: stats(rows, a_dim, args.min_action_std),
        };
        config.validate()?;

        // The frozen planner.
        let pf = WeightFile::open(&args.planner.join(PLANNER_FILE), &device)?;
        let planner = pf.build(|vb| TrackPlanner::new(&config.planner, vb))?;
        let planner_tensors = pf.finish(is_ignorable_atm_key)?;

        let mut used = Vec::new();
        let mut index_of = std::collections::HashMap::new();
        let mut queries = QueryBuilder::new(config.sampling.clone())?;
        let samplings = if config.sampling.mode == SamplingMode::Masks {
            args.track_samplings.max(1)
        } else {
            1
        };
        let pseudo = match &args.pseudo_labels {
            Some(source) => {
                let skip: Vec<usize> = train_eps.iter().chain(&val_eps).copied().collect();
                let todo: Vec<usize> = (0..set.len())
                    .filter(|e| !skip.contains(e))
                    .take(args.pseudo_videos.unwrap_or(usize::MAX))
                    .collect();
                let actions = if source.is_file() {
                    labels_from_file(source, &set, &train_eps, &todo, a_dim)?
                } else {
                    pseudo_label(source, &args.data, &train_eps, &todo, &device, quiet)?
                };
                PseudoLabels::new(actions, &set, &config.normalization.actions)
            }
            None => PseudoLabels::default(),
        };
        let pseudo_label_mse = pseudo.mse_vs_recorded;
        let mut pseudo = pseudo.actions;
        let pseudo_eps: Vec<usize> = pseudo.iter().map(|(e, _)| *e).collect();
        let mut train_eps = train_eps;
        for &e in train_eps.iter().chain(&val_eps).chain(&pseudo_eps) {
            if index_of.contains_key(&e) {
                continue;
            }
            index_of.insert(e, used.len());
            let tracks = if config.policy.zero_tracks {
                Vec::new()
            } else {
                let oracle =
                    args.oracle_tracks || (args.oracle_tracks_in_training && !val_eps.contains(&e));
                planner_tracks(
                    &set,
                    e,
                    (!oracle).then_some(&planner),
                    &config,
                    &mut queries,
                    args.train.seed,
                    samplings,
                    &device,
                )?
            };
            let pseudo_actions = pseudo
                .iter_mut()
                .find(|(p, _)| *p == e)
                .map(|(_, a)| std::mem::take(a));
            used.push(UsedEpisode {
                index: e,
                steps: set.episodes[e].num_steps(),
                tracks,
                samplings,
                pseudo_actions,
            });
        }
        train_eps.extend(&pseudo_eps);
        let starts = |eps: &[usize], stride: usize| -> Vec<WindowStart> {
            let mut v = Vec::new();
            for e in eps {
                let u = index_of[e];
                for s in (0..used[u].steps).step_by(stride.max(1)) {
                    v.push(WindowStart {
                        episode: u as u32,
                        start: s as u32,
                    });
                }
            }
            v
        };
        let train = starts(&train_eps, 1);
        let val_total: usize = val_eps.iter().map(|e| set.episodes[*e].num_steps()).sum();
        let mut val = starts(&val_eps, val_total.div_ceil(args.max_val_windows.max(1)));
        val.truncate(args.max_val_windows);
        tracing::info!(
            train_episodes = train_eps.len(),
            pseudo_labelled = pseudo_eps.len(),
            val_episodes = val_eps.len(),
            windows = train.len(),
            window,
            variant = ?args.variant,
            "policy data"
        );
        let pcfg = config.policy.clone();
        let (varmap, policy) =
            crate::model_init::seeded_varmap(args.train.seed.wrapping_add(1), &device, |vb| {
                TrackPolicy::new(&pcfg, vb)
            })?;
        let mut args = args;
        args.window = window;
        Ok(Self {
            args,
            config,
            set,
            episodes: used,
            train,
            val,
            policy,
            varmap,
            planner_tensors,
            device,
            rgb: Vec::new(),
            pseudo_labelled: pseudo_eps.len(),
            pseudo_label_mse,
        })
    }

    /// Builds the window tensors for `starts`, augmenting with `augs[i]`; step i of window j
    /// takes the cached track sampling `picks[j * W + i]` (modulo the episode's samplings;
    /// empty: the first).
    fn batch(
        &mut self,
        starts: &[WindowStart],
        augs: &[SampleAugment],
        picks: &[u32],
    ) -> Result<(PolicyBatch, usize), TrainError> {
        let cfg = &self.config;
        let p = &cfg.policy;
        let (b, w) = (starts.len(), self.args.window);
        let size = p.image_size;
        let v_n = p.num_views;
        let (k, a_dim) = (p.chunk, p.action_dim);
        let mut images = vec![Vec::with_capacity(b * w * 3 * size * size); v_n];
        let mut tracks = vec![Vec::new(); v_n];
        let mut proprio: Vec<Vec<f32>> = vec![Vec::new(); p.proprio_dims.len()];
        let mut prev_proprio: Vec<Vec<f32>> = vec![Vec::new(); p.proprio_dims.len()];
        let mut targets = Vec::with_capacity(b * w * k * a_dim);
        let mut mask = Vec::with_capacity(b * w);
        let per_step = p.horizon * p.num_points * 2;
        let mut valid_steps = 0usize;
        for (j, (s, aug)) in starts.iter().zip(augs).enumerate() {
            let used = &self.episodes[s.episode as usize];
            let ep = &self.set.episodes[used.index];
            let last = used.steps - 1;
            // The step before the window; at an episode start the first step itself (no
            // change), as a serving session's first step. Only a head that reads it.
            if p.head_proprio {
                let before = (s.start as usize).saturating_sub(1).min(last);
                push_proprio(cfg, ep, before, &p.proprio_dims, &mut prev_proprio)?;
            }
            for i in 0..w {
                let raw = s.start as usize + i;
                let t = raw.min(last);
                let valid = raw <= last;
                mask.push(if valid { 1f32 } else { 0.0 });
                valid_steps += usize::from(valid);
                for (v, img) in images.iter_mut().enumerate() {
                    let view = ep.view(v).ok_or_else(|| {
                        TrainError::Config(format!("{}: no view {v}", ep.path().display()))
                    })?;
                    let rgb = view.rgb(t).ok_or_else(|| {
                        TrainError::Config(format!("{}: no step {t}", ep.path().display()))
                    })?;
                    rgb_to_f32(rgb, view.height(), view.width(), size, size, &mut self.rgb);
                    aug.apply_image(v, &mut self.rgb, size, size);
                    push_chw(&self.rgb, size, size, img);
                    if !used.tracks.is_empty() {
                        let pick = picks.get(j * w + i).map_or(0, |&p| p as usize);
                        let row = (pick % used.samplings) * used.steps + t;
                        tracks[v].extend_from_slice(
                            &used.tracks[v][row * per_step..(row + 1) * per_step],
                        );
                    }
                }
                push_proprio(cfg, ep, t, &p.proprio_dims, &mut proprio)?;
                for j in 0..k {
                    // Chunks past the episode end repeat the last action.
                    let ta = (t + j).min(last);
                    let a = match &used.pseudo_actions {
                        Some(all) => all.get(ta * a_dim..(ta + 1) * a_dim),
                        None => ep.action(ta),
                    };
                    let a = a.ok_or_else(|| {
                        TrainError::Config(format!("{}: no action at {ta}", ep.path().display()))
                    })?;
                    let mut a = a.to_vec();
                    cfg.normalization.actions.normalize(&mut a);
                    targets.extend_from_slice(&a);
                }
            }
        }
        let d = &self.device;
        let images = images
            .into_iter()
            .map(|x| Tensor::from_vec(x, (b, w, 3, size, size), d))
            .collect::<Result<Vec<_>, _>>()?;
        let tracks = if p.zero_tracks {
            Vec::new()
        } else {
            tracks
                .into_iter()
                .map(|x| Tensor::from_vec(x, (b, w, p.horizon, p.num_points, 2), d))
                .collect::<Result<Vec<_>, _>>()?
        };
        let proprio = proprio
            .into_iter()
            .zip(&p.proprio_dims)
            .map(|(x, &dg)| Tensor::from_vec(x, (b, w, dg), d))
            .collect::<Result<Vec<_>, _>>()?;
        let prev_proprio = if p.head_proprio {
            prev_proprio
                .into_iter()
                .zip(&p.proprio_dims)
                .map(|(x, &dg)| Tensor::from_vec(x, (b, dg), d))
                .collect::<Result<Vec<_>, _>>()?
        } else {
            Vec::new()
        };
        let targets = Tensor::from_vec(targets, (b, w, k, a_dim), d)?;
        let mask = Tensor::from_vec(mask, (b, w, 1, 1), d)?;
        let task = Tensor::zeros((b, p.task_dim), DType::F32, d)?;
        Ok((
            PolicyBatch {
                images,
                tracks,
                proprio,
                prev_proprio,
                targets,
                mask,
                task,
            },
            valid_steps,
        ))
    }

    fn forward(&self, batch: &PolicyBatch, train: bool) -> Result<Tensor, TrainError> {
        let input = PolicyWindowInput {
            images: &batch.images,
            tracks: &batch.tracks,
            proprio: &batch.proprio,
            prev_proprio: &batch.prev_proprio,
            task: &batch.task,
        };
        Ok(self.policy.forward_window(&input, train)?)
    }

    /// Masked MSE over (B, W, k, A).
    fn masked_mse(pred: &Tensor, batch: &PolicyBatch) -> Result<Tensor, TrainError> {
        let (_, _, k, a) = pred.dims4()?;
        let mask_sum = f64::from(batch.mask.sum_all()?.to_scalar::<f32>()?);
        Self::masked_se(pred, batch, mask_sum * (k * a) as f64)
    }

    /// The masked squared error over (B, W, k, A) divided by `denom` (clamped to 1e-6).
    fn masked_se(pred: &Tensor, batch: &PolicyBatch, denom: f64) -> Result<Tensor, TrainError> {
        let se = (pred - &batch.targets)?
            .sqr()?
            .broadcast_mul(&batch.mask)?
            .sum_all()?;
        Ok((se / denom.max(1e-6))?)
    }

    /// The masked MSE of every action dimension apart (A values), to see the reach dimensions
    /// apart from the rotation and gripper ones.
    fn masked_mse_per_dim(pred: &Tensor, batch: &PolicyBatch) -> Result<Vec<f64>, TrainError> {
        let (_, _, k, _) = pred.dims4()?;
        let se = (pred - &batch.targets)?
            .sqr()?
            .broadcast_mul(&batch.mask)?
            .sum((0, 1, 2))?;
        let denom = (f64::from(batch.mask.sum_all()?.to_scalar::<f32>()?) * k as f64).max(1e-6);
        Ok(se
            .to_vec1::<f32>()?
            .into_iter()
            .map(|v| f64::from(v) / denom)
            .collect())
    }
}

struct PolicyBatch {
    images: Vec<Tensor>,
    tracks: Vec<Tensor>,
    proprio: Vec<Tensor>,
    /// Per group (B, d_g): the step before each window (for `head_proprio`).
    prev_proprio: Vec<Tensor>,
    targets: Tensor,
    mask: Tensor,
    task: Tensor,
}

impl PolicyBatch {
    /// Windows `rows` (every tensor's first dimension).
    fn rows(&self, rows: &Range<usize>) -> Result<Self, TrainError> {
        let cut = |t: &Tensor| t.narrow(0, rows.start, rows.len());
        let cut_all = |ts: &[Tensor]| ts.iter().map(cut).collect::<Result<Vec<_>, _>>();
        Ok(Self {
            images: cut_all(&self.images)?,
            tracks: cut_all(&self.tracks)?,
            proprio: cut_all(&self.proprio)?,
            prev_proprio: cut_all(&self.prev_proprio)?,
            targets: cut(&self.targets)?,
            mask: cut(&self.mask)?,
            task: cut(&self.task)?,
        })
    }
}

/// A drawn training batch: its windows, its valid steps and the whole batch's loss denominator.
struct DrawnBatch {
    batch: PolicyBatch,
    windows: usize,
    steps: usize,
    denom: f64,
}

/// Appends step `t`'s proprio of `ep`, prepared as the service prepares it (normalised, hidden
/// groups at their mean), to the per-group buffers.
fn push_proprio(
    cfg: &CheckpointConfig,
    ep: &samtm_dataset::Episode,
    t: usize,
    dims: &[usize],
    groups: &mut [Vec<f32>],
) -> Result<(), TrainError> {
    let mut row = ep
        .proprio(t)
        .ok_or_else(|| TrainError::Config(format!("{}: no proprio at {t}", ep.path().display())))?
        .to_vec();
    cfg.prepare_proprio(&mut row);
    let mut off = 0;
    for (g, &d) in dims.iter().enumerate() {
        groups[g].extend_from_slice(&row[off..off + d]);
        off += d;
    }
    Ok(())
}

fn one_sampling() -> usize {
    1
}

/// Runs the frozen planner on every step and view of episode `e` (batched, no grad), for
/// `samplings` query-point samplings per frame: per view, sampling-major. With `oracle` the
/// same query points get their ground-truth tracks instead.
#[allow(clippy::too_many_arguments)]
fn planner_tracks(
    set: &EpisodeSet,
    e: usize,
    planner: Option<&TrackPlanner>,
    config: &CheckpointConfig,
    queries: &mut QueryBuilder,
    seed: u64,
    samplings: usize,
    device: &Device,
) -> Result<Vec<Vec<f32>>, TrainError> {
    // No planner: the ground-truth tracks (what a perfect planner would predict).
    let oracle = planner.is_none();
    let _span = tracing::debug_span!("planner_tracks", episode = e).entered();
    let ep = &set.episodes[e];
    let pc = &config.planner;
    let size = pc.image_size;
    let n = queries.points_per_view();
    let mut out = Vec::with_capacity(ep.num_views());
    let mut rgb = Vec::new();
    let mut q = Queries::default();
    let mut weights = Vec::new();
    const CHUNK: usize = 64;
    for v in 0..ep.num_views() {
        let view = ep
            .view(v)
            .ok_or_else(|| TrainError::Config(format!("{}: no view {v}", ep.path().display())))?;
        let mut all = Vec::with_capacity(samplings * ep.num_steps() * pc.horizon * n * 2);
        let steps: Vec<(usize, usize)> = (0..samplings)
            .flat_map(|s| (0..ep.num_steps()).map(move |t| (s, t)))
            .collect();
        for chunk in steps.chunks(CHUNK) {
            let mut images = Vec::with_capacity(chunk.len() * 3 * size * size);
            let mut points = Vec::with_capacity(chunk.len() * n * 2);
            for &(s, t) in chunk {
                let src = view.rgb(t).ok_or_else(|| {
                    TrainError::Config(format!("{}: no step {t}", ep.path().display()))
                })?;
                queries.sample(&view, t, query_seed(seed, e, t, v, s as u32), &mut q)?;
                if oracle {
                    // No planner pass, so no image input either.
                    weights.clear();
                    queries.ground_truth(&view, t, &q, pc.horizon, &mut all, &mut weights)?;
                    continue;
                }
                rgb_to_f32(src, view.height(), view.width(), size, size, &mut rgb);
                push_chw(&rgb, size, size, &mut images);
                points.extend_from_slice(&q.xy);
            }
            let Some(planner) = planner else {
                continue;
            };
            let b = chunk.len();
            let image = Tensor::from_vec(images, (b, 3, size, size), device)?;
            let pts = Tensor::from_vec(points, (b, n, 2), device)?;
            let task = Tensor::zeros((b, pc.task_dim), DType::F32, device)?;
            let pred = planner.forward(&image, &pts, &task, false, false)?;
            all.extend(pred.tracks.flatten_all()?.to_vec1::<f32>()?);
        }
        out.push(all);
    }
    Ok(out)
}

/// Actions inferred for episodes by an inverse model.
#[derive(Default)]
struct PseudoLabels {
    /// (episode, steps x A actions in raw units).
    actions: Vec<(usize, Vec<f32>)>,
    /// Their MSE against the actions the episodes recorded, where they did (diagnosis).
    mse_vs_recorded: Option<f64>,
}

impl PseudoLabels {
    /// Wraps the labels with their error against the actions the episodes recorded, in the
    /// run's normalised units. Diagnosis only: nothing else reads those recorded actions.
    fn new(actions: Vec<(usize, Vec<f32>)>, set: &EpisodeSet, stats: &Stats) -> Self {
        let a_dim = stats.mean.len();
        let (mut se, mut n) = (0f64, 0usize);
        for (e, labels) in &actions {
            let ep = &set.episodes[*e];
            for (t, label) in labels.chunks(a_dim).enumerate() {
                if let Some(truth) = ep.action(t) {
                    let (mut l, mut r) = (label.to_vec(), truth.to_vec());
                    stats.normalize(&mut l);
                    stats.normalize(&mut r);
                    se += l
                        .iter()
                        .zip(&r)
                        .map(|(x, y)| f64::from(x - y).powi(2))
                        .sum::<f64>();
                    n += a_dim;
                }
            }
        }
        let mse_vs_recorded = (n > 0).then(|| se / n as f64);
        tracing::info!(
            episodes = actions.len(),
            ?mse_vs_recorded,
            "pseudo-labels (their error against the episodes' recorded actions, normalised)"
        );
        Self {
            actions,
            mse_vs_recorded,
        }
    }
}

/// The episode's name in a labels file: its file name without `.safetensors`.
fn episode_key(ep: &Episode) -> String {
    ep.path()
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default()
}

/// Pseudo-labels from a file written by an external labeller (e.g.
/// `integrations/maniskill/ridge_labels.py`): a safetensors file with one F32 tensor (T, A)
/// of raw actions per episode, named by the episode's file stem, and the metadata key
/// `fitted_on`, a JSON list of the stems of the demos the labeller was fitted on, which must
/// be exactly this run's demos (so that no other episode's actions were read).
fn labels_from_file(
    path: &Path,
    set: &EpisodeSet,
    demos: &[usize],
    todo: &[usize],
    a_dim: usize,
) -> Result<Vec<(usize, Vec<f32>)>, TrainError> {
    let _span = tracing::info_span!("labels_from_file", path = %path.display()).entered();
    let bad =
        |why: String| TrainError::Config(format!("--pseudo-labels {}: {why}", path.display()));
    let bytes = std::fs::read(path).map_err(|source| TrainError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    let file = safetensors::SafeTensors::deserialize(&bytes)
        .map_err(|e| bad(format!("not a safetensors file ({e})")))?;
    let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes)
        .map_err(|e| bad(format!("not a safetensors file ({e})")))?;
    let fitted_on: Vec<String> = meta
        .metadata()
        .as_ref()
        .and_then(|m| m.get("fitted_on"))
        .ok_or_else(|| bad("no `fitted_on` metadata (the demos the labeller was fitted on)".into()))
        .and_then(|j| {
            serde_json::from_str(j)
                .map_err(|e| bad(format!("`fitted_on` is not a JSON list ({e})")))
        })?;
    let demo_keys: Vec<String> = demos
        .iter()
        .map(|&e| episode_key(&set.episodes[e]))
        .collect();
    if fitted_on != demo_keys {
        return Err(bad(format!(
            "fitted on {fitted_on:?}, this run's demos are {demo_keys:?}"
        )));
    }
    let mut out = Vec::with_capacity(todo.len());
    for &e in todo {
        let ep = &set.episodes[e];
        let key = episode_key(ep);
        let view = file
            .tensor(&key)
            .map_err(|_| bad(format!("no labels for episode {key}")))?;
        let want = [ep.num_steps(), a_dim];
        if view.dtype() != safetensors::Dtype::F32 || view.shape() != want {
            return Err(bad(format!(
                "{key}: {:?} {:?}, expected F32 {want:?}",
                view.dtype(),
                view.shape()
            )));
        }
        let labels: Vec<f32> = view
            .data()
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect();
        if labels.iter().any(|v| !v.is_finite()) {
            return Err(bad(format!("{key}: labels that are not finite")));
        }
        out.push((e, labels));
    }
    Ok(out)
}

/// Pseudo-labels: loads the policy run in `dir` (trained with `--oracle-tracks` on exactly the
/// episodes `demos`) as an inverse model and infers, for every step of each episode of `todo`,
/// the action from the step's true tracks.
fn pseudo_label(
    dir: &Path,
    data: &Path,
    demos: &[usize],
    todo: &[usize],
    device: &Device,
    quiet: bool,
) -> Result<Vec<(usize, Vec<f32>)>, TrainError> {
    let _span = tracing::info_span!("pseudo_label", model = %dir.display()).entered();
    let not_an_inverse_model = |why: &str| {
        TrainError::Config(format!(
            "--pseudo-labels {}: {why}; the inverse model is a policy run trained with \
             --oracle-tracks on this run's demos",
            dir.display()
        ))
    };
    let mut args: PolicyArgs = crate::resume::stored_args(dir, "policy")?
        .ok_or_else(|| not_an_inverse_model("no training snapshot (training/)"))?;
    if !args.oracle_tracks {
        return Err(not_an_inverse_model("trained on a planner's tracks"));
    }
    if args.pseudo_labels.is_some() {
        return Err(not_an_inverse_model("trained on pseudo-labels itself"));
    }
    args.data = data.to_path_buf();
    let mut idm = PolicyTask::new(args, device.clone(), true)?;
    let mut seen: Vec<usize> = idm
        .train
        .iter()
        .map(|w| idm.episodes[w.episode as usize].index)
        .collect();
    seen.dedup();
    if seen != demos {
        return Err(not_an_inverse_model(&format!(
            "trained on episodes {seen:?}, this run's demos are {demos:?}"
        )));
    }
    idm.varmap.load(dir.join(POLICY_FILE))?;
    let bar = crate::progress::bar(todo.len() as u64, 0, "pseudo-labels", quiet);
    let mut out = Vec::with_capacity(todo.len());
    for &e in todo {
        out.push((e, idm.label_episode(e)?));
        bar.inc(1);
    }
    bar.finish_and_clear();
    Ok(out)
}

impl PolicyTask {
    /// The actions this (inverse-model) policy infers for every step of episode `e` from the
    /// step's true tracks: the first action of the chunk it predicts there, in raw units
    /// (steps x A).
    fn label_episode(&mut self, e: usize) -> Result<Vec<f32>, TrainError> {
        let mut queries = QueryBuilder::new(self.config.sampling.clone())?;
        let tracks = planner_tracks(
            &self.set,
            e,
            None,
            &self.config,
            &mut queries,
            self.args.train.seed,
            1,
            &self.device,
        )?;
        let steps = self.set.episodes[e].num_steps();
        let a_dim = self.config.policy.action_dim;
        let u = self.episodes.len();
        // The targets are not used; zeros stand in, so that action-free episodes work too.
        self.episodes.push(UsedEpisode {
            index: e,
            steps,
            tracks,
            samplings: 1,
            pseudo_actions: Some(vec![0.0; steps * a_dim]),
        });
        let labels = self.first_actions(u);
        self.episodes.pop();
        labels
    }

    /// The first action of the chunk predicted at every step of used episode `u`, in raw units.
    fn first_actions(&mut self, u: usize) -> Result<Vec<f32>, TrainError> {
        let views = self.config.policy.num_views;
        let steps = self.episodes[u].steps;
        let starts: Vec<WindowStart> = (0..steps)
            .map(|s| WindowStart {
                episode: u as u32,
                start: s as u32,
            })
            .collect();
        let mut out = Vec::with_capacity(steps * self.config.policy.action_dim);
        for chunk in starts.chunks(64) {
            let augs = vec![SampleAugment::none(views); chunk.len()];
            let (batch, _) = self.batch(chunk, &augs, &[])?;
            let pred = self.forward(&batch, false)?; // (B, W, k, A)
            for mut row in pred.i((.., 0, 0, ..))?.to_vec2::<f32>()? {
                self.config.normalization.actions.denormalize(&mut row);
                out.extend(row);
            }
        }
        Ok(out)
    }
}

impl Task for PolicyTask {
    type Batch = DrawnBatch;

    fn kind(&self) -> &'static str {
        "policy"
    }

    fn draw_batch(&mut self, rng: &mut ChaCha8Rng) -> Result<DrawnBatch, TrainError> {
        let _span = tracing::debug_span!("policy_batch").entered();
        let views = self.config.policy.num_views;
        let mut starts = Vec::with_capacity(self.args.batch);
        let mut augs = Vec::with_capacity(self.args.batch);
        for _ in 0..self.args.batch {
            starts.push(self.train[rng.random_range(0..self.train.len())]);
            augs.push(SampleAugment::sample(rng, &self.args.augment, views));
        }
        // One cached sampling per step (no draws with one sampling: older runs resume alike).
        let samplings = self.episodes.first().map_or(1, |u| u.samplings) as u32;
        let picks: Vec<u32> = if samplings > 1 {
            (0..self.args.batch * self.args.window)
                .map(|_| rng.random_range(0..samplings))
                .collect()
        } else {
            Vec::new()
        };
        let (batch, steps) = self.batch(&starts, &augs, &picks)?;
        let (_, _, k, a) = batch.targets.dims4()?;
        let denom = f64::from(batch.mask.sum_all()?.to_scalar::<f32>()?) * (k * a) as f64;
        Ok(DrawnBatch {
            batch,
            windows: starts.len(),
            steps,
            denom,
        })
    }

    fn batch_rows(&self, drawn: &DrawnBatch) -> usize {
        drawn.windows
    }

    fn shard_loss(&self, drawn: &DrawnBatch, rows: Range<usize>) -> Result<BatchLoss, TrainError> {
        let _span = tracing::debug_span!("policy_shard").entered();
        let whole = rows.len() == drawn.windows;
        let part;
        let batch = if whole {
            &drawn.batch
        } else {
            part = drawn.batch.rows(&rows)?;
            &part
        };
        let pred = self.forward(batch, true)?;
        // The whole batch's denominator: the shards' losses add up to the batch's loss.
        let loss = Self::masked_se(&pred, batch, drawn.denom)?;
        let samples = if whole {
            drawn.steps
        } else {
            f64::from(batch.mask.sum_all()?.to_scalar::<f32>()?).round() as usize
        };
        Ok(BatchLoss {
            parts: vec![("action", f64::from(loss.to_scalar::<f32>()?))],
            loss,
            samples,
        })
    }

    fn validate(&mut self) -> Result<Option<ValLoss>, TrainError> {
        if self.val.is_empty() {
            return Ok(None);
        }
        let _span = tracing::debug_span!("policy_validate").entered();
        let views = self.config.policy.num_views;
        let val = self.val.clone();
        // Whether the policy uses its images at all: the same windows with the images of the
        // window half the validation list away (mostly another episode). A policy that ignores
        // its images scores the same; one that reads them does worse.
        let mut swapped_sources = val.clone();
        swapped_sources.rotate_left(val.len() / 2);
        let (mut mse, mut base, mut swapped, mut n) = (0f64, 0f64, 0f64, 0f64);
        let zero_tracks = self.config.policy.zero_tracks;
        let mut swapped_tracks = 0f64;
        let mut per_dim = vec![0f64; self.config.policy.action_dim];
        let size = self.args.batch.max(1);
        for (chunk, sources) in val.chunks(size).zip(swapped_sources.chunks(size)) {
            let augs = vec![SampleAugment::none(views); chunk.len()];
            let (batch, _) = self.batch(chunk, &augs, &[])?;
            let pred = self.forward(&batch, false)?;
            let weight = f64::from(batch.mask.sum_all()?.to_scalar::<f32>()?);
            // The action MSE is the mean over the dimensions' (the same denominators).
            let dims = Self::masked_mse_per_dim(&pred, &batch)?;
            mse += weight * dims.iter().sum::<f64>() / dims.len().max(1) as f64;
            for (acc, v) in per_dim.iter_mut().zip(dims) {
                *acc += weight * v;
            }
            // The training mean is 0 after normalisation.
            let zeros = pred.zeros_like()?;
            base += weight * f64::from(Self::masked_mse(&zeros, &batch)?.to_scalar::<f32>()?);
            // The other windows' images with this window's tracks, proprio and targets, and
            // (track-guided only) their tracks with this window's images.
            let (other, _) = self.batch(sources, &augs, &[])?;
            let mse_with = |images: &[Tensor], tracks: &[Tensor]| -> Result<f64, TrainError> {
                let pred = self.policy.forward_window(
                    &PolicyWindowInput {
                        images,
                        tracks,
                        proprio: &batch.proprio,
                        prev_proprio: &batch.prev_proprio,
                        task: &batch.task,
                    },
                    false,
                )?;
                Ok(f64::from(
                    Self::masked_mse(&pred, &batch)?.to_scalar::<f32>()?,
                ))
            };
            swapped += weight * mse_with(&other.images, &batch.tracks)?;
            if !zero_tracks {
                swapped_tracks += weight * mse_with(&batch.images, &other.tracks)?;
            }
            n += weight;
        }
        let n = n.max(1e-9);
        let mut parts = vec![
            ("action_mse".into(), mse / n),
            ("mean_action_mse".into(), base / n),
            ("swapped_images_mse".into(), swapped / n),
        ];
        if !zero_tracks {
            parts.push(("swapped_tracks_mse".into(), swapped_tracks / n));
        }
        for (i, v) in per_dim.iter().enumerate() {
            parts.push((format!("action_mse_dim{i}"), v / n));
        }
        Ok(Some(ValLoss {
            loss: mse / n,
            parts,
        }))
    }

    fn export(&self, out: &Path) -> Result<(), TrainError> {
        let policy = varmap_tensors(&self.varmap, None);
        save_parts(out, &self.config, &self.planner_tensors, &policy)?;
        Ok(())
    }
}

/// Trains (or resumes) a policy; writes a complete checkpoint directory (config.json with the
/// normalisation statistics, planner.safetensors copied from the frozen planner,
/// policy.safetensors), `loss.png` and the training snapshots into `out`.
pub fn train_policy(
    args: PolicyArgs,
    out: &Path,
    opts: RunOptions,
) -> Result<PolicyReport, TrainError> {
    let _span = tracing::info_span!("train_policy", out = %out.display()).entered();
    let mut args = crate::resume::resumed_args(out, "policy", args, opts.resume)?;
    args.train = opts.extended(args.train)?;
    let mut task = PolicyTask::new(args.clone(), Device::Cpu, opts.quiet)?;
    let varmap = task.varmap.clone();
    let run = train_loop::run_task(&mut task, &varmap, &args.train, &args, out, opts)?;
    Ok(PolicyReport {
        val_action_mse: run.final_val_part("action_mse"),
        val_mean_action_mse: run.final_val_part("mean_action_mse"),
        val_swapped_images_mse: run.final_val_part("swapped_images_mse"),
        val_swapped_tracks_mse: run.final_val_part("swapped_tracks_mse"),
        pseudo_labelled: task.pseudo_labelled,
        pseudo_label_mse: task.pseudo_label_mse,
        config: task.config.clone(),
        run,
    })
}
