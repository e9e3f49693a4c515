//! The loop both trainers share: schedule, optimiser step, logging, progress bar, validation,
//! snapshots for `--resume`, the loss plot and the checkpoint export.

use std::ops::Range;
use std::path::Path;
use std::time::Instant;

use candle_core::Tensor;
use candle_nn::VarMap;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};

use crate::error::TrainError;
use crate::history::{History, Running, TrainPoint, ValPoint};
use crate::optim::{AdamW, AdamWConfig};
use crate::rng::RngState;
use crate::run_dir::{RunDir, TrainState};
use crate::schedule::CosineSchedule;

/// Loop settings (part of each trainer's arguments).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LoopConfig {
    pub steps: u64,
    pub lr: f64,
    pub warmup_steps: u64,
    pub weight_decay: f64,
    /// Global gradient-norm clip (0 = off).
    pub clip_norm: f64,
    pub log_every: u64,
    pub val_every: u64,
    pub checkpoint_every: u64,
    pub seed: u64,
}

/// One training batch's result.
#[derive(Debug)]
pub struct BatchLoss {
    /// The scalar to minimise.
    pub loss: Tensor,
    /// Named parts for logging (already weighted as in the loss).
    pub parts: Vec<(&'static str, f64)>,
    pub samples: usize,
}

/// A validation pass's result.
#[derive(Debug, Clone, PartialEq)]
pub struct ValLoss {
    pub loss: f64,
    pub parts: Vec<(String, f64)>,
}

impl ValLoss {
    /// A named part (`track_mse`, `action_mse`, ...).
    pub fn part(&self, name: &str) -> Option<f64> {
        self.parts.iter().find(|p| p.0 == name).map(|p| p.1)
    }
}

/// What a trainer provides to the loop.
pub trait Task: Sync {
    /// One drawn training batch (host side or tensors), split into shards by its rows.
    type Batch: Sync;
    /// `planner` or `policy`.
    fn kind(&self) -> &'static str;
    /// Draws one training batch: samples, ground truth, augmentation.
    fn draw_batch(&mut self, rng: &mut ChaCha8Rng) -> Result<Self::Batch, TrainError>;
    /// The batch's rows (its first dimension: frames or windows), which shards split.
    fn batch_rows(&self, batch: &Self::Batch) -> usize;
    /// The forward pass in training mode over `rows` of `batch`, its loss scaled with the
    /// whole batch's denominators so that the shards' losses add up to the batch's loss.
    fn shard_loss(&self, batch: &Self::Batch, rows: Range<usize>) -> Result<BatchLoss, TrainError>;
    /// Loss on the fixed validation samples (inference mode, no augmentation).
    fn validate(&mut self) -> Result<Option<ValLoss>, TrainError>;
    /// Writes the loadable checkpoint directory into `out`.
    fn export(&self, out: &Path) -> Result<(), TrainError>;
}

/// How to run: resume or start fresh, show a bar, stop early.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct RunOptions {
    /// Continue from the latest snapshot in the output folder.
    pub resume: bool,
    /// No progress bar.
    pub quiet: bool,
    /// Stop after this step (with a snapshot), as if interrupted; `None` runs to the end.
    pub stop_at: Option<u64>,
    /// With `resume`: continue the stored run to this many steps instead of its own (more
    /// than it had; the cosine schedule is then laid over the new total, a warm restart).
    pub extend_to: Option<u64>,
    /// Shards per step ([`crate::shards`]; 0: one per compute thread).
    pub shards: usize,
}

impl RunOptions {
    /// The loop config of a resumed run with `extend_to` applied: refused when it is fewer
    /// steps than the stored run's.
    pub fn extended(&self, mut cfg: LoopConfig) -> Result<LoopConfig, TrainError> {
        if let Some(n) = self.extend_to {
            if n < cfg.steps {
                return Err(TrainError::Config(format!(
                    "--extend-to {n} is fewer steps than the stored run's {}",
                    cfg.steps
                )));
            }
            cfg.steps = n;
        }
        Ok(cfg)
    }
}

/// What a finished run reports.
#[derive(Debug, Clone)]
pub struct RunSummary {
    pub history: History,
    pub steps: u64,
    /// Training seconds over all (resumed) runs.
    pub elapsed_s: f64,
    pub final_val: Option<ValLoss>,
}

impl RunSummary {
    /// A named part of the final validation loss (`track_mse`, `action_mse`, ...).
    pub fn final_val_part(&self, name: &str) -> Option<f64> {
        self.final_val.as_ref().and_then(|v| v.part(name))
    }
}

/// Runs (or resumes) the loop on every trainable variable of `varmap` (the task's own).
pub fn run_task<T: Task, A: Serialize + DeserializeOwned + Clone>(
    task: &mut T,
    varmap: &VarMap,
    cfg: &LoopConfig,
    args: &A,
    out: &Path,
    opts: RunOptions,
) -> Result<RunSummary, TrainError> {
    let trainable = crate::model_init::trainable_vars(varmap)?;
    let mut varmap = varmap.clone();
    run(task, &mut varmap, trainable, cfg, args, out, opts)
}

/// Runs (or resumes) the loop. `trainable` are the variables the optimiser updates.
pub fn run<T: Task, A: Serialize + DeserializeOwned + Clone>(
    task: &mut T,
    varmap: &mut VarMap,
    trainable: Vec<(String, candle_core::Var)>,
    cfg: &LoopConfig,
    args: &A,
    out: &Path,
    opts: RunOptions,
) -> Result<RunSummary, TrainError> {
    // `extend_to` is already in `cfg` (`RunOptions::extended`).
    let RunOptions {
        resume,
        quiet,
        stop_at,
        extend_to: _,
        shards,
    } = opts;
    let shards = crate::shards::resolve(shards);
    let run_dir = RunDir::new(out)?;
    let adamw = AdamWConfig {
        weight_decay: cfg.weight_decay,
        clip_norm: (cfg.clip_norm > 0.0).then_some(cfg.clip_norm),
        ..AdamWConfig::default()
    };
    let mut optimizer = AdamW::new(trainable, adamw)?;
    let schedule = CosineSchedule::new(cfg.lr, cfg.warmup_steps, cfg.steps);
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed);
    let mut history = History::default();
    let mut step = 0u64;
    let mut elapsed_before = 0.0;

    if resume {
        if let Some(snapshot) = run_dir.latest()? {
            let state: TrainState<A> = RunDir::read_state(&snapshot)?;
            if state.kind != task.kind() {
                return Err(TrainError::Config(format!(
                    "{} is a {} run, not a {} run",
                    out.display(),
                    state.kind,
                    task.kind()
                )));
            }
            RunDir::restore(&snapshot, varmap, &mut optimizer, state.step)?;
            rng = state.rng.restore().ok_or_else(|| {
                TrainError::Config(format!("{}: bad RNG state", snapshot.display()))
            })?;
            step = state.step;
            history = state.history;
            history.truncate_after(step);
            elapsed_before = state.elapsed_s;
            tracing::info!(step, snapshot = %snapshot.display(), "resumed");
        } else {
            tracing::info!(out = %out.display(), "--resume: no snapshot yet, starting fresh");
        }
    }

    tracing::info!(
        kind = task.kind(),
        params = optimizer.num_params(),
        steps = cfg.steps,
        start = step,
        "training"
    );
    let bar = crate::progress::bar(cfg.steps, step, task.kind(), quiet);
    let started = Instant::now();
    let mut window = Running::default();
    let mut window_start = Instant::now();
    let mut last_val: Option<ValLoss> = None;

    let snapshot = |step: u64,
                    history: &History,
                    rng: &ChaCha8Rng,
                    optimizer: &AdamW,
                    varmap: &VarMap,
                    task: &T|
     -> Result<(), TrainError> {
        let state = TrainState {
            kind: task.kind().to_owned(),
            args: args.clone(),
            step,
            rng: RngState::capture(rng),
            history: history.clone(),
            elapsed_s: elapsed_before + started.elapsed().as_secs_f64(),
        };
        run_dir.save(varmap, optimizer, &state)?;
        task.export(out)?;
        crate::plot::plot_losses(history, task.kind(), &out.join("loss.png"))?;
        Ok(())
    };

    let end = stop_at.map_or(cfg.steps, |s| s.min(cfg.steps));
    let vars = optimizer.var_tensors();
    while step < end {
        let lr = schedule.lr(step);
        let batch = task.draw_batch(&mut rng)?;
        let ranges = crate::shards::split_rows(task.batch_rows(&batch), shards);
        // The shards' dropout seeds follow the run's seed and step, not the batch RNG: the
        // samples and augmentations drawn do not depend on the shard count, and a resumed run
        // repeats the uninterrupted one.
        let seed = cfg.seed ^ step.wrapping_mul(0xd1b5_4a32_d192_ed03);
        let done = crate::shards::run(&ranges, seed, &vars, |rows| task.shard_loss(&batch, rows))?;
        if !done.loss.is_finite() {
            return Err(TrainError::NonFiniteGradient { step });
        }
        optimizer.step_summed(&done.grads, lr)?;
        let total = done.loss;
        drop(done.grads);
        step += 1;
        window.add(total, &done.parts, done.samples);
        bar.set_position(step);

        if step.is_multiple_of(cfg.log_every.max(1)) || step == cfg.steps {
            let secs = window_start.elapsed().as_secs_f64().max(1e-9);
            let sps = window.samples() as f64 / secs;
            let (loss, parts) = window.take();
            bar.set_message(crate::progress::message(loss, &parts, sps, lr));
            if quiet {
                tracing::debug!(step, loss, samples_per_s = sps, "train");
            }
            history.train.push(TrainPoint {
                step,
                loss,
                parts,
                lr,
                samples_per_s: sps,
            });
            window_start = Instant::now();
        }
        let val_due = cfg.val_every > 0 && step.is_multiple_of(cfg.val_every);
        if val_due || step == cfg.steps {
            if let Some(v) = task.validate()? {
                bar.println(format!(
                    "step {step}: validation loss {:.5} {}",
                    v.loss,
                    v.parts
                        .iter()
                        .map(|(k, x)| format!("{k} {x:.5}"))
                        .collect::<Vec<_>>()
                        .join(" ")
                ));
                history.val.push(ValPoint {
                    step,
                    loss: v.loss,
                    parts: v.parts.clone(),
                });
                last_val = Some(v);
            }
            window_start = Instant::now();
        }
        let ckpt_due = cfg.checkpoint_every > 0 && step.is_multiple_of(cfg.checkpoint_every);
        if ckpt_due || step == cfg.steps || step == end {
            snapshot(step, &history, &rng, &optimizer, varmap, task)?;
            window_start = Instant::now();
        }
    }
    bar.finish();
    if last_val.is_none() {
        // Resumed at the end (or zero steps): report the stored last validation.
        last_val = history.last_val().map(|v| ValLoss {
            loss: v.loss,
            parts: v.parts.clone(),
        });
        if step == 0 {
            snapshot(step, &history, &rng, &optimizer, varmap, task)?;
        }
    }
    let elapsed_s = elapsed_before + started.elapsed().as_secs_f64();
    tracing::info!(steps = step, elapsed_s, "training finished");
    Ok(RunSummary {
        history,
        steps: step,
        elapsed_s,
        final_val: last_val,
    })
}
