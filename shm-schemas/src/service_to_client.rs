//! Service -> client: the response header. Actions, chunk, tracks and query points are
//! little-endian f32 arrays in the response's `[u8]` slice at the offsets the header names;
//! a health response carries `NUM_METRICS` little-endian u64 values (see `Metric`).

use iceoryx2::prelude::ZeroCopySend;

use crate::{MESSAGE_LEN, NUM_STAGES, PROTOCOL_VERSION};

/// Outcome of a request.
#[repr(u32)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Status {
    /// Served.
    Ok = 0,
    /// The request's protocol version differs from the service's.
    VersionMismatch = 1,
    /// The request is malformed (sizes, offsets, limits, flags).
    InvalidInput = 2,
    /// A step for a session that does not exist (no episode start, released or expired).
    UnknownSession = 3,
    /// The checkpoint samples query points in masks and the external views carried none.
    MasksRequired = 4,
    /// The service refused the request (too many sessions, shutting down).
    Rejected = 5,
    /// The model failed; the session is kept.
    Internal = 6,
    /// The step index is not the session's next one (the message names the expected index).
    OutOfOrder = 7,
    /// The step is already queued or running for this session (a resend after a timeout that
    /// came too early): send it again later to get its answer.
    StepRunning = 8,
}

impl Status {
    /// Parses the wire value.
    pub fn from_u32(value: u32) -> Option<Self> {
        Some(match value {
            0 => Self::Ok,
            1 => Self::VersionMismatch,
            2 => Self::InvalidInput,
            3 => Self::UnknownSession,
            4 => Self::MasksRequired,
            5 => Self::Rejected,
            6 => Self::Internal,
            7 => Self::OutOfOrder,
            8 => Self::StepRunning,
            _ => return None,
        })
    }
}

/// Indices into `ResponseHeader::timings_us`.
#[repr(usize)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Stage {
    /// Header and slice validation.
    Validate = 0,
    /// Session lookup or creation.
    Session = 1,
    /// Time spent waiting for the batch to fill.
    BatchWait = 2,
    /// Resizing views, sampling query points, building tensors.
    Preprocess = 3,
    /// Track planner forward pass (batch).
    Planner = 4,
    /// Policy forward pass (batch).
    Policy = 5,
    /// Temporal ensembling and response writing.
    Ensemble = 6,
    /// Receive to send, inside the service.
    Total = 7,
}

/// Indices of the u64 values in a health response's slice.
#[repr(usize)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Metric {
    /// Requests received (all kinds).
    Requests = 0,
    /// Requests answered with a status other than OK.
    Errors = 1,
    /// Sessions open now.
    OpenSessions = 2,
    /// Model forward passes (batches).
    ModelRuns = 3,
    /// Steps served from a model run (not from a stored chunk).
    ModelSteps = 4,
    /// Median service-side step latency, nanoseconds (recent window).
    P50Ns = 5,
    /// 99th percentile, nanoseconds.
    P99Ns = 6,
    /// 99.9th percentile, nanoseconds.
    P999Ns = 7,
    /// Maximum, nanoseconds.
    MaxNs = 8,
    /// Sessions released because their client died.
    SessionsReleasedDead = 9,
    /// Sessions released by the idle timeout.
    SessionsReleasedIdle = 10,
    /// Milliseconds since the service started serving.
    UptimeMs = 11,
    /// Resent steps answered again from the session's copy of their reply.
    Replays = 12,
}

/// Response flag: the model ran for this step (otherwise served from the session's chunks).
pub const RESP_FLAG_MODEL_RAN: u32 = 1;
/// Response flag: tracks and query points are present.
pub const RESP_FLAG_HAS_TRACKS: u32 = 1 << 1;
/// Response flag: a resent step, answered again from the session's copy of its first reply
/// (nothing ran, the session did not change; `MODEL_RAN` is as in the first reply).
pub const RESP_FLAG_REPLAYED: u32 = 1 << 2;

/// The response's user header.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("samtm::ResponseHeader")]
pub struct ResponseHeader {
    /// The service's `PROTOCOL_VERSION`.
    pub protocol_version: u32,
    /// `Status` as u32.
    pub status: u32,
    /// `RequestKind` of the request answered.
    pub kind: u32,
    /// `RESP_FLAG_*` bits.
    pub flags: u32,
    /// Echo of the request.
    pub session_id: u64,
    /// Echo of the request.
    pub episode_id: u64,
    /// Echo of the request.
    pub step_index: u64,
    /// Action dimension A.
    pub action_dim: u32,
    /// Rows of the chunk in the slice (the session's k).
    pub chunk_len: u32,
    /// Byte offset of the ensembled action (A f32).
    pub action_offset: u32,
    /// Byte offset of the latest chunk (k x A f32, row-major), the one covering this step.
    pub chunk_offset: u32,
    /// Row of the chunk that this step corresponds to (0 when the model ran now).
    pub chunk_row: u32,
    /// Number of views with tracks.
    pub track_views: u32,
    /// Query points per view.
    pub track_points: u32,
    /// Time steps per track.
    pub track_len: u32,
    /// Byte offset of tracks: views x points x track_len x 2 f32 (x/W, y/H).
    pub tracks_offset: u32,
    /// Byte offset of query points: views x points x 2 f32 (x/W, y/H).
    pub query_points_offset: u32,
    /// Session's effective query period s.
    pub period: u32,
    /// Length of the UTF-8 text in `message`.
    pub message_len: u32,
    /// Microseconds per `Stage`.
    pub timings_us: [u32; NUM_STAGES],
    /// Short UTF-8 message (why a request failed).
    pub message: [u8; MESSAGE_LEN],
}

impl Default for ResponseHeader {
    fn default() -> Self {
        Self {
            protocol_version: PROTOCOL_VERSION,
            status: Status::Ok as u32,
            kind: 0,
            flags: 0,
            session_id: 0,
            episode_id: 0,
            step_index: 0,
            action_dim: 0,
            chunk_len: 0,
            action_offset: 0,
            chunk_offset: 0,
            chunk_row: 0,
            track_views: 0,
            track_points: 0,
            track_len: 0,
            tracks_offset: 0,
            query_points_offset: 0,
            period: 0,
            message_len: 0,
            timings_us: [0; NUM_STAGES],
            message: [0; MESSAGE_LEN],
        }
    }
}

impl ResponseHeader {
    /// Stores `text` (truncated at a char boundary to `MESSAGE_LEN` bytes) as the message.
    pub fn set_message(&mut self, text: &str) {
        let mut end = text.len().min(MESSAGE_LEN);
        while !text.is_char_boundary(end) {
            end -= 1;
        }
        self.message[..end].copy_from_slice(&text.as_bytes()[..end]);
        self.message_len = end as u32;
    }

    /// The message text (lossy on invalid UTF-8).
    pub fn message(&self) -> String {
        let len = (self.message_len as usize).min(MESSAGE_LEN);
        String::from_utf8_lossy(&self.message[..len]).into_owned()
    }
}

const _: () = assert!(core::mem::size_of::<ResponseHeader>() == 240);
const _: () = assert!(core::mem::align_of::<ResponseHeader>() == 8);
const _: () = assert!(core::mem::offset_of!(ResponseHeader, action_dim) == 40);
const _: () = assert!(core::mem::offset_of!(ResponseHeader, timings_us) == 88);
const _: () = assert!(core::mem::offset_of!(ResponseHeader, message) == 120);
