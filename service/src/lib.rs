//! samtm-service: serves a checkpoint to many clients over iceoryx2 shared memory.
//!
//! Layers, one way: `transport` (iceoryx2 ports) -> `server` (the loop: validation, sessions,
//! batching, ensembling) -> `engine` (the model behind a small trait; `candle_engine` is the
//! real one, `engine::NoopEngine` the no-op used by the IPC benchmark). `cli` holds the
//! `serve`, `demo` and `layout` commands of the binary.

pub mod candle_engine;
pub mod cli;
pub mod config;
pub mod demo;
pub mod engine;
pub mod ensembler;
pub mod episode_file;
pub mod metrics;
mod model_worker;
pub mod query_points;
pub mod refusal;
pub mod server;
pub mod session;
pub mod tensor_io;
pub mod transport;
pub mod warmup;

pub use config::{BatchingConfig, ServiceConfig, WaitMode};
pub use engine::{
    BatchOutput, Engine, EngineError, EngineInput, EngineSpec, EngineTimings, NoopEngine,
};
pub use server::{Server, ServerError};
