//! `samtm-train bench`: training samples per second of the planner and the policy, candle
//! (this crate's optimiser and loss) against the PyTorch reference (`tools/reference`, via
//! `train/bench/train_reference.py`), same dimensions and batch, in the same run.
//!
//! A planner sample is one (frame, query set); a policy sample is one window step (a batch of
//! B windows of W steps is B x W samples). The policy is given tracks in both implementations
//! (training caches the frozen planner's tracks).

use std::ops::Range;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Instant;

use candle_core::{DType, Device, Tensor};
use samtm_models::{
    PlannerConfig, PolicyConfig, PolicyWindowInput, Preset, TrackPlanner, TrackPolicy, Variant,
};

use crate::error::TrainError;
use crate::model_init::{seeded_varmap, trainable_vars};
use crate::optim::{AdamW, AdamWConfig};
use crate::run_dir::read_json;
use crate::shards;
use crate::train_loop::BatchLoss;

/// Command-line options of `samtm-train bench`.
#[derive(Debug, Clone, clap::Args)]
pub struct BenchArgs {
    #[arg(long, default_value = "samtm-small")]
    pub preset: String,
    /// Planner batch (frames).
    #[arg(long, default_value_t = 16)]
    pub batch: usize,
    /// Policy batch (windows); samples = batch x window.
    #[arg(long, default_value_t = 4)]
    pub policy_batch: usize,
    #[arg(long, default_value_t = 10)]
    pub window: usize,
    #[arg(long, default_value_t = 5)]
    pub iters: usize,
    #[arg(long, default_value_t = 2)]
    pub warmup: usize,
    /// Python with torch for the baseline.
    #[arg(long)]
    pub python: Option<PathBuf>,
    /// Torch threads for the baseline (candle uses every core).
    #[arg(long, default_value_t = 2)]
    pub threads: usize,
    /// Planner dimensions (a JSON file as `samtm-train planner --dims` takes) instead of the
    /// preset's, e.g. the Table 1 planner `docs/results/table1/planner_wide_noreg.json`.
    #[arg(long)]
    pub planner_dims: Option<PathBuf>,
    /// Policy dimensions (a JSON file as `samtm-train policy --dims` takes) instead of the
    /// preset's.
    #[arg(long)]
    pub policy_dims: Option<PathBuf>,
    /// Shards per step (the batch split along its first dimension, each shard's forward and
    /// backward on its own thread, as `samtm-train planner/policy --shards`); a list gives one
    /// candle row per count, in the same run (0: one per compute thread, the trainers' default).
    #[arg(long, value_delimiter = ',', default_value = "0")]
    pub shards: Vec<usize>,
    /// Rounds of (candle, then PyTorch), each with its own ratio, and their median: the host's
    /// speed drifts between the two halves of one round.
    #[arg(long, default_value_t = 1)]
    pub rounds: usize,
}

/// One measured network.
#[derive(Debug, Clone, PartialEq)]
pub struct BenchFigure {
    pub net: String,
    pub samples_per_s: f64,
    pub step_ms: f64,
    pub batch: usize,
}

fn time_steps(
    warmup: usize,
    iters: usize,
    mut step: impl FnMut() -> Result<(), TrainError>,
) -> Result<f64, TrainError> {
    for _ in 0..warmup {
        step()?;
    }
    let t0 = Instant::now();
    for _ in 0..iters.max(1) {
        step()?;
    }
    Ok(t0.elapsed().as_secs_f64() / iters.max(1) as f64)
}

/// Candle planner training step time (seconds) at batch `b`, run as `shards` shards.
pub fn candle_planner(
    cfg: &PlannerConfig,
    b: usize,
    shards: usize,
    warmup: usize,
    iters: usize,
) -> Result<f64, TrainError> {
    let dev = Device::Cpu;
    let (varmap, net) = seeded_varmap(0, &dev, |vb| TrackPlanner::new(cfg, vb))?;
    let mut opt = AdamW::new(trainable_vars(&varmap)?, AdamWConfig::default())?;
    let image = (Tensor::rand(0f32, 1f32, (b, 3, cfg.image_size, cfg.image_size), &dev)? * 255.0)?;
    let points = Tensor::rand(0f32, 1f32, (b, cfg.num_points, 2), &dev)?;
    let task = Tensor::zeros((b, cfg.task_dim), DType::F32, &dev)?;
    let target = Tensor::rand(0f32, 1f32, (b, cfg.horizon, cfg.num_points, 2), &dev)?;
    let patches = net.target_patches(&image)?;
    let ranges = shards::split_rows(b, shards::resolve(shards));
    let vars = opt.var_tensors();
    let rows = |t: &Tensor, r: &Range<usize>| t.narrow(0, r.start, r.len());
    time_steps(warmup, iters, || {
        let step = shards::run(&ranges, 0, &vars, |r| {
            let share = r.len() as f64 / b as f64;
            let out = net.forward(
                &rows(&image, &r)?,
                &rows(&points, &r)?,
                &rows(&task, &r)?,
                true,
                true,
            )?;
            let track = (&out.tracks - rows(&target, &r)?)?.sqr()?.mean_all()?;
            let recon = match &out.recon {
                Some(x) => (x - rows(&patches, &r)?)?.sqr()?.mean_all()?,
                None => Tensor::new(0f32, &dev)?,
            };
            let loss = (((track * 10.0)? + recon)? * share)?;
            Ok(BatchLoss {
                loss,
                parts: Vec::new(),
                samples: r.len(),
            })
        })?;
        opt.step_summed(&step.grads, 1e-4)?;
        Ok(())
    })
}

/// Candle policy training step time (seconds) for `b` windows of `w` steps, tracks given, run
/// as `shards` shards of windows.
pub fn candle_policy(
    cfg: &PolicyConfig,
    b: usize,
    w: usize,
    shards: usize,
    warmup: usize,
    iters: usize,
) -> Result<f64, TrainError> {
    let dev = Device::Cpu;
    let (varmap, net) = seeded_varmap(1, &dev, |vb| TrackPolicy::new(cfg, vb))?;
    let clip = AdamWConfig {
        clip_norm: Some(100.0),
        ..AdamWConfig::default()
    };
    let mut opt = AdamW::new(trainable_vars(&varmap)?, clip)?;
    let s = cfg.image_size;
    let images = (0..cfg.num_views)
        .map(|_| Tensor::rand(0f32, 1f32, (b, w, 3, s, s), &dev)?.affine(255.0, 0.0))
        .collect::<Result<Vec<_>, _>>()?;
    let tracks = if cfg.zero_tracks {
        Vec::new()
    } else {
        (0..cfg.num_views)
            .map(|v| {
                Tensor::rand(
                    0f32,
                    1f32,
                    (b, w, cfg.horizon, cfg.points_of_view(v), 2),
                    &dev,
                )
            })
            .collect::<Result<Vec<_>, _>>()?
    };
    let proprio = cfg
        .proprio_dims
        .iter()
        .map(|&d| Tensor::randn(0f32, 1f32, (b, w, d), &dev))
        .collect::<Result<Vec<_>, _>>()?;
    let task = Tensor::zeros((b, cfg.task_dim), DType::F32, &dev)?;
    let target = Tensor::randn(0f32, 1f32, (b, w, cfg.chunk, cfg.action_dim), &dev)?;
    let ranges = shards::split_rows(b, shards::resolve(shards));
    let vars = opt.var_tensors();
    let rows = |ts: &[Tensor], r: &Range<usize>| -> Result<Vec<Tensor>, TrainError> {
        Ok(ts
            .iter()
            .map(|t| t.narrow(0, r.start, r.len()))
            .collect::<Result<_, _>>()?)
    };
    time_steps(warmup, iters, || {
        let step = shards::run(&ranges, 0, &vars, |r| {
            let share = r.len() as f64 / b as f64;
            let (images, tracks, proprio) =
                (rows(&images, &r)?, rows(&tracks, &r)?, rows(&proprio, &r)?);
            let input = PolicyWindowInput {
                images: &images,
                tracks: &tracks,
                proprio: &proprio,
                prev_proprio: &[],
                task: &task.narrow(0, r.start, r.len())?,
            };
            let out = net.forward_window(&input, true)?;
            let loss = ((out - target.narrow(0, r.start, r.len())?)?
                .sqr()?
                .mean_all()?
                * share)?;
            Ok(BatchLoss {
                loss,
                parts: Vec::new(),
                samples: r.len() * w,
            })
        })?;
        opt.step_summed(&step.grads, 5e-4)?;
        Ok(())
    })
}

fn default_python() -> Option<PathBuf> {
    let home = std::env::var_os("HOME")?;
    let p = Path::new(&home).join(".cache/samtm/venv/bin/python");
    p.is_file().then_some(p)
}

fn reference_script() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("bench/train_reference.py")
}

/// Runs the PyTorch baseline; the inner `Err` says why it was skipped.
fn pytorch(
    args: &BenchArgs,
    planner: &PlannerConfig,
    policy: &PolicyConfig,
) -> Result<Result<Vec<BenchFigure>, String>, TrainError> {
    let Some(python) = args.python.clone().or_else(default_python) else {
        return Ok(Err("no Python found at ~/.cache/samtm/venv/bin/python (pass --python); run integrations/maniskill/setup --python-only".into()));
    };
    let script = reference_script();
    if !script.is_file()
        || !script
            .parent()
            .is_some_and(|p| p.join("../../tools/reference/samtm_ref").is_dir())
    {
        return Ok(Err(format!(
            "the PyTorch reference is absent ({} or tools/reference/samtm_ref missing)",
            script.display()
        )));
    }
    let out = Command::new(&python)
        .arg(&script)
        .args(["--planner", &to_json(planner)?])
        .args(["--policy", &to_json(policy)?])
        .args(["--batch", &args.batch.to_string()])
        .args(["--policy-batch", &args.policy_batch.to_string()])
        .args(["--window", &args.window.to_string()])
        .args(["--iters", &args.iters.to_string()])
        .args(["--warmup", &args.warmup.to_string()])
        .args(["--threads", &args.threads.to_string()])
        .output()
        .map_err(|source| TrainError::Io {
            path: python.clone(),
            source,
        })?;
    if !out.status.success() {
        return Ok(Err(format!(
            "the PyTorch baseline failed ({}): {}",
            out.status,
            String::from_utf8_lossy(&out.stderr)
                .lines()
                .last()
                .unwrap_or("")
        )));
    }
    let mut figures = Vec::new();
    for line in String::from_utf8_lossy(&out.stdout).lines() {
        let v: serde_json::Value = match serde_json::from_str(line) {
            Ok(v) => v,
            Err(_) => continue,
        };
        figures.push(BenchFigure {
            net: v["net"].as_str().unwrap_or("?").to_owned(),
            samples_per_s: v["samples_per_s"].as_f64().unwrap_or(f64::NAN),
            step_ms: v["step_ms"].as_f64().unwrap_or(f64::NAN),
            batch: v["batch"].as_u64().unwrap_or(0) as usize,
        });
    }
    Ok(Ok(figures))
}

/// Serialises a config for the Python side.
fn to_json<T: serde::Serialize>(v: &T) -> Result<String, TrainError> {
    serde_json::to_string(v).map_err(|source| TrainError::Json {
        path: PathBuf::from("<bench config>"),
        source,
    })
}

/// One round: the candle figures, then PyTorch's; prints the table and returns candle /
/// PyTorch per candle row.
fn one_round(
    args: &BenchArgs,
    planner: &PlannerConfig,
    policy: &PolicyConfig,
    window: usize,
) -> Result<Vec<(String, f64)>, TrainError> {
    let mut candle = Vec::new();
    let mut ratios = Vec::new();
    // One row per shard count, named by it when there are several.
    let label = |net: &str, n: usize| match (args.shards.len(), n) {
        (1, _) => net.to_owned(),
        (_, 0) => format!("{net}/auto"),
        _ => format!("{net}/{n}"),
    };
    for &n in &args.shards {
        let tp = candle_planner(planner, args.batch, n, args.warmup, args.iters)?;
        candle.push(BenchFigure {
            net: label("planner", n),
            samples_per_s: args.batch as f64 / tp,
            step_ms: tp * 1e3,
            batch: args.batch,
        });
    }
    for &n in &args.shards {
        let tq = candle_policy(
            policy,
            args.policy_batch,
            window,
            n,
            args.warmup,
            args.iters,
        )?;
        candle.push(BenchFigure {
            net: label("policy", n),
            samples_per_s: (args.policy_batch * window) as f64 / tq,
            step_ms: tq * 1e3,
            batch: args.policy_batch * window,
        });
    }
    let reference = pytorch(args, planner, policy)?;
    println!(
        "{:<12} {:>8} {:>16} {:>12} {:>16} {:>12} {:>8}",
        "net", "batch", "candle samples/s", "candle ms", "torch samples/s", "torch ms", "ratio"
    );
    for c in &candle {
        let r = reference.as_ref().ok().and_then(|v| {
            v.iter()
                .find(|f| c.net.split('/').next() == Some(f.net.as_str()))
        });
        match r {
            Some(r) => {
                let ratio = c.samples_per_s / r.samples_per_s;
                ratios.push((c.net.clone(), ratio));
                println!(
                    "{:<12} {:>8} {:>16.1} {:>12.1} {:>16.1} {:>12.1} {:>7.2}x",
                    c.net, c.batch, c.samples_per_s, c.step_ms, r.samples_per_s, r.step_ms, ratio
                )
            }
            None => println!(
                "{:<12} {:>8} {:>16.1} {:>12.1} {:>16} {:>12} {:>8}",
                c.net, c.batch, c.samples_per_s, c.step_ms, "-", "-", "-"
            ),
        }
    }
    if let Err(reason) = reference {
        println!("PyTorch baseline skipped: {reason}");
    }
    Ok(ratios)
}

/// The median of sorted values (the mean of the middle two for an even count).
fn median(sorted: &[f64]) -> f64 {
    let n = sorted.len();
    match n {
        0 => f64::NAN,
        _ if n % 2 == 1 => sorted[n / 2],
        _ => (sorted[n / 2 - 1] + sorted[n / 2]) / 2.0,
    }
}

/// `samtm-train bench`.
pub fn run(args: &BenchArgs) -> Result<(), TrainError> {
    let preset: Preset = args.preset.parse()?;
    let planner = match &args.planner_dims {
        Some(p) => read_json(p)?,
        None => preset.planner(),
    };
    let mut policy = match &args.policy_dims {
        Some(p) => read_json(p)?,
        None => preset.policy(Variant::Samtm),
    };
    let window = args.window.clamp(1, policy.window);
    policy.window = policy.window.max(window);
    println!(
        "samtm-train bench: preset {preset}{}, planner batch {}, policy batch {} windows x {window} steps, {} iterations after {} warm-up, {} CPU threads (candle), {} (torch)",
        match (&args.planner_dims, &args.policy_dims) {
            (None, None) => String::new(),
            _ => format!(
                " (planner {} x {}, policy spatial {} x {})",
                planner.width, planner.depth, policy.spatial_width, policy.spatial_depth
            ),
        },
        args.batch,
        args.policy_batch,
        args.iters,
        args.warmup,
        std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1),
        args.threads
    );
    let mut all: Vec<(String, f64)> = Vec::new();
    for round in 1..=args.rounds.max(1) {
        if args.rounds > 1 {
            println!("round {round} of {}", args.rounds);
        }
        all.extend(one_round(args, &planner, &policy, window)?);
    }
    if args.rounds > 1 {
        let mut nets: Vec<&str> = all.iter().map(|(n, _)| n.as_str()).collect();
        nets.sort_unstable();
        nets.dedup();
        for net in nets {
            let mut r: Vec<f64> = all.iter().filter(|(n, _)| n == net).map(|p| p.1).collect();
            r.sort_by(f64::total_cmp);
            let list = r
                .iter()
                .map(|x| format!("{x:.2}"))
                .collect::<Vec<_>>()
                .join(", ");
            println!(
                "{net}: candle / PyTorch over {} rounds: median {:.2}x (each: {list})",
                r.len(),
                median(&r)
            );
        }
    }
    Ok(())
}
