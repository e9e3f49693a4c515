//! samtm benchmarks: programs that print figures, each with its baseline measured in the same run.
//! `infer` (networks, candle vs the PyTorch reference) and `ipc` (service round trip vs sockets
//! and gRPC) are separate modules with their own argument structs.

pub mod act;
pub mod infer;
pub mod ipc;
