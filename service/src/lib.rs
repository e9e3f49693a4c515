//! samtm-service: serves a checkpoint to many clients over iceoryx2 shared memory.
//!
//! Layers, one way: `transport` (iceoryx2 ports) -> `server` (the loop: validation, sessions,
//! batching, ensembling) -> `engine` (the model behind a small trait; `candle_engine` is the
//! real one, `engine::NoopEngine` the no-op used by the IPC benchmark, `repository` several
//! named checkpoints behind one engine, reloaded on SIGHUP). The `cli` feature (on
//! by default, needed by the binary) adds `cli` (the `serve`, `demo`, `layout` and
//! `init-checkpoint` commands), `demo` and `episode_file`, with clap and anyhow; the serving
//! library itself uses neither.

pub mod act_engine;
pub mod candle_engine;
#[cfg(feature = "cli")]
pub mod cli;
pub mod config;
#[cfg(feature = "cli")]
pub mod demo;
pub mod engine;
pub mod ensembler;
#[cfg(feature = "cli")]
pub mod episode_file;
pub mod metrics;
mod model_worker;
pub mod priority;
pub mod query_points;
pub mod refusal;
pub mod repository;
pub mod served_model;
pub mod server;
pub mod session;
pub mod tensor_io;
pub mod transport;
pub mod warmup;

pub use config::{BatchingConfig, ComputePriority, ServiceConfig, WaitMode};
pub use engine::{
    BatchOutput, Engine, EngineError, EngineInput, EngineSpec, EngineTimings, NoState, NoopEngine,
};
pub use server::{Server, ServerError};
