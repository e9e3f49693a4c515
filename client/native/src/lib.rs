//! samtm-native: the Rust client (`samtm-client`) behind a small C ABI, so that the Python
//! client's step is one foreign call (`samtm.NativeClient`, ctypes) instead of some hundred
//! interpreted operations. Beside a simulator those operations run with cold caches and cost
//! about 0.3 ms per step (README, "Beside a real simulator"); the same work in Rust is a copy
//! of the frames into the loan and a few header fields.
//!
//! Every function returns a status code (`SAMTM_OK` or one of the error codes below) and
//! writes the error's message into the caller's buffer; none unwinds into the caller (a
//! panic becomes `SAMTM_ERR_PANIC`). A handle is used by one thread at a time.

#![allow(unsafe_code)] // the C ABI: raw pointers from the caller, checked as far as they can be

use std::ffi::{c_char, CStr};
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::time::Duration;

use samtm_client::{
    Client, ClientConfig, ClientWait, ConnectError, EpisodeOptions, ModelName, Observation,
    StepError, StepResult, Task, View,
};
use samtm_shm_schemas::{ViewRole, MAX_VIEWS, NUM_METRICS, NUM_STAGES};

/// Success.
pub const SAMTM_OK: i32 = 0;
/// `StepError::Timeout`: the same step can be sent again.
pub const SAMTM_ERR_TIMEOUT: i32 = 1;
/// `StepError::ServiceGone`.
pub const SAMTM_ERR_SERVICE_GONE: i32 = 2;
/// Protocol versions differ.
pub const SAMTM_ERR_VERSION: i32 = 3;
/// `StepError::InvalidInput` (also a null or misshapen argument).
pub const SAMTM_ERR_INVALID_INPUT: i32 = 4;
/// `StepError::MasksRequired`.
pub const SAMTM_ERR_MASKS_REQUIRED: i32 = 5;
/// `StepError::UnknownSession`.
pub const SAMTM_ERR_UNKNOWN_SESSION: i32 = 6;
/// `StepError::Rejected`.
pub const SAMTM_ERR_REJECTED: i32 = 7;
/// `StepError::Internal`.
pub const SAMTM_ERR_INTERNAL: i32 = 8;
/// `StepError::OutOfOrder`.
pub const SAMTM_ERR_OUT_OF_ORDER: i32 = 9;
/// `StepError::StepRunning`.
pub const SAMTM_ERR_STEP_RUNNING: i32 = 10;
/// `StepError::Protocol` (also output buffers too small for the response).
pub const SAMTM_ERR_PROTOCOL: i32 = 11;
/// `StepError::Ipc` and the connect errors other than a timeout.
pub const SAMTM_ERR_IPC: i32 = 12;
/// No service appeared within the connect timeout.
pub const SAMTM_ERR_NOT_FOUND: i32 = 13;
/// A bug: a panic was caught at the boundary.
pub const SAMTM_ERR_PANIC: i32 = 14;

/// Response flags of [`SamtmStepOut::flags`].
pub const SAMTM_MODEL_RAN: u32 = 1;
/// A resend's copy of an earlier answer.
pub const SAMTM_REPLAYED: u32 = 1 << 1;
/// Tracks and query points were written.
pub const SAMTM_HAS_TRACKS: u32 = 1 << 2;

/// One view of a step. `seg` may be null (no class labels).
#[repr(C)]
#[derive(Debug, Clone, Copy)]
pub struct SamtmView {
    /// `ViewRole` wire value (0 external, 1 wrist).
    pub role: u32,
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
    /// `width * height * 3` bytes of RGB8.
    pub rgb: *const u8,
    /// Null, or `width * height` class labels.
    pub seg: *const u8,
}

/// Episode settings for a step that starts an episode.
#[repr(C)]
#[derive(Debug, Clone, Copy)]
pub struct SamtmEpisode {
    /// Episode id, echoed back.
    pub episode_id: u64,
    /// Query-point sampling seed.
    pub seed: u64,
    /// Chunk override, 0 = the checkpoint's.
    pub chunk: u32,
    /// Period override, 0 = the checkpoint's.
    pub period: u32,
    /// Nonzero: `decay` overrides the ensembling decay.
    pub has_decay: u32,
    /// Ensembling decay m.
    pub decay: f32,
    /// Null or a NUL-terminated model name (a service with a model repository).
    pub model: *const c_char,
}

/// Where a step's answer goes: caller-owned buffers and the fields written back.
#[repr(C)]
#[derive(Debug)]
pub struct SamtmStepOut {
    /// Room for `action_cap` floats.
    pub action: *mut f32,
    /// Capacity of `action`.
    pub action_cap: u32,
    /// Room for `chunk_cap` floats (k x A, row-major).
    pub chunk: *mut f32,
    /// Capacity of `chunk`.
    pub chunk_cap: u32,
    /// Null, or room for `tracks_cap` floats (V x P x T x 2).
    pub tracks: *mut f32,
    /// Capacity of `tracks`.
    pub tracks_cap: u32,
    /// Null, or room for `query_points_cap` floats (V x P x 2).
    pub query_points: *mut f32,
    /// Capacity of `query_points`.
    pub query_points_cap: u32,
    /// Written: the step index served.
    pub step_index: u64,
    /// Written: action size A.
    pub action_dim: u32,
    /// Written: chunk rows k.
    pub chunk_len: u32,
    /// Written: row of the chunk for this step.
    pub chunk_row: u32,
    /// Written: the session's query period.
    pub period: u32,
    /// Written: `SAMTM_MODEL_RAN` | `SAMTM_REPLAYED` | `SAMTM_HAS_TRACKS`.
    pub flags: u32,
    /// Written: track views V.
    pub track_views: u32,
    /// Written: points per view P.
    pub track_points: u32,
    /// Written: track length T.
    pub track_len: u32,
    /// Written: the service's microseconds per stage (`Stage` order).
    pub timings_us: [u32; NUM_STAGES],
    /// Written: the round trip, loan to decoded response, in nanoseconds.
    pub round_trip_ns: u64,
}

/// An open client and the result buffers it reuses.
#[derive(Debug)]
pub struct SamtmClient {
    client: Client,
    result: StepResult,
}

/// Writes `message` (truncated, NUL-terminated) into the caller's buffer.
fn write_message(buf: *mut c_char, len: usize, message: &str) {
    if buf.is_null() || len == 0 {
        return;
    }
    let n = message.len().min(len - 1);
    // SAFETY: the caller passes a buffer of at least `len` bytes (the ABI's contract); `n + 1
    // <= len` bytes are written.
    unsafe {
        std::ptr::copy_nonoverlapping(message.as_ptr(), buf.cast::<u8>(), n);
        *buf.add(n) = 0;
    }
}

fn step_code(e: &StepError) -> i32 {
    match e {
        StepError::Timeout(_) => SAMTM_ERR_TIMEOUT,
        StepError::ServiceGone => SAMTM_ERR_SERVICE_GONE,
        StepError::VersionMismatch { .. } => SAMTM_ERR_VERSION,
        StepError::InvalidInput(_) => SAMTM_ERR_INVALID_INPUT,
        StepError::MasksRequired(_) => SAMTM_ERR_MASKS_REQUIRED,
        StepError::UnknownSession(_) => SAMTM_ERR_UNKNOWN_SESSION,
        StepError::Rejected(_) => SAMTM_ERR_REJECTED,
        StepError::Internal(_) => SAMTM_ERR_INTERNAL,
        StepError::OutOfOrder(_) => SAMTM_ERR_OUT_OF_ORDER,
        StepError::StepRunning(_) => SAMTM_ERR_STEP_RUNNING,
        StepError::Protocol(_) => SAMTM_ERR_PROTOCOL,
        StepError::Ipc(_) => SAMTM_ERR_IPC,
    }
}

fn connect_code(e: &ConnectError) -> i32 {
    match e {
        ConnectError::Timeout { .. } => SAMTM_ERR_NOT_FOUND,
        ConnectError::VersionMismatch { .. } | ConnectError::Ports(_) => SAMTM_ERR_VERSION,
        ConnectError::Domain(_) => SAMTM_ERR_INVALID_INPUT,
        ConnectError::Ipc(_) => SAMTM_ERR_IPC,
        ConnectError::Full { .. } => SAMTM_ERR_REJECTED,
    }
}

/// A failure of one call: its code and message.
struct Failure(i32, String);

impl From<StepError> for Failure {
    fn from(e: StepError) -> Self {
        Failure(step_code(&e), e.to_string())
    }
}

fn invalid(message: impl Into<String>) -> Failure {
    Failure(SAMTM_ERR_INVALID_INPUT, message.into())
}

/// Runs `f`, turning its failure or a panic into a code and a message.
fn guarded(err: *mut c_char, err_len: usize, f: impl FnOnce() -> Result<(), Failure>) -> i32 {
    match catch_unwind(AssertUnwindSafe(f)) {
        Ok(Ok(())) => SAMTM_OK,
        Ok(Err(Failure(code, message))) => {
            write_message(err, err_len, &message);
            code
        }
        Err(_) => {
            write_message(
                err,
                err_len,
                "panic inside samtm-native (a bug: please report it)",
            );
            SAMTM_ERR_PANIC
        }
    }
}

/// A NUL-terminated string argument; null = None.
///
/// # Safety
/// `s` is null or points to a NUL-terminated string that outlives the call.
unsafe fn opt_str<'a>(s: *const c_char, what: &str) -> Result<Option<&'a str>, Failure> {
    if s.is_null() {
        return Ok(None);
    }
    // SAFETY: non-null and NUL-terminated by the caller's contract.
    let c = unsafe { CStr::from_ptr(s) };
    c.to_str()
        .map(Some)
        .map_err(|_| invalid(format!("{what} is not UTF-8")))
}

fn seconds(s: f64, what: &str) -> Result<Duration, Failure> {
    Duration::try_from_secs_f64(s).map_err(|_| invalid(format!("{what} {s} s is not a duration")))
}

/// Connects to the service `name` in `domain` (null: `SAMTM_DOMAIN` or the default). `wait`:
/// 0 blocking, 1 polling. `anticipate`: nonzero lets a blocking client wake just before the
/// response is due (`ClientConfig::anticipate`). Writes the new handle to `*out`.
///
/// # Safety
/// `name` and `domain` are null or NUL-terminated strings; `out` points to writable storage
/// for a pointer; `err` has room for `err_len` bytes.
#[no_mangle]
pub unsafe extern "C" fn samtm_connect(
    name: *const c_char,
    domain: *const c_char,
    connect_timeout_s: f64,
    request_timeout_s: f64,
    wait: u32,
    anticipate: u32,
    out: *mut *mut SamtmClient,
    err: *mut c_char,
    err_len: usize,
) -> i32 {
    guarded(err, err_len, || {
        if out.is_null() {
            return Err(invalid("samtm_connect: null handle pointer"));
        }
        // SAFETY: the strings' contract is the caller's (see above).
        let (name, domain) = unsafe { (opt_str(name, "name")?, opt_str(domain, "domain")?) };
        let mut config = ClientConfig {
            connect_timeout: seconds(connect_timeout_s, "connect timeout")?,
            request_timeout: seconds(request_timeout_s, "request timeout")?,
            wait: match wait {
                0 => ClientWait::Blocking,
                1 => ClientWait::Poll,
                w => return Err(invalid(format!("wait mode {w}: 0 (block) or 1 (poll)"))),
            },
            anticipate: anticipate != 0,
            // The host (Python) handles SIGINT itself: Ctrl+C must raise KeyboardInterrupt.
            handle_signals: false,
            domain: domain.map(str::to_owned),
            ..ClientConfig::default()
        };
        if let Some(name) = name {
            config.name = name.to_owned();
        }
        let client =
            Client::connect(config).map_err(|e| Failure(connect_code(&e), e.to_string()))?;
        let handle = Box::new(SamtmClient {
            client,
            result: StepResult::default(),
        });
        // SAFETY: `out` is non-null and writable (the caller's contract).
        unsafe { *out = Box::into_raw(handle) };
        Ok(())
    })
}

/// Closes a client (null is ignored). Its session ends when the service sees the node go.
///
/// # Safety
/// `client` is null or a handle from `samtm_connect` not closed before; it is invalid after.
#[no_mangle]
pub unsafe extern "C" fn samtm_close(client: *mut SamtmClient) {
    if !client.is_null() {
        // SAFETY: a live handle from `samtm_connect` (Box::into_raw), closed once.
        let _ = catch_unwind(AssertUnwindSafe(|| drop(unsafe { Box::from_raw(client) })));
    }
}

/// The handle behind a pointer.
///
/// # Safety
/// `client` is null or a live handle used by this thread only.
unsafe fn handle<'a>(client: *mut SamtmClient) -> Result<&'a mut SamtmClient, Failure> {
    // SAFETY: the caller's contract.
    unsafe { client.as_mut() }.ok_or_else(|| invalid("null client handle"))
}

/// The views of a step, as borrowed slices.
///
/// # Safety
/// `views` points to `n` `SamtmView`s whose buffers hold the sizes their dimensions say.
unsafe fn borrow_views<'a>(
    views: *const SamtmView,
    n: usize,
    out: &mut [View<'a>; MAX_VIEWS],
) -> Result<usize, Failure> {
    if views.is_null() || n == 0 || n > MAX_VIEWS {
        return Err(invalid(format!("{n} views; 1 to {MAX_VIEWS} are allowed")));
    }
    // SAFETY: `n` views at `views` (the caller's contract).
    let given = unsafe { std::slice::from_raw_parts(views, n) };
    for (i, (v, slot)) in given.iter().zip(out.iter_mut()).enumerate() {
        let role = ViewRole::from_u32(v.role)
            .ok_or_else(|| invalid(format!("view {i}: unknown role {}", v.role)))?;
        if v.rgb.is_null() {
            return Err(invalid(format!("view {i}: null image")));
        }
        let pixels = v.width as usize * v.height as usize;
        // SAFETY: the image holds width * height * 3 bytes and the labels width * height
        // (the caller's contract: the Python side checks the arrays' shapes and dtypes).
        let rgb = unsafe { std::slice::from_raw_parts(v.rgb, pixels * 3) };
        let segmentation = (!v.seg.is_null()).then(|| {
            // SAFETY: non-null labels of width * height bytes (the caller's contract).
            unsafe { std::slice::from_raw_parts(v.seg, pixels) }
        });
        *slot = View {
            role,
            width: v.width,
            height: v.height,
            rgb,
            segmentation,
        };
    }
    Ok(n)
}

/// Copies `src` into a caller buffer of `cap` floats.
///
/// # Safety
/// `dst` is null or has room for `cap` floats.
unsafe fn put(dst: *mut f32, cap: u32, src: &[f32], what: &str) -> Result<(), Failure> {
    if src.len() > cap as usize || (dst.is_null() && !src.is_empty()) {
        return Err(Failure(
            SAMTM_ERR_PROTOCOL,
            format!("{what}: {} values, room for {cap}", src.len()),
        ));
    }
    if !src.is_empty() {
        // SAFETY: `dst` has room for `cap >= src.len()` floats (the caller's contract).
        unsafe { std::ptr::copy_nonoverlapping(src.as_ptr(), dst, src.len()) };
    }
    Ok(())
}

/// Sends one step and waits for its answer. `episode` non-null starts an episode with its
/// settings (the step is then the episode's first). `task_kind`: 0 none, 1 an f32
/// embedding of `task_len` values at `task`, 2 UTF-8 text of `task_len` bytes.
/// After `SAMTM_ERR_TIMEOUT`, `SAMTM_ERR_STEP_RUNNING` or a resendable `SAMTM_ERR_INTERNAL`
/// the same call resends the step.
///
/// # Safety
/// `client` is a live handle; `views` as in [`SamtmView`] (`n_views` of them); `proprio`
/// has `n_proprio` floats (may be null when 0); `task` has `task_len` values of its kind;
/// `episode` is null or valid; `out`'s buffers have the room their capacities say; `err`
/// has room for `err_len` bytes. The buffers stay untouched by anyone else during the call.
#[no_mangle]
pub unsafe extern "C" fn samtm_step(
    client: *mut SamtmClient,
    views: *const SamtmView,
    n_views: u32,
    proprio: *const f32,
    n_proprio: u32,
    task_kind: u32,
    task: *const u8,
    task_len: u32,
    want_tracks: u32,
    episode: *const SamtmEpisode,
    out: *mut SamtmStepOut,
    err: *mut c_char,
    err_len: usize,
) -> i32 {
    guarded(err, err_len, || {
        // SAFETY: a live handle of this thread (the caller's contract, as documented above).
        let h = unsafe { handle(client)? };
        // SAFETY: null or a valid, exclusive `SamtmStepOut` (the caller's contract).
        let out = unsafe { out.as_mut() }.ok_or_else(|| invalid("null output"))?;
        let mut slots = [View {
            role: ViewRole::External,
            width: 0,
            height: 0,
            rgb: &[],
            segmentation: None,
        }; MAX_VIEWS];
        // SAFETY: `n_views` views whose buffers match their sizes (the caller's contract).
        let n = unsafe { borrow_views(views, n_views as usize, &mut slots)? };
        let proprio: &[f32] = match (proprio.is_null(), n_proprio) {
            (_, 0) => &[],
            (true, _) => return Err(invalid("null proprio with a nonzero length")),
            // SAFETY: `n_proprio` floats at a non-null `proprio` (the caller's contract).
            (false, len) => unsafe { std::slice::from_raw_parts(proprio, len as usize) },
        };
        let task = match (task_kind, task.is_null()) {
            (0, _) => Task::None,
            (_, true) if task_len > 0 => return Err(invalid("null task with a nonzero length")),
            (1, _) if task_len == 0 => Task::Embedding(&[]),
            (1, false) => {
                if task.align_offset(std::mem::align_of::<f32>()) != 0 {
                    return Err(invalid("task embedding is not 4-byte aligned"));
                }
                // SAFETY: `task_len` f32 values at a non-null, 4-byte aligned `task` (the
                // caller's contract; the alignment was checked just above).
                Task::Embedding(unsafe {
                    std::slice::from_raw_parts(task.cast::<f32>(), task_len as usize)
                })
            }
            (2, _) if task_len == 0 => Task::Text(""),
            (2, false) => {
                // SAFETY: `task_len` bytes at a non-null `task` (the caller's contract).
                let bytes = unsafe { std::slice::from_raw_parts(task, task_len as usize) };
                Task::Text(
                    std::str::from_utf8(bytes).map_err(|_| invalid("task text is not UTF-8"))?,
                )
            }
            (k, _) => return Err(invalid(format!("task kind {k}: 0, 1 or 2"))),
        };
        // SAFETY: null or a valid `SamtmEpisode` (the caller's contract).
        if let Some(e) = unsafe { episode.as_ref() } {
            // SAFETY: null or a NUL-terminated name (the caller's contract).
            let model = match unsafe { opt_str(e.model, "model name")? } {
                None | Some("") => None,
                Some(m) => Some(ModelName::new(m).ok_or_else(|| {
                    invalid(format!("model name {m:?}: at most 31 bytes, no NUL"))
                })?),
            };
            h.client.start_episode(EpisodeOptions {
                episode_id: e.episode_id,
                seed: e.seed,
                chunk: (e.chunk != 0).then_some(e.chunk),
                period: (e.period != 0).then_some(e.period),
                decay: (e.has_decay != 0).then_some(e.decay),
                model,
            });
        }
        let obs = Observation {
            views: &slots[..n],
            proprio,
            task,
            want_tracks: want_tracks != 0,
        };
        h.client.step_into(&obs, &mut h.result)?;
        let r = &h.result;
        let a = r.action.len();
        // SAFETY: `out`'s buffers have the room their capacities say (the caller's contract).
        unsafe {
            put(out.action, out.action_cap, &r.action, "action")?;
            put(out.chunk, out.chunk_cap, &r.chunk, "chunk")?;
        }
        let mut flags = 0;
        if r.model_ran {
            flags |= SAMTM_MODEL_RAN;
        }
        if r.replayed {
            flags |= SAMTM_REPLAYED;
        }
        (out.track_views, out.track_points, out.track_len) = (0, 0, 0);
        if let Some(t) = &r.tracks {
            // SAFETY: as for the action above.
            unsafe {
                put(out.tracks, out.tracks_cap, &t.tracks, "tracks")?;
                put(
                    out.query_points,
                    out.query_points_cap,
                    &t.query_points,
                    "query points",
                )?;
            }
            flags |= SAMTM_HAS_TRACKS;
            (out.track_views, out.track_points, out.track_len) =
                (t.views as u32, t.points as u32, t.len as u32);
        }
        out.step_index = r.step_index;
        out.action_dim = a as u32;
        out.chunk_len = r.chunk_len as u32;
        out.chunk_row = r.chunk_row as u32;
        out.period = r.period as u32;
        out.flags = flags;
        out.timings_us = r.timings_us;
        out.round_trip_ns = u64::try_from(r.round_trip.as_nanos()).unwrap_or(u64::MAX);
        Ok(())
    })
}

/// Tells a sleeping service that a request follows soon (`Client::prewake`).
///
/// # Safety
/// `client` is a live handle; `err` has room for `err_len` bytes.
#[no_mangle]
pub unsafe extern "C" fn samtm_prewake(
    client: *mut SamtmClient,
    err: *mut c_char,
    err_len: usize,
) -> i32 {
    guarded(err, err_len, || {
        // SAFETY: the caller's contract.
        let h = unsafe { handle(client)? };
        h.client.prewake();
        Ok(())
    })
}

/// Ends the session on the service side now.
///
/// # Safety
/// `client` is a live handle; `err` has room for `err_len` bytes.
#[no_mangle]
pub unsafe extern "C" fn samtm_end_session(
    client: *mut SamtmClient,
    err: *mut c_char,
    err_len: usize,
) -> i32 {
    guarded(err, err_len, || {
        // SAFETY: the caller's contract.
        let h = unsafe { handle(client)? };
        Ok(h.client.end_session()?)
    })
}

/// Writes the service's `NUM_METRICS` metrics (`Metric` order) to `metrics`.
///
/// # Safety
/// `client` is a live handle; `metrics` has room for `cap` values; `err` for `err_len` bytes.
#[no_mangle]
pub unsafe extern "C" fn samtm_health(
    client: *mut SamtmClient,
    metrics: *mut u64,
    cap: u32,
    err: *mut c_char,
    err_len: usize,
) -> i32 {
    guarded(err, err_len, || {
        // SAFETY: the caller's contract.
        let h = unsafe { handle(client)? };
        if metrics.is_null() || (cap as usize) < NUM_METRICS {
            return Err(invalid(format!(
                "room for {cap} metrics; {NUM_METRICS} needed"
            )));
        }
        let health = h.client.health()?;
        // SAFETY: room for `cap >= NUM_METRICS` values.
        unsafe { std::ptr::copy_nonoverlapping(health.metrics.as_ptr(), metrics, NUM_METRICS) };
        Ok(())
    })
}

/// Revision of this C ABI (the structs and signatures above); raise it with any change, and
/// `_ABI_REVISION` in client/python/samtm/native.py with it.
pub const ABI_REVISION: u32 = 1;

/// The ABI's version: the protocol version times 100 plus `ABI_REVISION`, so a Python client
/// refuses a library built from another protocol or another ABI.
#[no_mangle]
pub extern "C" fn samtm_native_version() -> u32 {
    samtm_shm_schemas::PROTOCOL_VERSION * 100 + ABI_REVISION
}

#[cfg(test)]
mod tests {
    use super::*;

    fn message(buf: &[c_char]) -> String {
        // SAFETY: write_message always NUL-terminates inside the buffer.
        unsafe { CStr::from_ptr(buf.as_ptr()) }
            .to_string_lossy()
            .into_owned()
    }

    #[test]
    fn messages_are_truncated_and_terminated() {
        let mut buf = [1 as c_char; 8];
        write_message(buf.as_mut_ptr(), buf.len(), "a long message");
        assert_eq!(message(&buf), "a long ");
        write_message(std::ptr::null_mut(), 0, "ignored");
    }

    #[test]
    fn null_and_bad_arguments_are_typed_errors_not_crashes() {
        let mut err = [0 as c_char; 128];
        let mut out: *mut SamtmClient = std::ptr::null_mut();
        // SAFETY: valid pointers; the wait mode is refused before anything connects.
        let code = unsafe {
            samtm_connect(
                std::ptr::null(),
                std::ptr::null(),
                0.1,
                1.0,
                7,
                1,
                &mut out,
                err.as_mut_ptr(),
                err.len(),
            )
        };
        assert_eq!(code, SAMTM_ERR_INVALID_INPUT);
        assert!(message(&err).contains("wait mode 7"), "{}", message(&err));
        assert!(out.is_null());
        // SAFETY: a null handle is refused before any dereference.
        let code = unsafe {
            samtm_step(
                std::ptr::null_mut(),
                std::ptr::null(),
                0,
                std::ptr::null(),
                0,
                0,
                std::ptr::null(),
                0,
                0,
                std::ptr::null(),
                std::ptr::null_mut(),
                err.as_mut_ptr(),
                err.len(),
            )
        };
        assert_eq!(code, SAMTM_ERR_INVALID_INPUT);
        assert_eq!(message(&err), "null client handle");
        // SAFETY: null is ignored.
        unsafe { samtm_close(std::ptr::null_mut()) };
    }

    #[test]
    fn a_missing_service_is_not_found_within_the_timeout() {
        let mut err = [0 as c_char; 256];
        let mut out: *mut SamtmClient = std::ptr::null_mut();
        let name = c"samtm-native-test-nobody";
        let domain = c"samtmnativetest";
        let started = std::time::Instant::now();
        // SAFETY: valid strings and pointers.
        let code = unsafe {
            samtm_connect(
                name.as_ptr(),
                domain.as_ptr(),
                0.2,
                1.0,
                0,
                1,
                &mut out,
                err.as_mut_ptr(),
                err.len(),
            )
        };
        assert_eq!(code, SAMTM_ERR_NOT_FOUND, "{}", message(&err));
        assert!(message(&err).contains("samtm-native-test-nobody"));
        assert!(started.elapsed() < Duration::from_secs(5));
        assert!(out.is_null());
    }

    #[test]
    fn views_are_checked_before_use() {
        let rgb = [0u8; 12];
        let mut slots = [View {
            role: ViewRole::External,
            width: 0,
            height: 0,
            rgb: &[],
            segmentation: None,
        }; MAX_VIEWS];
        let bad_role = [SamtmView {
            role: 9,
            width: 2,
            height: 2,
            rgb: rgb.as_ptr(),
            seg: std::ptr::null(),
        }];
        // SAFETY: one view whose buffer holds 2 x 2 x 3 bytes.
        let e = unsafe { borrow_views(bad_role.as_ptr(), 1, &mut slots) };
        assert!(matches!(e, Err(Failure(SAMTM_ERR_INVALID_INPUT, m)) if m.contains("role 9")));
        // SAFETY: no views are read.
        let e = unsafe { borrow_views(bad_role.as_ptr(), 5, &mut slots) };
        assert!(matches!(e, Err(Failure(SAMTM_ERR_INVALID_INPUT, _))));
        let good = [SamtmView {
            role: 1,
            ..bad_role[0]
        }];
        // SAFETY: as above.
        let n = unsafe { borrow_views(good.as_ptr(), 1, &mut slots) };
        assert!(matches!(n, Ok(1)));
        assert_eq!(slots[0].role, ViewRole::Wrist);
        assert_eq!(slots[0].rgb.len(), 12);
        assert!(slots[0].segmentation.is_none());
    }

    #[test]
    fn small_output_buffers_are_refused() {
        let mut dst = [0f32; 2];
        // SAFETY: room for 2 floats.
        let e = unsafe { put(dst.as_mut_ptr(), 2, &[1.0, 2.0, 3.0], "action") };
        assert!(matches!(e, Err(Failure(SAMTM_ERR_PROTOCOL, m)) if m.contains("room for 2")));
        // SAFETY: as above.
        assert!(unsafe { put(dst.as_mut_ptr(), 2, &[4.0, 5.0], "action") }.is_ok());
        assert_eq!(dst, [4.0, 5.0]);
    }
}
