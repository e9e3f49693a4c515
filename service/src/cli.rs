//! The `samtm-service` commands: `serve`, `demo`, `layout`, `init-checkpoint`.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

use anyhow::Context;
use clap::{Parser, Subcommand, ValueEnum};

use crate::config::{ComputePriority, ServiceConfig, WaitMode};
use crate::engine::Engine;
use crate::repository::{Loader, ReloadRequested, Repository};
use crate::served_model::ServedModel;
use crate::server::Server;

/// Command line.
#[derive(Debug, Parser)]
#[command(
    name = "samtm-service",
    version,
    about = "Serves samtm checkpoints over iceoryx2 shared memory"
)]
pub struct Cli {
    /// The command.
    #[command(subcommand)]
    pub command: Command,
}

/// Wait mode on the command line.
#[derive(Debug, Clone, Copy, ValueEnum)]
pub enum WaitArg {
    /// Busy-poll.
    Poll,
    /// Sleep on events.
    Blocking,
}

/// Arguments of `serve`.
#[derive(Debug, Clone, clap::Args)]
pub struct ServeArgs {
    /// Checkpoint directory (config.json + planner/policy safetensors).
    #[arg(long, required_unless_present = "models", conflicts_with = "models")]
    pub checkpoint: Option<PathBuf>,
    /// A model repository instead: every checkpoint directory in this folder is served under
    /// its folder name (clients name one at episode start); SIGHUP reloads the folder: new
    /// sessions get what changed, open sessions finish on the model they started with.
    #[arg(long)]
    pub models: Option<PathBuf>,
    /// The repository's model for sessions that name none [default: the first name].
    #[arg(long, requires = "models")]
    pub default_model: Option<String>,
    /// Instance name clients connect to (overrides the config file) [default: default].
    #[arg(long)]
    pub name: Option<String>,
    /// JSON service config (format: docs/protocol.md, "Service configuration"; every field
    /// optional, the command-line flags win).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// iceoryx2 domain (overrides the config file) [default: $SAMTM_DOMAIN, else samtm].
    #[arg(long)]
    pub domain: Option<String>,
    /// Wait mode (overrides the config file) [default: blocking].
    #[arg(long, value_enum)]
    pub wait_mode: Option<WaitArg>,
    /// Turn dynamic batching off (overrides the config file).
    #[arg(long)]
    pub no_batching: bool,
    /// Seconds without requests after which a session is released (overrides the config
    /// file) [default: 300].
    #[arg(long)]
    pub idle_timeout_s: Option<f64>,
    /// Compute threads of the networks [default: RAYON_NUM_THREADS, else all cores]. One
    /// thread is faster for a single client on samtm-small and leaves the other cores to a
    /// co-located simulator; more threads pay off for batches and the atm preset.
    #[arg(long)]
    pub threads: Option<usize>,
    /// Run the model on the serving loop's thread (overrides the config file): saves a thread
    /// hand-off per model step, but every other request then waits while a batch runs.
    #[arg(long)]
    pub inline_model: bool,
    /// Scheduling class of the model's compute threads (overrides the config file) [default:
    /// normal]. `idle`: the serving loop's replies to other clients never wait for a model
    /// step's time slice; any other busy thread on the machine comes before the model.
    #[arg(long, value_enum)]
    pub compute_priority: Option<PriorityArg>,
}

/// `--compute-priority`.
#[derive(Debug, Clone, Copy, ValueEnum)]
pub enum PriorityArg {
    /// The scheduler's default.
    Normal,
    /// SCHED_IDLE: preempted at once by any other thread that wakes.
    Idle,
}

/// Commands.
#[derive(Debug, Subcommand)]
pub enum Command {
    /// Load a checkpoint, warm up and serve until SIGTERM/SIGINT.
    Serve(ServeArgs),
    /// Start the service on the default checkpoint and replay an episode through the client.
    Demo(crate::demo::DemoArgs),
    /// Print the wire layout as JSON (for the Python client).
    Layout,
    /// Write a freshly initialised (untrained) checkpoint.
    InitCheckpoint {
        /// Output directory.
        #[arg(long)]
        out: PathBuf,
        /// samtm | atm | bc.
        #[arg(long, default_value = "samtm")]
        variant: String,
        /// Preset (samtm-small | atm).
        #[arg(long, default_value = "samtm-small")]
        preset: String,
        /// Weight seed.
        #[arg(long, default_value_t = 0)]
        seed: u64,
    },
}

/// Builds the service config from a file and command-line overrides.
pub fn service_config(args: &ServeArgs) -> anyhow::Result<ServiceConfig> {
    let mut config = match &args.config {
        Some(path) => ServiceConfig::read(path)?,
        None => ServiceConfig::default(),
    };
    if let Some(name) = &args.name {
        config.name = name.clone();
    }
    if let Some(domain) = &args.domain {
        config.domain = Some(domain.clone());
    }
    if let Some(mode) = args.wait_mode {
        config.wait_mode = match mode {
            WaitArg::Poll => WaitMode::Poll,
            WaitArg::Blocking => WaitMode::Blocking,
        };
    }
    if args.no_batching {
        config.batching.enabled = false;
    }
    if args.inline_model {
        config.model_thread = false;
    }
    if let Some(p) = args.compute_priority {
        config.compute_priority = match p {
            PriorityArg::Normal => ComputePriority::Normal,
            PriorityArg::Idle => ComputePriority::Idle,
        };
    }
    if let Some(t) = args.idle_timeout_s {
        config.idle_timeout_s = t;
    }
    config.validate()?;
    Ok(config)
}

/// `serve`.
pub fn serve(args: &ServeArgs) -> anyhow::Result<()> {
    let config = service_config(args)?;
    if let Some(n) = args.threads {
        anyhow::ensure!(n >= 1, "--threads must be at least 1");
        // candle reads RAYON_NUM_THREADS when it builds its thread pool and at every matmul;
        // set here, before any candle operation and before this process starts threads.
        std::env::set_var("RAYON_NUM_THREADS", n.to_string());
    }
    // The compute pool's threads (our kernels' and candle's parallel loops) take the model's
    // scheduling class; built before any candle operation would build the default pool.
    let priority = config.compute_priority;
    rayon::ThreadPoolBuilder::new()
        .num_threads(args.threads.unwrap_or(0))
        .thread_name(|i| format!("samtm-compute-{i}"))
        .start_handler(move |_| crate::priority::set_this_thread_or_warn(priority, "compute"))
        .build_global()
        .context("building the compute thread pool")?;
    tracing::info!(
        threads = candle_core::utils::get_num_threads(),
        "compute threads"
    );
    let warmup_runs = config.warmup_runs;
    let load = move |dir: &Path| -> anyhow::Result<ServedModel> {
        let mut engine = ServedModel::load(dir, candle_core::Device::Cpu)
            .with_context(|| format!("loading checkpoint {}", dir.display()))?;
        tracing::info!(dir = %dir.display(), model = %engine.spec().description, "model loaded");
        let _span = tracing::info_span!("warmup", runs = warmup_runs).entered();
        crate::warmup::warm_up(&mut engine, warmup_runs).context("warm-up")?;
        Ok(engine)
    };
    if let Some(root) = &args.models {
        let reload = reload_on_sighup()?;
        let loader: Arc<Loader<ServedModel>> =
            Arc::new(move |dir: &Path| load(dir).map_err(|e| format!("{e:#}")));
        let repository = Repository::open(root, args.default_model.as_deref(), loader, reload)?;
        Server::new(config, repository)?.serve()?;
    } else {
        let dir = args
            .checkpoint
            .as_deref()
            .context("--checkpoint or --models is required")?;
        Server::new(config, load(dir)?)?.serve()?;
    }
    Ok(())
}

/// Set by SIGHUP, cleared by the repository's reload thread.
static RELOAD: AtomicBool = AtomicBool::new(false);

extern "C" fn on_sighup(_: libc::c_int) {
    // Only an atomic store: async-signal-safe.
    RELOAD.store(true, Ordering::Release);
}

/// Installs the SIGHUP handler; the returned function says (once) whether a reload was asked.
fn reload_on_sighup() -> anyhow::Result<ReloadRequested> {
    // SAFETY: `on_sighup` only stores to an atomic (async-signal-safe); the handler is
    // installed once, before the serving threads start, and never removed.
    #[allow(unsafe_code)]
    let previous =
        unsafe { libc::signal(libc::SIGHUP, on_sighup as *const () as libc::sighandler_t) };
    anyhow::ensure!(
        previous != libc::SIG_ERR,
        "installing the SIGHUP handler failed"
    );
    Ok(Box::new(|| RELOAD.swap(false, Ordering::AcqRel)))
}

/// `init-checkpoint`.
pub fn init_checkpoint(out: &Path, preset: &str, variant: &str, seed: u64) -> anyhow::Result<()> {
    let preset: samtm_models::Preset =
        serde_json::from_value(serde_json::Value::String(preset.into()))
            .with_context(|| format!("unknown preset {preset:?}"))?;
    let variant: samtm_models::Variant =
        serde_json::from_value(serde_json::Value::String(variant.into()))
            .with_context(|| format!("unknown variant {variant:?}"))?;
    let checkpoint = samtm_models::Checkpoint::init_random(preset, variant, seed)?;
    checkpoint.save(out)?;
    Ok(())
}

/// Entry point of the binary (also used by the end-to-end tests' service binary).
pub fn main() -> anyhow::Result<()> {
    tracing_subscriber::fmt()
        .with_writer(std::io::stderr)
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info")),
        )
        .init();
    // iceoryx2's own logger: warnings and errors only.
    iceoryx2::prelude::set_log_level(iceoryx2::prelude::LogLevel::Warn);
    match Cli::parse().command {
        Command::Serve(args) => serve(&args),
        Command::Demo(args) => crate::demo::run(&args),
        Command::Layout => {
            println!("{}", samtm_shm_schemas::layout::layout_json());
            Ok(())
        }
        Command::InitCheckpoint {
            out,
            variant,
            preset,
            seed,
        } => init_checkpoint(&out, &preset, &variant, seed),
    }
}
