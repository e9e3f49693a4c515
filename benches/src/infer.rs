//! `samtm-bench infer`: planner, policy and full-step latency of a preset, candle vs the
//! PyTorch reference on the same weights (a freshly initialised checkpoint saved to a
//! temporary directory and read by `tools/reference/bench_reference.py`).

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Instant;

use anyhow::{bail, Context};
use candle_core::{Device, Tensor};
use samtm_models::{Checkpoint, PolicyHistory, PolicyStepInput, Preset, Variant};

/// Arguments of `samtm-bench infer`.
#[derive(Debug, clap::Args)]
pub struct InferArgs {
    /// Preset: atm | samtm-small.
    #[arg(long, default_value = "samtm-small")]
    pub preset: String,
    /// Variant: samtm | atm | bc (bc zeroes the tracks and adds the language token); samtm is
    /// what the shipped checkpoint serves.
    #[arg(long, default_value = "samtm")]
    pub variant: String,
    /// One JSON object per line: {preset, stage, impl, p50_ms, p99_ms}.
    #[arg(long)]
    pub json: bool,
    /// Timed iterations per stage (after the warm-up).
    #[arg(long, default_value_t = 50)]
    pub iters: usize,
    /// Warm-up iterations per stage.
    #[arg(long, default_value_t = 5)]
    pub warmup: usize,
    /// Batch size (sessions).
    #[arg(long, default_value_t = 1)]
    pub batch: usize,
    /// Skip the PyTorch reference.
    #[arg(long)]
    pub no_pytorch: bool,
    /// Python with torch (default: ~/.cache/samtm/venv/bin/python).
    #[arg(long)]
    pub python: Option<PathBuf>,
}

#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
struct Row {
    preset: String,
    stage: String,
    #[serde(rename = "impl")]
    implementation: String,
    p50_ms: f64,
    p99_ms: f64,
}

fn percentile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let i = ((q / 100.0) * (sorted.len() - 1) as f64).round() as usize;
    sorted[i.min(sorted.len() - 1)]
}

fn time_it(
    warmup: usize,
    iters: usize,
    mut f: impl FnMut() -> anyhow::Result<()>,
) -> anyhow::Result<(f64, f64)> {
    for _ in 0..warmup {
        f()?;
    }
    let mut ms = Vec::with_capacity(iters);
    for _ in 0..iters {
        let t0 = Instant::now();
        f()?;
        ms.push(t0.elapsed().as_secs_f64() * 1e3);
    }
    ms.sort_by(f64::total_cmp);
    Ok((percentile(&ms, 50.0), percentile(&ms, 99.0)))
}

/// Deterministic pseudo-random inputs in the value ranges the networks see.
struct Inputs {
    images: Vec<Tensor>,
    points: Vec<Tensor>,
    proprio: Vec<Tensor>,
    task: Tensor,
}

fn inputs(ck: &Checkpoint, b: usize) -> anyhow::Result<Inputs> {
    let dev = Device::Cpu;
    let p = &ck.config.policy;
    let s = p.image_size;
    let mut images = Vec::new();
    for v in 0..p.num_views {
        let t = Tensor::arange(0f32, (b * 3 * s * s) as f32, &dev)?.reshape((b, 3, s, s))?;
        images.push((t * (0.731 + v as f64))?.sin()?.affine(127.0, 128.0)?);
    }
    let mut points = Vec::new();
    for v in 0..p.num_views {
        let n = p.points_of_view(v);
        let flat: Vec<f32> = samtm_models::double_grid(n).into_iter().flatten().collect();
        points.push(Tensor::from_vec(flat, (1, n, 2), &dev)?.repeat((b, 1, 1))?);
    }
    let proprio = p
        .proprio_dims
        .iter()
        .map(|&d| Ok((Tensor::arange(0f32, (b * d) as f32, &dev)?.reshape((b, d))? * 0.1)?.sin()?))
        .collect::<anyhow::Result<Vec<_>>>()?;
    let task = (Tensor::arange(0f32, (b * p.task_dim) as f32, &dev)?.reshape((b, p.task_dim))?
        * 0.01)?
        .cos()?;
    Ok(Inputs {
        images,
        points,
        proprio,
        task,
    })
}

/// The planner on every view as one batch (views sharing a point count are stacked).
fn plan(ck: &Checkpoint, x: &Inputs) -> anyhow::Result<Vec<Tensor>> {
    let b = x.task.dim(0)?;
    let v = x.images.len();
    let same_n = x.points.windows(2).all(|w| w[0].dims() == w[1].dims());
    if !same_n {
        return x
            .images
            .iter()
            .zip(&x.points)
            .map(|(img, pts)| Ok(ck.planner.forward(img, pts, &x.task, false, false)?.tracks))
            .collect();
    }
    let images = Tensor::cat(&x.images, 0)?;
    let points = Tensor::cat(&x.points, 0)?;
    let task = x.task.repeat((v, 1))?;
    let tracks = ck
        .planner
        .forward(&images, &points, &task, false, false)?
        .tracks;
    (0..v).map(|i| Ok(tracks.narrow(0, i * b, b)?)).collect()
}

fn bench_candle(ck: &Checkpoint, args: &InferArgs, preset: &str) -> anyhow::Result<Vec<Row>> {
    let x = inputs(ck, args.batch)?;
    let tracks = plan(ck, &x)?;
    // Steady state: every step sees a full window of history.
    let mut full = vec![PolicyHistory::new(); args.batch];
    for _ in 0..ck.config.policy.window.saturating_sub(1) {
        policy_step(ck, &x, &tracks, &mut full)?;
    }
    let row = |stage: &str, (p50, p99): (f64, f64)| Row {
        preset: preset.to_string(),
        stage: stage.to_string(),
        implementation: "candle".into(),
        p50_ms: p50,
        p99_ms: p99,
    };
    let planner = time_it(args.warmup, args.iters, || {
        plan(ck, &x)?;
        Ok(())
    })?;
    let policy = time_it(args.warmup, args.iters, || {
        let mut h = full.clone();
        policy_step(ck, &x, &tracks, &mut h)?;
        Ok(())
    })?;
    let step = time_it(args.warmup, args.iters, || {
        let mut h = full.clone();
        let t = plan(ck, &x)?;
        policy_step(ck, &x, &t, &mut h)?;
        Ok(())
    })?;
    Ok(vec![
        row("planner", planner),
        row("policy", policy),
        row("step", step),
    ])
}

fn policy_step(
    ck: &Checkpoint,
    x: &Inputs,
    tracks: &[Tensor],
    h: &mut [PolicyHistory],
) -> anyhow::Result<Tensor> {
    let input = PolicyStepInput {
        images: &x.images,
        tracks,
        proprio: &x.proprio,
        task: &x.task,
    };
    Ok(ck.policy.step(&input, h)?)
}

fn default_python() -> Option<PathBuf> {
    std::env::var_os("HOME").map(|h| PathBuf::from(h).join(".cache/samtm/venv/bin/python"))
}

fn repo_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .map(Path::to_path_buf)
        .unwrap_or_else(|| PathBuf::from("."))
}

/// Runs the reference benchmark; `Ok(Err(reason))` when it cannot run here.
fn bench_pytorch(
    ckpt_dir: &Path,
    args: &InferArgs,
    preset: &str,
) -> anyhow::Result<Result<Vec<Row>, String>> {
    let python = match args.python.clone().or_else(default_python) {
        Some(p) if p.exists() => p,
        Some(p) => return Ok(Err(format!("no Python venv at {}", p.display()))),
        None => return Ok(Err("HOME is not set; pass --python".into())),
    };
    let script = repo_root().join("tools/reference/bench_reference.py");
    if !script.exists() {
        return Ok(Err(format!("{} not found", script.display())));
    }
    let probe = Command::new(&python)
        .args(["-c", "import torch, safetensors"])
        .output()
        .with_context(|| format!("running {}", python.display()))?;
    if !probe.status.success() {
        return Ok(Err(format!(
            "{} has no torch/safetensors",
            python.display()
        )));
    }
    let out = Command::new(&python)
        .arg(&script)
        .arg("--ckpt")
        .arg(ckpt_dir)
        .args(["--name", preset])
        .args(["--batch", &args.batch.to_string()])
        .args(["--iters", &args.iters.to_string()])
        .args(["--warmup", &args.warmup.to_string()])
        .args(["--threads", "2"])
        .output()
        .context("running bench_reference.py")?;
    if !out.status.success() {
        bail!(
            "bench_reference.py failed: {}",
            String::from_utf8_lossy(&out.stderr)
        );
    }
    let rows = String::from_utf8_lossy(&out.stdout)
        .lines()
        .filter(|l| l.trim_start().starts_with('{'))
        .map(|l| serde_json::from_str::<Row>(l).with_context(|| format!("parsing {l:?}")))
        .collect::<anyhow::Result<Vec<_>>>()?;
    Ok(Ok(rows))
}

/// Runs the inference benchmark.
pub fn run(args: &InferArgs) -> anyhow::Result<()> {
    let preset: Preset = args.preset.parse()?;
    let variant: Variant = args.variant.parse()?;
    if args.batch == 0 || args.iters == 0 {
        bail!("--batch and --iters must be > 0");
    }
    let ck = Checkpoint::init_random(preset, variant, 0)?;
    let dir = tempfile::tempdir()?;
    ck.save(dir.path())?;
    // Benchmark what a server would run: the checkpoint as loaded from disk.
    let ck = Checkpoint::load(dir.path(), &Device::Cpu)?;
    let name = preset.name();
    let threads = candle_core::utils::get_num_threads();
    if !args.json {
        println!(
            "samtm-bench infer: preset {name}, variant {}, batch {}, {} views {}x{}, {} points/view, T = {}, k = {}, {} iters, candle threads {threads}",
            args.variant,
            args.batch,
            ck.config.policy.num_views,
            ck.config.image_size,
            ck.config.image_size,
            ck.config.policy.num_points,
            ck.config.policy.horizon,
            ck.config.chunk,
            args.iters
        );
    }
    let mut rows = bench_candle(&ck, args, name)?;
    let skipped = if args.no_pytorch {
        Some("--no-pytorch".to_string())
    } else {
        match bench_pytorch(dir.path(), args, name)? {
            Ok(r) => {
                rows.extend(r);
                None
            }
            Err(reason) => Some(reason),
        }
    };
    if args.json {
        for r in &rows {
            println!("{}", serde_json::to_string(r)?);
        }
        if let Some(reason) = skipped {
            eprintln!("pytorch reference skipped: {reason}");
        }
        return Ok(());
    }
    println!(
        "{:<8} {:<8} {:>10} {:>10}",
        "stage", "impl", "p50 ms", "p99 ms"
    );
    for r in &rows {
        println!(
            "{:<8} {:<8} {:>10.3} {:>10.3}",
            r.stage, r.implementation, r.p50_ms, r.p99_ms
        );
    }
    match skipped {
        Some(reason) => println!("pytorch reference skipped: {reason}"),
        None => {
            for stage in ["planner", "policy", "step"] {
                let p50 = |imp: &str| {
                    rows.iter()
                        .find(|r| r.stage == stage && r.implementation == imp)
                        .map(|r| r.p50_ms)
                };
                if let (Some(c), Some(p)) = (p50("candle"), p50("pytorch")) {
                    println!("{stage:<8} candle/pytorch p50 ratio {:.2}", c / p);
                }
            }
        }
    }
    Ok(())
}
