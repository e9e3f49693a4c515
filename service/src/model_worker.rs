//! The model off the transport loop: one thread owns the engine and runs one batch at a time,
//! while the loop keeps answering steps between queries, health and end-session requests.
//!
//! The loop hands over a [`Job`]: every member's request header and payload (the bytes stay
//! in the client's shared memory; the loop keeps the request alive until the job is back),
//! the sampled query points, the sessions' model states and the output buffers. The worker
//! gives the same job back with the result, so nothing is allocated per step for the buffers.
//! With `model_thread` off the engine runs inline, as before (the loop waits for it).

use std::panic::AssertUnwindSafe;
use std::sync::mpsc::{sync_channel, Receiver, SyncSender};
use std::thread::JoinHandle;

use samtm_shm_schemas::{validate, RequestHeader};
use tracing::warn;

use crate::engine::{BatchOutput, Engine, EngineError, EngineInput, EngineTimings};
use crate::transport::Waker;

/// A request's payload in shared memory, borrowed across the thread boundary.
#[derive(Debug, Clone, Copy)]
pub(crate) struct SharedPayload {
    ptr: *const u8,
    len: usize,
}

// SAFETY: the pointer is only read (never written) by the worker, and only while the loop
// thread holds the `ActiveRequest` it came from (see `Job`), which keeps the client's segment
// mapped; the loop does not reap dead processes while a job is out.
#[allow(unsafe_code)]
unsafe impl Send for SharedPayload {}

impl SharedPayload {
    /// Borrows `payload`; valid while the request it belongs to is alive.
    pub(crate) fn new(payload: &[u8]) -> Self {
        Self {
            ptr: payload.as_ptr(),
            len: payload.len(),
        }
    }

    /// The payload bytes.
    ///
    /// # Safety
    /// The request the payload came from must still be alive and its memory mapped.
    #[allow(unsafe_code)]
    unsafe fn bytes<'a>(self) -> &'a [u8] {
        // SAFETY: the caller guarantees the request is alive, so ptr..ptr+len is the mapped
        // payload it was made from; the bytes are plain u8, any value is valid.
        unsafe { std::slice::from_raw_parts(self.ptr, self.len) }
    }
}

/// One batch for the engine, and its buffers.
#[derive(Debug)]
pub(crate) struct Job<S> {
    /// Each member's header (copied) and payload (borrowed), in batch order.
    pub inputs: Vec<(RequestHeader, SharedPayload)>,
    /// B x V x P x 2 query points.
    pub query_points: Vec<f32>,
    /// Points per member (V x P x 2).
    pub points_per_member: usize,
    /// Each member's session state (the engine updates them on success).
    pub states: Vec<S>,
    /// Add the frames to the histories only (`Engine::observe`), no chunks.
    pub observe_only: bool,
    /// Chunks and tracks.
    pub out: BatchOutput,
    /// The engine's answer (set by `run`).
    pub result: Result<EngineTimings, EngineError>,
}

/// Runs the job on the engine, turning a panic into an error (the service must outlive a
/// model that panics).
fn run_job<E: Engine>(engine: &mut E, job: &mut Job<E::State>) {
    let result = std::panic::catch_unwind(AssertUnwindSafe(|| {
        let mut inputs = Vec::with_capacity(job.inputs.len());
        for (b, (header, payload)) in job.inputs.iter().enumerate() {
            // SAFETY: the loop holds every member's request until the job comes back.
            #[allow(unsafe_code)]
            let bytes = unsafe { payload.bytes() };
            let step = validate::step(header, bytes)
                .map_err(|e| EngineError::Input(format!("request changed while queued: {e}")))?;
            let n = job.points_per_member;
            let query_points = job
                .query_points
                .get(b * n..(b + 1) * n)
                .ok_or_else(|| EngineError::Input("query points missing".into()))?;
            inputs.push(EngineInput { step, query_points });
        }
        if job.observe_only {
            engine.observe(&inputs, &mut job.states)
        } else {
            engine.run(&inputs, &mut job.states, &mut job.out)
        }
    }));
    job.result = result.unwrap_or_else(|_| {
        Err(EngineError::Model(
            "the model panicked; the step was not recorded".into(),
        ))
    });
}

/// Where the engine runs: on the loop's thread, or on its own.
#[derive(Debug)]
pub(crate) enum Executor<E: Engine> {
    /// The loop waits for every batch.
    Inline {
        engine: E,
        done: Option<Job<E::State>>,
    },
    /// A worker thread; `busy` while a job is out. `refused` holds a job the worker could not
    /// take (it stopped), answered with an error.
    Thread {
        jobs: Option<SyncSender<Job<E::State>>>,
        done: Receiver<Job<E::State>>,
        worker: Option<JoinHandle<()>>,
        busy: bool,
        refused: Option<Job<E::State>>,
    },
}

impl<E: Engine> Executor<E> {
    /// Runs the engine inline.
    pub(crate) fn inline(engine: E) -> Self {
        Self::Inline { engine, done: None }
    }

    /// Moves the engine to a worker thread, which wakes the loop through `waker` (opened in
    /// the worker: iceoryx2 ports stay on the thread that made them) when a job is done.
    pub(crate) fn thread(
        engine: E,
        waker: impl FnOnce() -> Option<Waker> + Send + 'static,
    ) -> std::io::Result<Self> {
        let (jobs_tx, jobs_rx) = sync_channel::<Job<E::State>>(1);
        let (done_tx, done_rx) = sync_channel::<Job<E::State>>(1);
        let worker = std::thread::Builder::new()
            .name("samtm-model".into())
            .spawn(move || {
                let mut engine = engine;
                let waker = waker();
                while let Ok(mut job) = jobs_rx.recv() {
                    run_job(&mut engine, &mut job);
                    if done_tx.send(job).is_err() {
                        break;
                    }
                    if let Some(w) = &waker {
                        w.wake();
                    }
                }
            })?;
        Ok(Self::Thread {
            jobs: Some(jobs_tx),
            done: done_rx,
            worker: Some(worker),
            busy: false,
            refused: None,
        })
    }

    /// True while a job is out (a thread executor only).
    pub(crate) fn busy(&self) -> bool {
        match self {
            Self::Inline { done, .. } => done.is_some(),
            Self::Thread { busy, refused, .. } => *busy || refused.is_some(),
        }
    }

    /// Starts `job` (inline: runs it now). Call only when not busy.
    pub(crate) fn start(&mut self, mut job: Job<E::State>) {
        match self {
            Self::Inline { engine, done } => {
                run_job(engine, &mut job);
                *done = Some(job);
            }
            Self::Thread {
                jobs,
                busy,
                refused,
                ..
            } => {
                let sent = match jobs.as_ref() {
                    Some(tx) => tx.send(job).map_err(|e| e.0),
                    None => Err(job),
                };
                match sent {
                    Ok(()) => *busy = true,
                    Err(mut job) => {
                        // The worker is gone (run_job catches panics, so only at shutdown).
                        warn!("model thread stopped");
                        job.result = Err(EngineError::Model("model thread stopped".into()));
                        *refused = Some(job);
                    }
                }
            }
        }
    }

    /// The finished job, if there is one; with `wait`, blocks until the job out is back.
    pub(crate) fn finished(&mut self, wait: bool) -> Option<Job<E::State>> {
        match self {
            Self::Inline { done, .. } => done.take(),
            Self::Thread {
                done,
                busy,
                refused,
                ..
            } => {
                if let Some(job) = refused.take() {
                    return Some(job);
                }
                if !*busy {
                    return None;
                }
                let job = if wait {
                    done.recv().ok()
                } else {
                    done.try_recv().ok()
                };
                if job.is_some() {
                    *busy = false;
                }
                job
            }
        }
    }
}

impl<E: Engine> Drop for Executor<E> {
    fn drop(&mut self) {
        if let Self::Thread { jobs, worker, .. } = self {
            // Closing the channel ends the worker's loop.
            jobs.take();
            if let Some(handle) = worker.take() {
                let _ = handle.join();
            }
        }
    }
}
