//! `samtm-service demo`: starts `samtm-service serve` as a child process on the default
//! checkpoint, replays an episode through the real client from this process, and prints the
//! served actions next to the recorded ones plus a latency summary.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::Duration;

use anyhow::{bail, Context};
use samtm_client::{Client, ClientConfig, ClientWait, EpisodeOptions, Observation, View};

use crate::episode_file::{EpisodeData, EpisodeSource};

/// Arguments of `demo`.
#[derive(Debug, Clone, clap::Args)]
pub struct DemoArgs {
    /// Checkpoint directory [default: the bundled assets/checkpoint, found from the working
    /// directory, $SAMTM_ASSETS or the executable's clone; an error naming the paths tried if
    /// none is there].
    #[arg(long)]
    pub checkpoint: Option<PathBuf>,
    /// Serve a freshly initialised, untrained samtm-small network instead of the bundled one.
    #[arg(long, conflicts_with = "checkpoint")]
    pub untrained: bool,
    /// Episode file (samtm-dataset safetensors) [default: the bundled
    /// assets/episode.safetensors, found as the checkpoint is].
    #[arg(long)]
    pub episode: Option<PathBuf>,
    /// Replay a synthetic episode (moving coloured blocks) instead of a recorded one.
    #[arg(long, conflicts_with = "episode")]
    pub synthetic: bool,
    /// Most steps to replay.
    #[arg(long, default_value_t = 40)]
    pub steps: usize,
    /// Client and service wait mode.
    #[arg(long, value_enum, default_value = "blocking")]
    pub wait_mode: crate::cli::WaitArg,
    /// Compute threads of the service (`serve --threads`); one client: one thread is fastest
    /// on the small preset.
    #[arg(long, default_value_t = 1)]
    pub threads: usize,
}

struct ServiceChild(Child);

impl Drop for ServiceChild {
    fn drop(&mut self) {
        // Ask for a graceful stop (SIGTERM), then make sure it is gone.
        let pid = self.0.id() as libc::pid_t;
        // SAFETY: kill(2) on the pid of a child we spawned and have not reaped yet.
        #[allow(unsafe_code)]
        unsafe {
            libc::kill(pid, libc::SIGTERM);
        }
        for _ in 0..100 {
            if let Ok(Some(_)) = self.0.try_wait() {
                return;
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// Mean absolute difference between served and recorded actions, beside two trivial
/// predictors (the zero action, and this episode's own mean action), so a reader sees at once
/// whether the policy follows the demonstration better than doing nothing.
fn agreement(pairs: &[(Vec<f32>, Vec<f32>)]) -> Option<String> {
    let dim = pairs.first()?.1.len();
    if dim == 0 || pairs.iter().any(|(s, r)| s.len() != dim || r.len() != dim) {
        return None;
    }
    let n = pairs.len() as f64;
    let mut mean = vec![0.0f64; dim];
    for (_, r) in pairs {
        for (m, &v) in mean.iter_mut().zip(r) {
            *m += v as f64 / n;
        }
    }
    let mae = |pred: &dyn Fn(usize, usize) -> f64| {
        let mut sum = 0.0;
        for (t, (_, r)) in pairs.iter().enumerate() {
            for (j, &v) in r.iter().enumerate() {
                sum += (pred(t, j) - v as f64).abs();
            }
        }
        sum / (n * dim as f64)
    };
    let served = mae(&|t, j| pairs[t].0[j] as f64);
    let zero = mae(&|_, _| 0.0);
    let episode_mean = mae(&|_, j| mean[j]);
    Some(format!(
        "served vs recorded actions ({} steps): mean |difference| {served:.4} \
         (zero action: {zero:.4}; this episode's mean action: {episode_mean:.4})",
        pairs.len()
    ))
}

fn cache_dir() -> PathBuf {
    std::env::var_os("XDG_CACHE_HOME")
        .map(PathBuf::from)
        .or_else(|| std::env::var_os("HOME").map(|h| PathBuf::from(h).join(".cache")))
        .unwrap_or_else(std::env::temp_dir)
        .join("samtm")
}

/// Where the bundled files may be, in order: `$SAMTM_ASSETS`, `./assets`, `assets/` in a
/// folder above the executable (a `target/` inside the clone), and the clone this binary was
/// built from.
fn asset_dirs() -> Vec<PathBuf> {
    let mut dirs = Vec::new();
    if let Some(d) = std::env::var_os("SAMTM_ASSETS") {
        dirs.push(PathBuf::from(d));
    }
    dirs.push(PathBuf::from("assets"));
    if let Ok(exe) = std::env::current_exe() {
        for up in exe.ancestors().skip(1) {
            dirs.push(up.join("assets"));
        }
    }
    dirs.push(Path::new(env!("CARGO_MANIFEST_DIR")).join("../assets"));
    dirs
}

/// The first existing `<assets>/<rel>` or an error that names every path tried.
fn find_bundled(rel: &str, marker: &str, flag: &str) -> anyhow::Result<PathBuf> {
    find_in(&asset_dirs(), rel, marker, flag)
}

/// [`find_bundled`] over the given asset folders: `<dir>/<rel>` holding `marker` (a folder),
/// or being a file when `marker` is empty.
fn find_in(dirs: &[PathBuf], rel: &str, marker: &str, flag: &str) -> anyhow::Result<PathBuf> {
    let tried: Vec<PathBuf> = dirs.iter().map(|d| d.join(rel)).collect();
    if let Some(found) = tried
        .iter()
        .find(|p| p.join(marker).exists() || (marker.is_empty() && p.is_file()))
    {
        return Ok(found.clone());
    }
    let list: Vec<String> = tried.iter().map(|p| format!("  {}", p.display())).collect();
    bail!(
        "the bundled {rel} was not found; tried:\n{}\npass {flag} PATH, or set SAMTM_ASSETS to the repository's assets/ folder",
        list.join("\n")
    )
}

/// The checkpoint to serve: `--checkpoint`, `--untrained` (a fresh network, said loudly), or
/// the bundled one; never a silent fallback.
fn resolve_checkpoint(args: &DemoArgs) -> anyhow::Result<(PathBuf, bool)> {
    if let Some(dir) = &args.checkpoint {
        return Ok((dir.clone(), true));
    }
    if args.untrained {
        let dir = cache_dir().join("demo-checkpoint-samtm-small");
        if !dir.join(samtm_models::CONFIG_FILE).exists() {
            crate::cli::init_checkpoint(&dir, "samtm-small", "samtm", 0)
                .with_context(|| format!("writing a fresh checkpoint to {}", dir.display()))?;
        }
        return Ok((dir, false));
    }
    Ok((
        find_bundled("checkpoint", samtm_models::CONFIG_FILE, "--checkpoint")?,
        true,
    ))
}

fn percentile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return 0.0;
    }
    let idx = ((sorted.len() as f64 * q).ceil() as usize).clamp(1, sorted.len()) - 1;
    sorted[idx]
}

fn fmt_vec(v: &[f32], n: usize) -> String {
    let shown: Vec<String> = v.iter().take(n).map(|x| format!("{x:+.3}")).collect();
    format!("[{}]", shown.join(" "))
}

/// Runs the demo.
pub fn run(args: &DemoArgs) -> anyhow::Result<()> {
    let (checkpoint, trained) = resolve_checkpoint(args)?;
    let source = match &args.episode {
        Some(p) => EpisodeSource::File(p.clone()),
        None if args.synthetic => EpisodeSource::Synthetic,
        None => EpisodeSource::File(find_bundled("episode.safetensors", "", "--episode")?),
    };
    let config = samtm_models::CheckpointConfig::read(&checkpoint)?;
    let episode = EpisodeData::load(&source, &config, args.steps)?;

    println!("samtm demo");
    println!(
        "  checkpoint: {} ({} {:?})",
        checkpoint.display(),
        config.preset_name(),
        config.variant
    );
    if !trained {
        println!(
            "  NOTE: --untrained: a FRESHLY INITIALISED samtm-small network; its actions are not"
        );
        println!("        meaningful.");
    }
    match &source {
        EpisodeSource::File(p) => {
            println!("  episode:    {} ({} steps)", p.display(), episode.steps)
        }
        EpisodeSource::Synthetic => {
            println!("  episode:    SYNTHETIC ({} steps of moving coloured blocks; --synthetic, so there", episode.steps);
            println!("              are no recorded actions to compare with)");
        }
    }

    let domain = format!("demo{}", std::process::id());
    let exe = std::env::current_exe().context("locating samtm-service")?;
    let wait = match args.wait_mode {
        crate::cli::WaitArg::Poll => "poll",
        crate::cli::WaitArg::Blocking => "blocking",
    };
    let child = Command::new(exe)
        .args(["serve", "--checkpoint"])
        .arg(&checkpoint)
        .args(["--name", "demo", "--domain", &domain, "--wait-mode", wait])
        .args(["--threads", &args.threads.to_string()])
        .stdout(Stdio::null())
        .stderr(Stdio::inherit())
        .spawn()
        .context("starting samtm-service serve")?;
    let _service = ServiceChild(child);
    println!(
        "  service:    samtm-service serve (pid {}), domain {domain}, {wait} mode, {} compute thread(s)",
        _service.0.id(),
        args.threads
    );

    let mut client = Client::connect(ClientConfig {
        name: "demo".into(),
        domain: Some(domain.clone()),
        connect_timeout: Duration::from_secs(120),
        request_timeout: Duration::from_secs(10),
        wait: if wait == "poll" {
            ClientWait::Poll
        } else {
            ClientWait::Blocking
        },
        ..ClientConfig::default()
    })
    .context("connecting to the service")?;
    client.start_episode(EpisodeOptions {
        episode_id: 1,
        seed: 7,
        ..EpisodeOptions::default()
    });

    println!();
    println!(
        "{:>4}  {:>5}  {:<44}  {:<44}  {:>9}",
        "step", "model", "served action (first 6)", "recorded action (first 6)", "rtt us"
    );
    let mut rtts = Vec::new();
    let mut model_rtts = Vec::new();
    let mut stage_sum = [0u64; samtm_shm_schemas::NUM_STAGES];
    let mut model_steps = 0u64;
    let mut pairs: Vec<(Vec<f32>, Vec<f32>)> = Vec::new();
    for t in 0..episode.steps {
        let views: Vec<View<'_>> = episode.views(t);
        let obs = Observation {
            views: &views,
            proprio: episode.proprio(t),
            task: Default::default(),
            want_tracks: false,
        };
        let served = client.step(&obs).with_context(|| format!("step {t}"))?;
        let rtt = served.round_trip.as_secs_f64() * 1e6;
        rtts.push(rtt);
        if served.model_ran {
            model_rtts.push(rtt);
            model_steps += 1;
            for (s, v) in stage_sum.iter_mut().zip(served.timings_us) {
                *s += v as u64;
            }
        }
        if let Some(a) = episode.action(t) {
            pairs.push((served.action.clone(), a.to_vec()));
        }
        let recorded = episode
            .action(t)
            .map_or_else(|| "n/a".to_owned(), |a| fmt_vec(a, 6));
        println!(
            "{t:>4}  {:>5}  {:<44}  {:<44}  {rtt:>9.0}",
            if served.model_ran { "ran" } else { "chunk" },
            fmt_vec(&served.action, 6),
            recorded
        );
    }
    let health = client.health()?;
    client.end_session()?;
    rtts.sort_by(f64::total_cmp);
    model_rtts.sort_by(f64::total_cmp);
    println!();
    if let Some(line) = agreement(&pairs) {
        println!("{line}");
    }
    println!(
        "latency (client round trip, {} steps): p50 {:.0} us, p99 {:.0} us, max {:.0} us",
        rtts.len(),
        percentile(&rtts, 0.5),
        percentile(&rtts, 0.99),
        rtts.last().copied().unwrap_or(0.0)
    );
    if model_steps > 0 {
        let mean = |i: samtm_shm_schemas::Stage| stage_sum[i as usize] as f64 / model_steps as f64;
        use samtm_shm_schemas::Stage;
        // The round trip of the model steps alone only when it differs from the line above
        // (some steps were answered from stored chunks).
        if (model_steps as usize) < rtts.len() {
            println!(
                "  steps that ran the model ({model_steps}): round trip p50 {:.0} us",
                percentile(&model_rtts, 0.5)
            );
        }
        println!("  service-side mean per model step: preprocess {:.0} us, planner {:.0} us, policy {:.0} us, total {:.0} us",
            mean(Stage::Preprocess), mean(Stage::Planner), mean(Stage::Policy), mean(Stage::Total));
    }
    println!(
        "service metrics: {} requests, {} errors, {} model runs",
        health.get(samtm_client::Metric::Requests),
        health.get(samtm_client::Metric::Errors),
        health.get(samtm_client::Metric::ModelRuns)
    );
    if health.get(samtm_client::Metric::Errors) > 0 {
        bail!("the service reported errors");
    }
    println!();
    println!("next steps:");
    println!("  serve a checkpoint:     samtm-service serve --checkpoint DIR --name NAME");
    println!("  evaluate in ManiSkill:  integrations/maniskill/evaluate --checkpoint DIR --episodes 10 --out OUT");
    println!("  train:                  samtm-train planner|policy --help   (docs/training.md)");
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::{agreement, find_in};
    use std::path::PathBuf;

    #[test]
    fn missing_bundled_files_are_an_error_naming_every_path_tried() {
        let dirs = vec![
            PathBuf::from("/nonexistent/a"),
            PathBuf::from("/nonexistent/b"),
        ];
        let err = find_in(&dirs, "checkpoint", "config.json", "--checkpoint")
            .unwrap_err()
            .to_string();
        assert!(err.contains("/nonexistent/a/checkpoint"), "{err}");
        assert!(err.contains("/nonexistent/b/checkpoint"), "{err}");
        assert!(err.contains("--checkpoint"), "{err}");
        let here = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..");
        let found = find_in(
            &[dirs[0].clone(), here.join("assets")],
            "checkpoint",
            "config.json",
            "x",
        );
        assert!(found.unwrap().ends_with("assets/checkpoint"));
    }

    #[test]
    fn agreement_compares_with_the_trivial_predictors() {
        let pairs = vec![
            (vec![1.0, 0.0], vec![1.0, -1.0]),
            (vec![3.0, 0.0], vec![3.0, -1.0]),
        ];
        let line = agreement(&pairs).unwrap();
        // served misses dim 1 by 1 on both steps: (0 + 1 + 0 + 1) / 4
        assert!(line.contains("mean |difference| 0.5000"), "{line}");
        // zero action: (1 + 1 + 3 + 1) / 4
        assert!(line.contains("zero action: 1.5000"), "{line}");
        // episode mean (2, -1): (1 + 0 + 1 + 0) / 4
        assert!(line.contains("mean action: 0.5000"), "{line}");
        assert!(agreement(&[]).is_none());
        assert!(agreement(&[(vec![1.0], vec![1.0, 2.0])]).is_none());
    }
}
