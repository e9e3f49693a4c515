//! `samtm-bench act`: LeRobot ACT compute, candle vs LeRobot's PyTorch on the same weights.
//! For each camera count, `tools/lerobot/bench_act.py` (the LeRobot venv's python) writes a
//! LeRobot-default ACT folder with `save_pretrained` and times LeRobot's own path
//! (preprocessor, `predict_action_chunk`, postprocessor) at batch 1; then samtm loads the same
//! folder and times `ActPolicy::predict_chunks` (normalisation from RGB8 included) on the same
//! observation, and checks its chunk against LeRobot's (the full-size parity check).

use std::path::PathBuf;
use std::process::Command;
use std::time::Instant;

use anyhow::{bail, Context};
use candle_core::Device;
use samtm_models::act::{ActImage, ActObservation, ActPolicy};

/// Arguments of `samtm-bench act`.
#[derive(Debug, clap::Args)]
pub struct ActArgs {
    /// Camera counts to measure.
    #[arg(long, value_delimiter = ',', default_value = "2,3")]
    pub cameras: Vec<usize>,
    /// Image height.
    #[arg(long, default_value_t = 480)]
    pub height: usize,
    /// Image width.
    #[arg(long, default_value_t = 640)]
    pub width: usize,
    /// Timed iterations (after the warm-up), each side.
    #[arg(long, default_value_t = 5)]
    pub iters: usize,
    /// Warm-up iterations.
    #[arg(long, default_value_t = 1)]
    pub warmup: usize,
    /// Python with LeRobot (default: the venv of tools/lerobot/setup).
    #[arg(long)]
    pub python: Option<PathBuf>,
}

#[derive(Debug, serde::Deserialize)]
struct PyResult {
    dir: PathBuf,
    params: u64,
    torch: String,
    p50_ms: f64,
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// Runs the benchmark.
pub fn run(args: &ActArgs) -> anyhow::Result<()> {
    let python = match args.python.clone() {
        Some(p) => p,
        None => PathBuf::from(std::env::var_os("HOME").context("HOME is not set; pass --python")?)
            .join(".cache/samtm/lerobot-venv/bin/python"),
    };
    anyhow::ensure!(
        python.exists(),
        "no LeRobot python at {} (run tools/lerobot/setup, or pass --python)",
        python.display()
    );
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..");
    let script = root.join("tools/lerobot/bench_act.py");
    let tmp = tempfile::tempdir()?;
    println!(
        "ACT compute, batch 1, {}x{} images, candle threads {} (LeRobot: 2 torch threads)",
        args.width,
        args.height,
        candle_core::utils::get_num_threads()
    );
    println!("| cameras | params | LeRobot PyTorch p50 ms | samtm candle p50 ms | candle / PyTorch | max |chunk diff| |");
    println!("|---|---|---|---|---|---|");
    for &n in &args.cameras {
        let out = Command::new(&python)
            .arg(&script)
            .arg("--out")
            .arg(tmp.path())
            .args(["--cameras", &n.to_string()])
            .args([
                "--height",
                &args.height.to_string(),
                "--width",
                &args.width.to_string(),
            ])
            .args([
                "--iters",
                &args.iters.to_string(),
                "--warmup",
                &args.warmup.to_string(),
            ])
            .env("OMP_NUM_THREADS", "2")
            .output()
            .context("running bench_act.py")?;
        if !out.status.success() {
            bail!(
                "bench_act.py failed: {}",
                String::from_utf8_lossy(&out.stderr)
            );
        }
        let stdout = String::from_utf8_lossy(&out.stdout);
        let line = stdout
            .lines()
            .rev()
            .find(|l| l.starts_with('{'))
            .context("bench_act.py printed no result")?;
        let py: PyResult = serde_json::from_str(line)?;
        let policy = ActPolicy::load(&py.dir, &Device::Cpu)?;
        let fx = candle_core::safetensors::load(py.dir.join("parity.safetensors"), &Device::Cpu)?;
        let c = policy.config();
        let pixels: Vec<Vec<u8>> = c
            .cameras
            .iter()
            .map(|cam| {
                fx.get(&format!("images.{}", cam.name()))
                    .context("fixture image")?
                    .flatten_all()?
                    .to_vec1::<u8>()
                    .map_err(anyhow::Error::from)
            })
            .collect::<anyhow::Result<_>>()?;
        let state = fx
            .get("state")
            .context("fixture state")?
            .flatten_all()?
            .to_vec1::<f32>()?;
        let want = fx
            .get("chunks")
            .context("fixture chunks")?
            .flatten_all()?
            .to_vec1::<f32>()?;
        let images: Vec<ActImage> = c
            .cameras
            .iter()
            .zip(&pixels)
            .map(|(cam, p)| ActImage {
                rgb: p,
                height: cam.height,
                width: cam.width,
            })
            .collect();
        let obs = [ActObservation {
            images: &images,
            state: &state,
            env_state: &[],
        }];
        let mut chunk = Vec::new();
        let mut times = Vec::new();
        for i in 0..args.warmup + args.iters {
            let t0 = Instant::now();
            policy.predict_chunks(&obs, &mut chunk)?;
            if i >= args.warmup {
                times.push(t0.elapsed().as_secs_f64() * 1e3);
            }
        }
        let diff = chunk
            .iter()
            .zip(&want)
            .map(|(a, b)| (a - b).abs())
            .fold(0f32, f32::max);
        let ours = median(times);
        println!(
            "| {n} | {:.1} M | {:.1} | {:.1} | {:.2}x | {diff:.1e} |",
            py.params as f64 / 1e6,
            py.p50_ms,
            ours,
            ours / py.p50_ms
        );
        let _ = &py.torch;
    }
    Ok(())
}
