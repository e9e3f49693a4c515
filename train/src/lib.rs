//! samtm-train: training loops for the track planner (Eq. 1) and the track-guided policy
//! (Eq. 2) of SAMTM, with the ATM and BC baselines, on episodes written by `samtm-dataset`.
//!
//! The generic parts (optimiser, schedule, augmentation, split, checkpoint state, plots) are
//! small modules; `planner` and `policy` hold the two training loops. See `docs/training.md`.

#![cfg_attr(test, allow(clippy::unwrap_used))]

pub mod atomic;
pub mod augment;
pub mod bench;
pub mod episodes;
pub mod error;
pub mod history;
pub mod image_ops;
pub mod model_init;
pub mod optim;
pub mod planner;
pub mod plot;
pub mod policy;
pub mod progress;
pub mod queries;
pub mod resume;
pub mod rng;
pub mod run_dir;
pub mod schedule;
pub mod shards;
pub mod split;
pub mod train_loop;

pub use error::TrainError;
