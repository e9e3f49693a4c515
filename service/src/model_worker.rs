//! The model off the transport loop: one thread owns the engine and runs one batch at a time,
//! while the loop keeps answering steps between queries, health and end-session requests.
//!
//! The loop hands over a [`Job`]: every member's request header and payload (the bytes stay
//! in the client's shared memory; the loop keeps the request alive until the job is back),
//! the sampled query points, the sessions' model states and the output buffers. The worker
//! gives the same job back with the result, so nothing is allocated per step for the buffers.
//! With `model_thread` off, or while only one session is open, the loop runs the batch itself
//! (nobody could be kept waiting, and the hand-off costs tens of microseconds on a VM).

use std::panic::AssertUnwindSafe;
use std::sync::mpsc::{sync_channel, Receiver, SyncSender};
use std::sync::{Arc, Mutex, MutexGuard};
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

/// Where the engine runs. The engine sits behind a mutex that only one batch at a time takes:
/// the loop runs a batch itself when asked to (`start(.., inline: true)`: with the model
/// thread off, or while a single session is open and nobody could be kept waiting, which saves
/// the thread hand-off of tens of microseconds), else the model thread runs it.
#[derive(Debug)]
pub(crate) struct Executor<E: Engine> {
    engine: Arc<Mutex<E>>,
    /// The model thread, if any.
    worker: Option<Worker<E::State>>,
    /// A job run inline (or refused by a stopped worker), returned by the next `finished`.
    done_here: Option<Job<E::State>>,
}

#[derive(Debug)]
struct Worker<S> {
    jobs: Option<SyncSender<Job<S>>>,
    done: Receiver<Job<S>>,
    handle: Option<JoinHandle<()>>,
    /// A job is out on the thread.
    busy: bool,
}

fn lock<E>(engine: &Mutex<E>) -> MutexGuard<'_, E> {
    // run_job catches panics inside the lock, so the mutex is not poisoned in practice; if it
    // were, the engine is still the one to use.
    engine
        .lock()
        .unwrap_or_else(|poisoned| poisoned.into_inner())
}

impl<E: Engine> Executor<E> {
    /// Every batch runs on the loop's thread.
    pub(crate) fn inline(engine: E) -> Self {
        Self {
            engine: Arc::new(Mutex::new(engine)),
            worker: None,
            done_here: None,
        }
    }

    /// With a model thread, which wakes the loop through `waker` (opened on that thread:
    /// iceoryx2 ports stay on the thread that made them) when a job is done. `waker` is the
    /// thread's set-up: it runs there first (the server also sets the thread's priority in it).
    pub(crate) fn thread(
        engine: E,
        waker: impl FnOnce() -> Option<Waker> + Send + 'static,
    ) -> std::io::Result<Self> {
        let engine = Arc::new(Mutex::new(engine));
        let (jobs_tx, jobs_rx) = sync_channel::<Job<E::State>>(1);
        let (done_tx, done_rx) = sync_channel::<Job<E::State>>(1);
        let shared = engine.clone();
        let (ready_tx, ready_rx) = sync_channel::<()>(1);
        let handle = std::thread::Builder::new()
            .name("samtm-model".into())
            .spawn(move || {
                let waker = waker();
                let _ = ready_tx.send(());
                while let Ok(mut job) = jobs_rx.recv() {
                    run_job(&mut *lock(&shared), &mut job);
                    if done_tx.send(job).is_err() {
                        break;
                    }
                    if let Some(w) = &waker {
                        w.wake();
                    }
                }
            })?;
        // The service is ready once its model thread is: its set-up (the waker's ports) is
        // done before the first request, not at some point while requests are served (on a
        // loaded machine a new thread can wait long for its first time slice).
        let _ = ready_rx.recv();
        Ok(Self {
            engine,
            worker: Some(Worker {
                jobs: Some(jobs_tx),
                done: done_rx,
                handle: Some(handle),
                busy: false,
            }),
            done_here: None,
        })
    }

    /// True while a job is out or not yet collected.
    pub(crate) fn busy(&self) -> bool {
        self.done_here.is_some() || self.worker.as_ref().is_some_and(|w| w.busy)
    }

    /// Starts `job`: on the loop's thread when `inline` (or without a model thread), which
    /// runs it now, else on the model thread. Call only when not busy.
    pub(crate) fn start(&mut self, mut job: Job<E::State>, inline: bool) {
        let Some(worker) = self.worker.as_mut().filter(|_| !inline) else {
            run_job(&mut *lock(&self.engine), &mut job);
            self.done_here = Some(job);
            return;
        };
        let sent = match worker.jobs.as_ref() {
            Some(tx) => tx.send(job).map_err(|e| e.0),
            None => Err(job),
        };
        match sent {
            Ok(()) => worker.busy = true,
            Err(mut job) => {
                // The thread is gone (run_job catches panics, so only at shutdown).
                warn!("model thread stopped");
                job.result = Err(EngineError::Model("model thread stopped".into()));
                self.done_here = Some(job);
            }
        }
    }

    /// The finished job, if there is one; with `wait`, blocks until the job out is back.
    pub(crate) fn finished(&mut self, wait: bool) -> Option<Job<E::State>> {
        if let Some(job) = self.done_here.take() {
            return Some(job);
        }
        let worker = self.worker.as_mut().filter(|w| w.busy)?;
        let job = if wait {
            worker.done.recv().ok()
        } else {
            worker.done.try_recv().ok()
        };
        if job.is_some() {
            worker.busy = false;
        }
        job
    }
}

impl<E: Engine> Drop for Executor<E> {
    fn drop(&mut self) {
        if let Some(worker) = self.worker.as_mut() {
            // Closing the channel ends the thread's loop.
            worker.jobs.take();
            if let Some(handle) = worker.handle.take() {
                let _ = handle.join();
            }
        }
    }
}
