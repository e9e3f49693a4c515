//! Client -> service: the request header. The data lives in the request's `[u8]` slice at the
//! byte offsets the header names, so each client's request is as large as what it sends.

use iceoryx2::prelude::ZeroCopySend;

use crate::{MAX_VIEWS, MODEL_NAME_LEN, PROTOCOL_VERSION};

/// What a request asks for.
#[repr(u32)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RequestKind {
    /// One control step of a session.
    Step = 1,
    /// Health and metrics query; needs no session.
    Health = 2,
    /// Ends the session now (releases its history and ensembler).
    EndSession = 3,
}

impl RequestKind {
    /// Parses the wire value.
    pub fn from_u32(value: u32) -> Option<Self> {
        match value {
            1 => Some(Self::Step),
            2 => Some(Self::Health),
            3 => Some(Self::EndSession),
            _ => None,
        }
    }
}

/// Role of a camera view: the one definition, on the wire (`u32`) and in the checkpoint and
/// sampling configs (JSON `"external"` / `"wrist"`, with the `serde` feature).
#[repr(u32)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[cfg_attr(
    feature = "serde",
    derive(serde::Serialize, serde::Deserialize),
    serde(rename_all = "lowercase")
)]
pub enum ViewRole {
    /// Fixed third-person camera: query points from the masks.
    External = 0,
    /// Wrist camera: query points on a grid.
    Wrist = 1,
}

impl ViewRole {
    /// Parses the wire value.
    pub fn from_u32(value: u32) -> Option<Self> {
        match value {
            0 => Some(Self::External),
            1 => Some(Self::Wrist),
            _ => None,
        }
    }
}

/// Flag: first step of an episode; (re)creates the session and applies the overrides.
pub const FLAG_EPISODE_START: u32 = 1;
/// Flag: put the predicted tracks and query points in the response.
pub const FLAG_WANT_TRACKS: u32 = 1 << 1;
/// Flag: notify the listener named by `listener_id` on `response-ready` (blocking clients).
pub const FLAG_NOTIFY: u32 = 1 << 2;
/// Flag: `override_decay` is set.
pub const FLAG_OVERRIDE_DECAY: u32 = 1 << 3;

/// Value of `ViewDesc::seg_offset` when a view carries no segmentation map.
pub const NO_SEGMENTATION: u32 = u32::MAX;

/// Task conditioning kinds (`RequestHeader::task_kind`).
pub const TASK_NONE: u32 = 0;
/// Little-endian f32 embedding, `task_len / 4` values.
pub const TASK_EMBEDDING: u32 = 1;
/// UTF-8 instruction text, `task_len` bytes.
pub const TASK_TEXT: u32 = 2;

/// One camera view: `width * height * 3` RGB8 bytes (row-major, x fastest) at `image_offset`
/// and, unless `seg_offset == NO_SEGMENTATION`, `width * height` u8 class labels at `seg_offset`
/// (0 = background).
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, ZeroCopySend)]
#[type_name("samtm::ViewDesc")]
pub struct ViewDesc {
    /// `ViewRole` as u32.
    pub role: u32,
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
    /// Byte offset of the RGB8 image in the slice.
    pub image_offset: u32,
    /// Byte offset of the class-label map, or `NO_SEGMENTATION`.
    pub seg_offset: u32,
    /// Reserved, zero.
    pub reserved: u32,
}

/// The request's user header. Offsets are bytes into the request's `[u8]` slice.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("samtm::RequestHeader")]
pub struct RequestHeader {
    /// Must equal `PROTOCOL_VERSION`.
    pub protocol_version: u32,
    /// `RequestKind` as u32.
    pub kind: u32,
    /// `FLAG_*` bits.
    pub flags: u32,
    /// Number of valid entries in `views`.
    pub num_views: u32,
    /// Client-chosen session id (unique per client process and episode stream).
    pub session_id: u64,
    /// Episode id, echoed back.
    pub episode_id: u64,
    /// Step index within the episode (0 at episode start, +1 each step).
    pub step_index: u64,
    /// `UniqueListenerId` value of the client's `response-ready` listener (low, high 64 bits).
    pub listener_id: [u64; 2],
    /// Seed of the query-point sampler for this episode (read at episode start).
    pub seed: u64,
    /// Byte offset of the proprio f32 values (little endian).
    pub proprio_offset: u32,
    /// Number of proprio f32 values.
    pub proprio_len: u32,
    /// `TASK_*` kind.
    pub task_kind: u32,
    /// Byte offset of the task bytes.
    pub task_offset: u32,
    /// Number of task bytes.
    pub task_len: u32,
    /// Episode start: chunk length k to use (0 = checkpoint default; <= checkpoint k).
    pub override_chunk: u32,
    /// Episode start: query period s (0 = checkpoint default; 1 <= s <= k).
    pub override_period: u32,
    /// Episode start: ensembling decay m (used when `FLAG_OVERRIDE_DECAY` is set).
    pub override_decay: f32,
    /// The views; the first `num_views` are valid.
    pub views: [ViewDesc; MAX_VIEWS],
    /// Episode start: the model to serve this session (UTF-8, zero-padded; all zeros = the
    /// service's default model). A service with one model accepts only that.
    pub model: [u8; MODEL_NAME_LEN],
}

impl Default for RequestHeader {
    fn default() -> Self {
        Self {
            protocol_version: PROTOCOL_VERSION,
            kind: RequestKind::Step as u32,
            flags: 0,
            num_views: 0,
            session_id: 0,
            episode_id: 0,
            step_index: 0,
            listener_id: [0; 2],
            seed: 0,
            proprio_offset: 0,
            proprio_len: 0,
            task_kind: TASK_NONE,
            task_offset: 0,
            task_len: 0,
            override_chunk: 0,
            override_period: 0,
            override_decay: 0.0,
            views: [ViewDesc::default(); MAX_VIEWS],
            model: [0; MODEL_NAME_LEN],
        }
    }
}

impl RequestHeader {
    /// The listener id as one u128.
    pub fn listener_id_u128(&self) -> u128 {
        (self.listener_id[1] as u128) << 64 | self.listener_id[0] as u128
    }

    /// The model name of an episode start ("" = the default); None if it is not UTF-8.
    pub fn model_name(&self) -> Option<&str> {
        let len = self
            .model
            .iter()
            .position(|&b| b == 0)
            .unwrap_or(MODEL_NAME_LEN);
        std::str::from_utf8(&self.model[..len]).ok()
    }

    /// Stores a model name; false (and nothing stored) if it is longer than
    /// `MODEL_NAME_LEN - 1` bytes or contains a NUL.
    pub fn set_model_name(&mut self, name: &str) -> bool {
        if name.len() >= MODEL_NAME_LEN || name.as_bytes().contains(&0) {
            return false;
        }
        self.model = [0; MODEL_NAME_LEN];
        self.model[..name.len()].copy_from_slice(name.as_bytes());
        true
    }

    /// Stores a u128 listener id.
    pub fn set_listener_id(&mut self, id: u128) {
        self.listener_id = [id as u64, (id >> 64) as u64];
    }
}

// The layout is part of the protocol: a change here is a protocol version bump.
const _: () = assert!(core::mem::size_of::<ViewDesc>() == 24);
const _: () = assert!(core::mem::align_of::<ViewDesc>() == 4);
const _: () = assert!(core::mem::size_of::<RequestHeader>() == 224);
const _: () = assert!(core::mem::align_of::<RequestHeader>() == 8);
const _: () = assert!(core::mem::offset_of!(RequestHeader, session_id) == 16);
const _: () = assert!(core::mem::offset_of!(RequestHeader, proprio_offset) == 64);
const _: () = assert!(core::mem::offset_of!(RequestHeader, views) == 96);
