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
use samtm_client::{
    Client, ClientConfig, ClientWait, EpisodeOptions, Observation, StepResult, StepShape, View,
};
use samtm_models::act::{ActImage, ActObservation, ActPolicy};
use samtm_shm_schemas::payload::{TaskSpec, ViewSpec};
use samtm_shm_schemas::Stage;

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
    /// Also serve each folder with this samtm-service binary and measure the serving overhead
    /// of the Rust client (round trip minus the service's model time), copying the frames and
    /// writing them in place.
    #[arg(long)]
    pub service: Option<PathBuf>,
    /// Served steps per client mode (after 2 warm-up steps).
    #[arg(long, default_value_t = 20)]
    pub serve_steps: usize,
    /// How client and service wait, for the serving rows: `block` (both sleep on their events,
    /// the client anticipating the response: the defaults of both), `block-plain` (the same
    /// without the client's anticipation: it sleeps until notified) and/or `poll` (both spin:
    /// `serve --wait-mode poll`, `ClientWait::Poll`).
    #[arg(long, value_delimiter = ',', default_value = "block")]
    pub serve_wait: Vec<ServeWait>,
    /// The service's compute threads (`serve --threads`) for the serving rows.
    #[arg(long, default_value_t = 2)]
    pub serve_threads: usize,
}

/// How the serving rows' client and service wait.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum ServeWait {
    /// Both sleep on their events; the client wakes on a timer just before the response is
    /// due (`ClientConfig::anticipate`, the default).
    Block,
    /// Both sleep on their events; the client until the service notifies it after the send.
    BlockPlain,
    /// Both spin.
    Poll,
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
    let mut serving = Vec::new();
    let mut torch_version = String::new();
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
        torch_version = py.torch.clone();
        println!(
            "| {n} | {:.1} M | {:.1} | {:.1} | {:.2}x | {diff:.1e} |",
            py.params as f64 / 1e6,
            py.p50_ms,
            ours,
            ours / py.p50_ms
        );
        if let Some(service) = &args.service {
            let mut views: Vec<View> = c
                .cameras
                .iter()
                .zip(&pixels)
                .map(|(cam, p)| View {
                    role: samtm_service::act_engine::role_of_camera(cam.name()),
                    width: cam.width as u32,
                    height: cam.height as u32,
                    rgb: p,
                    segmentation: None,
                })
                .collect();
            // The wire order: external cameras first, each role in the config's order.
            views.sort_by_key(|v| v.role as u32);
            for &wait in &args.serve_wait {
                serving.push((
                    n,
                    serve_overhead(service, &py.dir, &views, &state, args, wait)?,
                ));
            }
        }
    }
    println!("(LeRobot on torch {torch_version})");
    if !serving.is_empty() {
        println!();
        println!("Serving overhead, Rust client (round trip minus the service's model time), us:");
        println!(
            "| cameras | wait | frames | model p50 ms | overhead p50 | p99 | of it in the service, p50 |"
        );
        println!("|---|---|---|---|---|---|---|");
        for (n, rows) in &serving {
            for r in rows {
                println!(
                    "| {n} | {:?} | {} | {:.1} | {:.0} | {:.0} | {:.0} |",
                    r.wait, r.mode, r.model_ms, r.p50_us, r.p99_us, r.service_rest_us
                );
            }
        }
    }
    Ok(())
}

/// One client mode's overhead figures.
struct Overhead {
    wait: ServeWait,
    mode: &'static str,
    model_ms: f64,
    p50_us: f64,
    p99_us: f64,
    /// The service's own time outside the model (validation, session, preprocessing,
    /// ensembling and the response), p50: part of the overhead.
    service_rest_us: f64,
}

/// Serves `dir` with `service` and steps it with the Rust client, the model every step
/// (period 1), copying the frames (`step_into`) and writing them into the loan first (untimed:
/// a camera driver would write there), both sides waiting as `wait` says.
fn serve_overhead(
    service: &std::path::Path,
    dir: &std::path::Path,
    views: &[View<'_>],
    state: &[f32],
    args: &ActArgs,
    wait: ServeWait,
) -> anyhow::Result<Vec<Overhead>> {
    let tag = format!("actbench{}", std::process::id());
    let (service_wait, client_wait, anticipate) = match wait {
        ServeWait::Block => ("blocking", ClientWait::Blocking, true),
        ServeWait::BlockPlain => ("blocking", ClientWait::Blocking, false),
        ServeWait::Poll => ("poll", ClientWait::Poll, false),
    };
    let mut child = Command::new(service)
        .args(["serve", "--checkpoint"])
        .arg(dir)
        .args(["--name", &tag, "--domain", &tag])
        .args(["--threads", &args.serve_threads.to_string()])
        .args(["--wait-mode", service_wait])
        .env("RUST_LOG", "warn")
        .stdout(std::process::Stdio::null())
        .spawn()
        .with_context(|| format!("starting {}", service.display()))?;
    let result = (|| -> anyhow::Result<Vec<Overhead>> {
        let mut client = Client::connect(ClientConfig {
            name: tag.clone(),
            domain: Some(tag.clone()),
            connect_timeout: std::time::Duration::from_secs(120),
            request_timeout: std::time::Duration::from_secs(30),
            wait: client_wait,
            anticipate,
            ..ClientConfig::default()
        })?;
        client.start_episode(EpisodeOptions {
            period: Some(1),
            ..Default::default()
        });
        let obs = Observation {
            views,
            proprio: state,
            task: Default::default(),
            want_tracks: false,
        };
        let specs: Vec<ViewSpec> = views.iter().map(|v| v.spec()).collect();
        let shape = StepShape {
            views: &specs,
            proprio_len: state.len(),
            task: TaskSpec::None,
            want_tracks: false,
        };
        let mut out = StepResult::default();
        let mut rows = Vec::new();
        for mode in ["copy", "in place"] {
            let (mut over, mut model, mut service_rest) = (Vec::new(), Vec::new(), Vec::new());
            for i in 0..args.serve_steps + 2 {
                let elapsed = if mode == "copy" {
                    client.step_into(&obs, &mut out)?;
                    out.round_trip
                } else {
                    let mut loan = client.loan_step(&shape)?;
                    for (v, view) in views.iter().enumerate() {
                        loan.rgb_mut(v)?.copy_from_slice(view.rgb);
                    }
                    loan.set_proprio(state)?;
                    let t0 = Instant::now();
                    loan.send(&mut out)?;
                    t0.elapsed()
                };
                let policy_us = f64::from(out.timings_us[Stage::Policy as usize]);
                let total_us = f64::from(out.timings_us[Stage::Total as usize]);
                if i >= 2 {
                    over.push(elapsed.as_secs_f64() * 1e6 - policy_us);
                    service_rest.push(total_us - policy_us);
                    model.push(policy_us / 1e3);
                }
            }
            over.sort_by(f64::total_cmp);
            let p99 = over[((over.len() - 1) as f64 * 0.99).round() as usize];
            rows.push(Overhead {
                wait,
                mode,
                model_ms: median(model),
                p50_us: median(over),
                p99_us: p99,
                service_rest_us: median(service_rest),
            });
        }
        Ok(rows)
    })();
    stop(&mut child);
    result
}

/// Stops the service with SIGTERM (so it ends cleanly and writes its timeline, if any), or
/// kills it after 10 s.
fn stop(child: &mut std::process::Child) {
    // SAFETY: kill(2) on our own child's pid; no memory is involved.
    #[allow(unsafe_code)]
    unsafe {
        libc::kill(child.id() as libc::pid_t, libc::SIGTERM);
    }
    let deadline = Instant::now() + std::time::Duration::from_secs(10);
    while Instant::now() < deadline {
        if let Ok(Some(_)) = child.try_wait() {
            return;
        }
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
    let _ = child.kill();
    let _ = child.wait();
}
