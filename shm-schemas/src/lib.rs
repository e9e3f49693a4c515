//! samtm wire protocol between clients and `samtm-service` over iceoryx2 shared memory.
//!
//! One request-response service per service name carries `RequestHeader` + a `[u8]` slice from
//! client to service and `ResponseHeader` + a `[u8]` slice back. Two event services beside it
//! wake the sides in blocking mode. Everything a peer needs to mirror these types (sizes,
//! alignments, field offsets, limits, names) is in [`layout::layout_json`]; the prose is in
//! `docs/protocol.md`.

pub mod client_to_service;
pub mod domain;
#[cfg(feature = "layout")]
pub mod layout;
pub mod limits;
pub mod names;
pub mod payload;
pub mod ports;
pub mod service_to_client;
pub mod timeline;
pub mod validate;

pub use client_to_service::{RequestHeader, RequestKind, ViewDesc, ViewRole};
pub use limits::*;
pub use service_to_client::{Metric, ResponseHeader, Stage, Status};

/// Protocol version; carried in every header. Peers with another version are rejected.
pub const PROTOCOL_VERSION: u32 = 2;
