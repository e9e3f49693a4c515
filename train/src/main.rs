//! `samtm-train`: planner and policy training, and the training benchmark.
//!
//! ```text
//! samtm-train planner --data DIR --out DIR [--preset samtm-small] [--variant samtm|atm] ...
//! samtm-train policy  --data DIR --planner DIR --out DIR --variant samtm|atm|bc [--demos D] ...
//! samtm-train bench   [--preset samtm-small] [--batch 16]
//! ```
//! Every run writes into `--out` and continues there with `--resume`. See docs/training.md.

use std::path::PathBuf;

use anyhow::{bail, Context};
use clap::{Args, Parser, Subcommand};
use mimalloc::MiMalloc;
use samtm_models::{CheckpointConfig, PlannerConfig, PolicyConfig, Preset, Variant, ViewSpec};
use samtm_sampler::SamplingConfig;
use samtm_train::augment::AugmentConfig;
use samtm_train::episodes::EpisodeSet;
use samtm_train::planner::{train_planner, PlannerArgs};
use samtm_train::policy::{train_policy, PolicyArgs};
use samtm_train::train_loop::{LoopConfig, RunOptions};

// candle allocates a fresh buffer per op; mimalloc avoids glibc's mmap/munmap churn
// (docs/candle-cpu-notes.md: about 1.4x faster training).
#[global_allocator]
static GLOBAL: MiMalloc = MiMalloc;

// mimalloc (v3, the default of libmimalloc-sys 0.1.49) hands freed pages back to the OS after
// a delay, and the next step's buffers fault them in again, zeroed: 5-10 % of a policy step
// went to `clear_page` in `perf`. Training holds about the same buffers every step, so keeping
// them is free; measured with `samtm-train bench --policy-batch 16 --window 2`: policy 38-39 ->
// 45-53 samples/s (docs/training.md).
#[allow(unsafe_code)]
extern "C" {
    fn mi_option_set(option: std::ffi::c_int, value: std::ffi::c_long);
}
/// `mi_option_purge_delay` in mimalloc v3's `mi_option_e` (include/mimalloc.h).
const MI_OPTION_PURGE_DELAY: std::ffi::c_int = 15;

#[allow(unsafe_code)]
fn keep_freed_pages() {
    // SAFETY: mi_option_set stores one integer in mimalloc's option table (thread-safe, any
    // time); -1 is its documented "never purge". The symbol is mimalloc's own, linked through
    // the global allocator's crate.
    unsafe { mi_option_set(MI_OPTION_PURGE_DELAY, -1) }
}

#[derive(Parser, Debug)]
#[command(
    name = "samtm-train",
    version,
    about = "Train SAMTM / ATM / BC planners and policies"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Train the track planner (Eq. 1) on episodes (action-free ones included).
    Planner(PlannerCmd),
    /// Train the track-guided policy (Eq. 2) with a frozen planner.
    Policy(PolicyCmd),
    /// Score a trained planner on its run's validation samples (no training): track errors,
    /// moving points, and per group of points the mean displacement a plan-summary head reads.
    ScorePlanner(ScorePlannerCmd),
    /// Training samples per second, candle vs the PyTorch reference, same batch.
    Bench(samtm_train::bench::BenchArgs),
}

#[derive(Args, Debug)]
struct ScorePlannerCmd {
    /// A planner folder written by `samtm-train planner` (with its training/ snapshots).
    #[arg(long)]
    planner: PathBuf,
    /// The episode folder, where it is no longer the one the run stored.
    #[arg(long)]
    data: Option<PathBuf>,
    /// Score these episodes (file-name order, `A..B`, B excluded) instead of the run's
    /// validation split, e.g. `0..8` for the policies' demos.
    #[arg(long, value_parser = parse_range)]
    episodes: Option<std::ops::Range<usize>>,
}

fn parse_range(s: &str) -> Result<std::ops::Range<usize>, String> {
    let (a, b) = s
        .split_once("..")
        .ok_or_else(|| format!("{s:?}: expected A..B"))?;
    let num = |x: &str| x.trim().parse::<usize>().map_err(|e| format!("{s:?}: {e}"));
    Ok(num(a)?..num(b)?)
}

/// Options of the shared training loop.
#[derive(Args, Debug, Clone)]
struct LoopOpts {
    /// Optimiser steps.
    #[arg(long, default_value_t = 2000)]
    steps: u64,
    /// Peak learning rate (AdamW, cosine schedule).
    #[arg(long)]
    lr: Option<f64>,
    /// Linear warm-up steps (from lr / 10).
    #[arg(long, default_value_t = 100)]
    warmup: u64,
    #[arg(long, default_value_t = 1e-4)]
    weight_decay: f64,
    /// Global gradient-norm clip (0 = off).
    #[arg(long)]
    clip: Option<f64>,
    #[arg(long, default_value_t = 20)]
    log_every: u64,
    /// Validation every N steps (and at the end).
    #[arg(long, default_value_t = 250)]
    val_every: u64,
    /// Snapshot (resumable) and export every N steps (and at the end).
    #[arg(long, default_value_t = 250)]
    checkpoint_every: u64,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Continue the run in --out from its latest snapshot (its stored arguments win).
    #[arg(long)]
    resume: bool,
    /// With --resume: continue the stored run to N steps in all (more than it had; the cosine
    /// schedule is laid over N, a warm restart). Every other stored argument still wins.
    #[arg(long, requires = "resume")]
    extend_to: Option<u64>,
    /// No progress bar (for logs); progress goes to the tracing log at DEBUG.
    #[arg(long)]
    quiet: bool,
    /// Shards per step: the batch split along its rows, each shard's forward and backward on
    /// its own compute thread, the gradients summed (0: one per compute thread; 1: the whole
    /// batch as one graph). BatchNorm statistics are then per shard (docs/training.md).
    #[arg(long, default_value_t = 0)]
    shards: usize,
    /// Turn augmentation off.
    #[arg(long)]
    no_augment: bool,
    /// Random shift of at most N pixels per view (-N..=N; 0: colour jitter only). Default:
    /// ATM's -3..=4. With a fixed camera a view's absolute position is what says where the
    /// objects are, and a shift adds noise to it (docs/training.md).
    #[arg(long)]
    max_shift: Option<i32>,
    /// Colour jitter: brightness, contrast and saturation factors in 1 +- C. Default: ATM's 0.3.
    #[arg(long)]
    colour_jitter: Option<f32>,
    /// Hue shift of at most H of the hue circle. Default: ATM's 0.3 (+-108 degrees: the red
    /// tool and the blue cube of PullCubeTool change colour from sample to sample).
    #[arg(long)]
    hue_jitter: Option<f32>,
}

impl LoopOpts {
    fn loop_config(&self, default_lr: f64, default_clip: f64) -> LoopConfig {
        LoopConfig {
            steps: self.steps,
            lr: self.lr.unwrap_or(default_lr),
            warmup_steps: self.warmup,
            weight_decay: self.weight_decay,
            clip_norm: self.clip.unwrap_or(default_clip),
            log_every: self.log_every,
            val_every: self.val_every,
            checkpoint_every: self.checkpoint_every,
            seed: self.seed,
        }
    }

    fn run_options(&self) -> RunOptions {
        RunOptions {
            resume: self.resume,
            quiet: self.quiet,
            stop_at: None,
            extend_to: self.extend_to,
            shards: self.shards,
        }
    }

    fn augment(&self) -> AugmentConfig {
        if self.no_augment {
            return AugmentConfig::off();
        }
        let mut cfg = AugmentConfig::default();
        if let Some(n) = self.max_shift {
            let n = n.abs();
            (cfg.shift_min, cfg.shift_max) = (-n, n);
        }
        cfg.colour = self.colour_jitter.unwrap_or(cfg.colour).abs();
        cfg.hue = self.hue_jitter.unwrap_or(cfg.hue).abs();
        cfg
    }
}

#[derive(Args, Debug)]
struct PlannerCmd {
    /// Folder of episode files (samtm-dataset).
    #[arg(long)]
    data: PathBuf,
    /// Output folder: config.json + planner.safetensors + loss.png + training/.
    #[arg(long)]
    out: PathBuf,
    #[arg(long, default_value = "samtm-small")]
    preset: String,
    /// samtm: mask query points (wrist view: grid); atm: grid everywhere.
    #[arg(long, default_value = "samtm")]
    variant: String,
    /// Sampling config JSON (docs/sampling.md) instead of the variant's default.
    #[arg(long)]
    sampling: Option<PathBuf>,
    /// Planner dimensions JSON (PlannerConfig) instead of the preset's.
    #[arg(long)]
    dims: Option<PathBuf>,
    #[arg(long, default_value_t = 32)]
    batch: usize,
    /// Query samplings per image (distinct seeds).
    #[arg(long, default_value_t = 4)]
    samplings_per_image: u32,
    #[arg(long, default_value_t = 0.1)]
    val_fraction: f64,
    #[arg(long, default_value_t = 256)]
    max_val_samples: usize,
    /// Use only the first N episode files.
    #[arg(long)]
    max_episodes: Option<usize>,
    /// Start from the weights of this planner folder (fine-tuning; same dimensions).
    #[arg(long)]
    init: Option<PathBuf>,
    /// Training-loss factor for one mask class's points, NAME=FACTOR (a quota name of the
    /// sampling, e.g. gripper=4); repeatable. Validation stays unweighted.
    #[arg(long, value_parser = parse_class_weight)]
    class_weight: Vec<(String, f32)>,
    #[command(flatten)]
    opts: LoopOpts,
}

#[derive(Args, Debug)]
struct PolicyCmd {
    #[arg(long)]
    data: PathBuf,
    /// Planner folder written by `samtm-train planner`.
    #[arg(long)]
    planner: PathBuf,
    /// Output folder: a complete checkpoint (config.json, planner/policy.safetensors).
    #[arg(long)]
    out: PathBuf,
    /// samtm | atm | bc.
    #[arg(long)]
    variant: String,
    /// Use only the first D action-labelled episodes.
    #[arg(long)]
    demos: Option<usize>,
    /// Held-out action-labelled episodes after the first D.
    #[arg(long, default_value_t = 2)]
    val_episodes: usize,
    /// Policy dimensions JSON (PolicyConfig) instead of the preset's.
    #[arg(long)]
    dims: Option<PathBuf>,
    /// Windows per batch.
    #[arg(long, default_value_t = 16)]
    batch: usize,
    /// Steps per window (at most the policy's window).
    #[arg(long, default_value_t = 10)]
    window: usize,
    #[arg(long, default_value_t = 128)]
    max_val_windows: usize,
    /// Proprio groups (indices into policy.proprio_dims, comma-separated) the policy is not
    /// shown; e.g. 1 = the finger widths of PullCubeTool's [pose 7, fingers 2].
    #[arg(long, value_delimiter = ',')]
    hide_proprio_group: Vec<usize>,
    /// The head also reads the proprio and its change since the step before (samtm's
    /// addition to ATM's head; docs/training.md).
    #[arg(long)]
    head_proprio: bool,
    /// Query-point samplings per frame with cached planner tracks (mask sampling; one drawn
    /// per training step, as serving samples afresh every step).
    #[arg(long, default_value_t = 1)]
    track_samplings: usize,
    /// Diagnosis only: train and validate on the query points' ground-truth tracks (a perfect
    /// planner) instead of the planner's; the served checkpoint still runs its planner.
    #[arg(long)]
    oracle_tracks: bool,
    /// The training demos get their query points' ground-truth tracks, the validation demos
    /// the planner's (as served): the head learns from clean plans, is scored on predicted ones.
    #[arg(long, conflicts_with = "oracle_tracks")]
    oracle_tracks_in_training: bool,
    /// Pseudo-labels for the other episodes, which then train this policy beside the demos
    /// (their own actions are never read; docs/training.md): a policy run trained with
    /// --oracle-tracks on the same demos (an inverse model of the true tracks), or a labels
    /// file fitted on the same demos (integrations/maniskill/ridge_labels.py).
    #[arg(long, value_name = "RUN_DIR|FILE", conflicts_with = "oracle_tracks")]
    pseudo_labels: Option<PathBuf>,
    /// With --pseudo-labels: label at most this many episodes (default: all the others).
    #[arg(long, requires = "pseudo_labels")]
    pseudo_videos: Option<usize>,
    /// A BatchNorm on the head's track input (the tracks' spread is small in 0..1 image
    /// coordinates; docs/training.md).
    #[arg(long)]
    head_track_norm: bool,
    /// A BatchNorm on the spatial token before the temporal transformer (without it a large
    /// constant offset drowns the images; docs/training.md).
    #[arg(long)]
    spatial_token_norm: bool,
    /// The head reads the plan, not the scene: the predicted tracks' displacement, the proprio
    /// change and the proprio without the TCP position; not the images (needs --head-proprio;
    /// not for BC, which has no plan; docs/training.md).
    #[arg(long)]
    head_plan: bool,
    /// With --head-plan: the head reads per group of query points (SAMTM's class quotas on a
    /// mask view, one group per grid view) the mean displacement and the spread's change, 3
    /// values per step and group, instead of every point's displacement.
    #[arg(long, requires = "head_plan")]
    head_plan_summary: bool,
    /// With --head-plan: the head reads the TCP's height too (x and y stay hidden).
    #[arg(long, requires = "head_plan")]
    head_plan_height: bool,
    /// With --head-plan: the head does not read the proprio change (the plan and the proprio
    /// without its position only).
    #[arg(long, requires = "head_plan")]
    head_plan_without_change: bool,
    /// The action head is one linear layer instead of a 3-layer MLP.
    #[arg(long)]
    head_linear: bool,
    /// With --head-plan and --head-track-norm: std of the Gaussian noise added in training to
    /// the head's standardised plan input (robustness to the planner's errors; 0 = off).
    #[arg(long, default_value_t = 0.0, requires_all = ["head_plan", "head_track_norm"])]
    head_plan_noise: f32,
    /// With --head-plan-summary: the horizon steps (1..horizon, increasing, comma-separated)
    /// whose group summary the head reads, e.g. 3,7,15; default: every step.
    #[arg(long, value_delimiter = ',', requires = "head_plan_summary")]
    head_plan_steps: Vec<usize>,
    /// With --head-plan-summary: the groups (indices, comma-separated) whose summary the head
    /// reads; SAMTM's are 0 gripper, 1 tool, 2 cube, 3 wrist grid, ATM's one grid per view.
    /// Default: every group.
    #[arg(long, value_delimiter = ',', requires = "head_plan_summary")]
    head_plan_read_groups: Vec<usize>,
    /// With --head-plan-summary: the head also reads where each mask group's centroid lies
    /// now relative to its view's first group (SAMTM's tool and cube against the gripper on
    /// the external view); a grid view adds nothing.
    #[arg(long, requires = "head_plan_summary")]
    head_plan_relative: bool,
    /// Floor of the action std in the normalisation (default 0.01, as for proprio).
    #[arg(long, default_value_t = 0.01)]
    min_action_std: f32,
    #[command(flatten)]
    opts: LoopOpts,
}

fn read_json<T: serde::de::DeserializeOwned>(path: &PathBuf) -> anyhow::Result<T> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    serde_json::from_str(&text).with_context(|| format!("parsing {}", path.display()))
}

fn planner_config(cmd: &PlannerCmd) -> anyhow::Result<CheckpointConfig> {
    let preset: Preset = cmd.preset.parse()?;
    let variant: Variant = cmd.variant.parse()?;
    if variant == Variant::Bc {
        bail!(
            "--variant bc needs no planner (its tracks are zeros); train an samtm or atm planner"
        );
    }
    let mut cfg = CheckpointConfig::for_preset(preset, variant);
    if let Some(p) = &cmd.sampling {
        cfg.sampling = read_json::<SamplingConfig>(p)?;
    }
    if let Some(p) = &cmd.dims {
        let dims: PlannerConfig = read_json(p)?;
        cfg.image_size = dims.image_size;
        cfg.policy.image_size = dims.image_size;
        cfg.policy.horizon = dims.horizon;
        cfg.policy.task_dim = dims.task_dim;
        cfg.planner = dims;
    }
    // The views come from the data.
    let set = EpisodeSet::open_dir(&cmd.data, Some(1))?;
    cfg.views = set
        .views
        .iter()
        .map(|v| ViewSpec {
            name: v.name.clone(),
            role: v.role,
        })
        .collect();
    cfg.policy.num_views = cfg.views.len();
    cfg.policy.num_points = cfg.sampling.points_per_view as usize;
    cfg.planner.num_points = cfg.sampling.points_per_view as usize;
    Ok(cfg)
}

/// `NAME=FACTOR` of `--class-weight`.
fn parse_class_weight(s: &str) -> Result<(String, f32), String> {
    let (name, w) = s
        .rsplit_once('=')
        .ok_or_else(|| format!("{s:?}: expected NAME=FACTOR, e.g. gripper=4"))?;
    let w: f32 = w
        .parse()
        .map_err(|e| format!("{s:?}: the factor {w:?} is not a number ({e})"))?;
    Ok((name.to_owned(), w))
}

fn run_planner(cmd: PlannerCmd) -> anyhow::Result<()> {
    let config = planner_config(&cmd)?;
    let mut args = PlannerArgs::new(cmd.data.clone(), config, cmd.opts.loop_config(3e-4, 10.0));
    args.batch = cmd.batch;
    args.samplings_per_image = cmd.samplings_per_image;
    args.val_fraction = cmd.val_fraction;
    args.max_val_samples = cmd.max_val_samples;
    args.max_episodes = cmd.max_episodes;
    args.init = cmd.init.clone();
    args.class_weights = cmd.class_weight.clone();
    args.augment = cmd.opts.augment();
    let report = train_planner(args, &cmd.out, cmd.opts.run_options())?;
    println!(
        "planner: {} steps in {:.0} s; validation track MSE {} (points standing still: {}), recon MSE {}",
        report.run.steps,
        report.run.elapsed_s,
        fmt(report.val_track_mse),
        fmt(report.val_still_mse),
        fmt(report.val_recon_mse)
    );
    if let Some(val) = &report.run.final_val {
        print_planner_validation(val);
    }
    println!("wrote {}", cmd.out.display());
    Ok(())
}

fn run_policy(cmd: PolicyCmd) -> anyhow::Result<()> {
    let variant: Variant = cmd.variant.parse()?;
    let mut args = PolicyArgs::new(
        cmd.data.clone(),
        cmd.planner.clone(),
        variant,
        cmd.opts.loop_config(5e-4, 100.0),
    );
    args.demos = cmd.demos;
    args.val_episodes = cmd.val_episodes;
    args.batch = cmd.batch;
    args.window = cmd.window;
    args.max_val_windows = cmd.max_val_windows;
    args.hidden_proprio_groups = cmd.hide_proprio_group;
    args.head_proprio = cmd.head_proprio;
    args.track_samplings = cmd.track_samplings;
    args.oracle_tracks = cmd.oracle_tracks;
    args.oracle_tracks_in_training = cmd.oracle_tracks_in_training;
    args.pseudo_labels = cmd.pseudo_labels.clone();
    args.pseudo_videos = cmd.pseudo_videos;
    args.head_track_norm = cmd.head_track_norm;
    args.spatial_token_norm = cmd.spatial_token_norm;
    args.head_plan = cmd.head_plan;
    args.head_plan_summary = cmd.head_plan_summary;
    args.head_plan_height = cmd.head_plan_height;
    args.head_linear = cmd.head_linear;
    args.head_plan_without_change = cmd.head_plan_without_change;
    args.head_plan_noise = cmd.head_plan_noise;
    args.head_plan_steps = cmd.head_plan_steps.clone();
    args.head_plan_read_groups = cmd.head_plan_read_groups.clone();
    args.head_plan_relative = cmd.head_plan_relative;
    args.min_action_std = cmd.min_action_std;
    args.augment = cmd.opts.augment();
    if let Some(p) = &cmd.dims {
        args.policy = Some(read_json::<PolicyConfig>(p)?);
    }
    let report = train_policy(args, &cmd.out, cmd.opts.run_options())?;
    println!(
        "policy ({:?}): {} steps in {:.0} s; validation action MSE {} (mean action: {}; \
         another window's images: {}{}) [normalised units]",
        report.config.variant,
        report.run.steps,
        report.run.elapsed_s,
        fmt(report.val_action_mse),
        fmt(report.val_mean_action_mse),
        fmt(report.val_swapped_images_mse),
        report
            .val_swapped_tracks_mse
            .map_or_else(String::new, |v| format!(
                "; another window's tracks: {v:.6}"
            ))
    );
    println!("wrote checkpoint {}", cmd.out.display());
    Ok(())
}

/// The planner's validation figures beyond the headline: moving points, first step, groups.
fn print_planner_validation(val: &samtm_train::train_loop::ValLoss) {
    let part = |name: &str| fmt(val.part(name));
    println!(
        "planner: all points: track MSE {} (standing still: {}); first-step MSE {}",
        part("track_mse"),
        part("still_track_mse"),
        part("start_track_mse")
    );
    println!(
        "planner: moving points: track MSE {} (standing still: {}); displacement from the first step {} (no motion: {})",
        part("moving_track_mse"),
        part("moving_still_track_mse"),
        part("moving_displacement_mse"),
        part("moving_still_track_mse"),
    );
    for (name, mse) in &val.parts {
        if let Some(group) = name.strip_prefix("group_displacement_mse:") {
            let base = val.part(&format!("group_no_motion_displacement_mse:{group}"));
            // A share of a motion that is not there is noise over noise (the fingers in the
            // wrist view do not move in y): below 1e-8 (0.013 px RMS at 128 px) it is n/a.
            let share = |mse: f64, base: Option<f64>| {
                base.filter(|b| *b > 1e-8).map_or_else(
                    || "n/a".into(),
                    |b| format!("{:.0} %", 100.0 * (1.0 - mse / b)),
                )
            };
            let axis = |a: &str| {
                let mse = val.part(&format!("group_displacement_mse_{a}:{group}"));
                let base = val.part(&format!("group_no_motion_displacement_mse_{a}:{group}"));
                mse.map_or_else(|| "n/a".into(), |m| share(m, base))
            };
            println!(
                "planner: group {group}: mean displacement MSE {mse:.6} (no motion: {}; motion predicted: {}; \
                 image x / y: {} / {})",
                fmt(base),
                share(*mse, base),
                axis("x"),
                axis("y")
            );
        }
    }
}

fn fmt(v: Option<f64>) -> String {
    v.map_or_else(
        || "n/a (no validation episodes)".into(),
        |x| format!("{x:.6}"),
    )
}

fn main() -> anyhow::Result<()> {
    if std::env::var_os("MIMALLOC_PURGE_DELAY").is_none() {
        keep_freed_pages();
    }
    // candle 0.11 runs its element-wise ops on its own barrier pool, one caller at a time
    // (a mutex): the shards of a step (`--shards`) then waited on each other, spinning, and
    // two shards were slower than one graph. With one candle thread those ops run inline on
    // each shard's thread (GEMMs and samtm's kernels still use the rayon pool). Set before
    // any candle call, while this is the only thread.
    if std::env::var_os("CANDLE_NUM_THREADS").is_none() {
        std::env::set_var("CANDLE_NUM_THREADS", "1");
    }
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info")),
        )
        .with_writer(std::io::stderr)
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .init();
    match Cli::parse().command {
        Command::Planner(cmd) => run_planner(cmd),
        Command::Policy(cmd) => run_policy(cmd),
        Command::ScorePlanner(cmd) => {
            let val = samtm_train::planner::score_planner(&cmd.planner, cmd.data, cmd.episodes)?;
            println!("planner {}:", cmd.planner.display());
            print_planner_validation(&val);
            Ok(())
        }
        Command::Bench(args) => Ok(samtm_train::bench::run(&args)?),
    }
}
