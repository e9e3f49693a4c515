//! Hard limits of the protocol. Requests beyond them are rejected with `Status::InvalidInput`.

/// Most camera views per request.
pub const MAX_VIEWS: usize = 4;
/// Largest accepted image width in pixels (RGB8).
pub const MAX_WIDTH: u32 = 640;
/// Largest accepted image height in pixels (RGB8).
pub const MAX_HEIGHT: u32 = 480;
/// Most proprioception values (f32).
pub const MAX_PROPRIO: usize = 64;
/// Most bytes of task conditioning (an f32 embedding or UTF-8 instruction text).
pub const MAX_TASK_BYTES: usize = 4096;
/// Largest request slice: 4 full-size views with segmentation, proprio and task.
pub const MAX_REQUEST_BYTES: usize =
    MAX_VIEWS * (MAX_WIDTH as usize * MAX_HEIGHT as usize * 4) + MAX_PROPRIO * 4 + MAX_TASK_BYTES;
/// Most action dimensions.
pub const MAX_ACTION_DIM: usize = 32;
/// Longest action chunk (k): LeRobot ACT's default chunk_size is 100.
pub const MAX_CHUNK: usize = 128;
/// Most query points per view in a response.
pub const MAX_TRACK_POINTS: usize = 256;
/// Longest predicted track (time steps).
pub const MAX_TRACK_LEN: usize = 32;
/// Largest response slice: action + chunk + tracks + query points of every view.
pub const MAX_RESPONSE_BYTES: usize = 4
    * (MAX_ACTION_DIM
        + MAX_CHUNK * MAX_ACTION_DIM
        + MAX_VIEWS * MAX_TRACK_POINTS * (MAX_TRACK_LEN * 2 + 2));
/// Length of the status message in a response header.
pub const MESSAGE_LEN: usize = 120;
/// Number of per-stage timings in a response header.
pub const NUM_STAGES: usize = 8;
/// Number of u64 metrics in a health response.
pub const NUM_METRICS: usize = 13;
/// Bytes of a request's model name field (names up to 31 bytes, zero-padded).
pub const MODEL_NAME_LEN: usize = 32;
