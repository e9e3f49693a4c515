//! The serving loop: receive, validate, look up the session, answer steps between queries from
//! the session's chunks, batch the query steps, hand the batch to the engine (on the model
//! thread, `model_worker`, so the loop keeps answering everything else meanwhile), ensemble and
//! answer. No allocation proportional to a request's payload: images are read where the client
//! wrote them, in shared memory.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use iceoryx2::identifiers::UniqueClientId;
use iceoryx2::node::DeadNodeView;
use iceoryx2::prelude::ipc;
use samtm_sampler::{Sampler, Scratch};
use samtm_shm_schemas::client_to_service::{FLAG_NOTIFY, FLAG_OVERRIDE_DECAY, FLAG_WANT_TRACKS};
use samtm_shm_schemas::payload::{write_f32s, ResponseLayout};
use samtm_shm_schemas::service_to_client::{
    RESP_FLAG_HAS_TRACKS, RESP_FLAG_MODEL_RAN, RESP_FLAG_REPLAYED,
};
use samtm_shm_schemas::timeline::{self, Mark};
use samtm_shm_schemas::validate::{self, StepRef, TaskRef};
use samtm_shm_schemas::{
    domain, Metric, RequestHeader, RequestKind, ResponseHeader, Stage, Status, MAX_RESPONSE_BYTES,
    NUM_STAGES,
};
use tracing::{debug, debug_span, info, trace_span, warn};

use crate::config::{ServiceConfig, WaitMode};
use crate::engine::{BatchOutput, Engine, EngineError, EngineSpec, EngineTimings};
use crate::ensembler::EnsembleParams;
use crate::metrics::Metrics;
use crate::model_worker::{Executor, Job, SharedPayload};
use crate::query_points;
use crate::refusal::Refusal;
use crate::repository::ModelNames;
use crate::session::{Session, SessionError, SessionTable};
use crate::transport::{DeadNodeWatch, Request, Signal, Transport, TransportError, Waker};

/// Why the server stopped with an error.
#[derive(Debug, thiserror::Error)]
pub enum ServerError {
    /// iceoryx2 failed.
    #[error(transparent)]
    Transport(#[from] TransportError),
    /// The config is invalid.
    #[error(transparent)]
    Config(#[from] crate::config::ConfigError),
    /// The checkpoint's sampling config is invalid.
    #[error("sampling config: {0}")]
    Sampling(#[from] samtm_sampler::ConfigError),
    /// The model thread could not be started.
    #[error("starting the model thread: {0}")]
    Thread(#[from] std::io::Error),
}

struct Pending {
    request: Request,
    received: Instant,
    queued: Instant,
    timings: [u32; NUM_STAGES],
    /// A step between queries whose frame only enters the history (answered from the
    /// session's chunks once it has).
    observe_only: bool,
    /// The session's generation when queued: a session restarted meanwhile is another one.
    generation: u64,
}

/// When a batch started and when its query points were sampled (for the per-stage timings).
#[derive(Debug, Clone, Copy)]
struct BatchClock {
    start: Instant,
    sampled: Instant,
}

fn us(d: Duration) -> u32 {
    d.as_micros().min(u32::MAX as u128) as u32
}

/// How often the service looks for killed processes to clean up after (and sessions to release).
const REAP_INTERVAL: Duration = Duration::from_millis(250);

/// Initial capacity of the queue of model steps: every client's active requests at once, so
/// the queue does not grow while serving.
const QUEUE_CAPACITY: usize = 64;

/// A running service around an engine.
pub struct Server<E: Engine> {
    /// First field, so it is dropped first: a worker still reading a batch's payloads is
    /// joined before the requests that hold them (`batch`) are released.
    executor: Executor<E>,
    spec: EngineSpec,
    config: ServiceConfig,
    /// Lists the nodes off the loop; the loop cleans up only after it saw a dead one.
    dead_node_watch: DeadNodeWatch,
    transport: Transport,
    sessions: SessionTable<E::State>,
    metrics: Metrics,
    sampler: Option<Sampler>,
    /// The models a session may name at its start (a repository), else None: one model.
    models: Option<Arc<ModelNames>>,
    scratch: Scratch,
    /// Model steps received and not yet run, in the order received.
    pending: Vec<Pending>,
    /// The batch being run (taken from the front of `pending`; kept for its capacity). Its
    /// requests stay here, alive, while the model reads their payloads.
    batch: Vec<Pending>,
    /// When the batch started and was sampled.
    batch_clock: BatchClock,
    /// The batch members' states from before the run.
    batch_before: Vec<E::State>,
    /// The job's input list, kept for its capacity.
    job_inputs: Vec<(RequestHeader, SharedPayload)>,
    /// A cleanup after dead processes waits for the batch out on the model thread.
    reap_due: bool,
    batch_started: Option<Instant>,
    out: BatchOutput,
    query_points: Vec<f32>,
    query_labels: Vec<u8>,
    states: Vec<E::State>,
    staging: Vec<u8>,
    action: Vec<f32>,
    alive: Vec<u128>,
    dead_nodes: Vec<DeadNodeView<ipc::Service>>,
    dead_clients: Vec<UniqueClientId>,
    last_housekeeping: Instant,
    last_reap: Instant,
    stop: Arc<AtomicBool>,
}

impl<E: Engine> std::fmt::Debug for Server<E> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Server")
            .field("name", &self.config.name)
            .field("sessions", &self.sessions.len())
            .finish_non_exhaustive()
    }
}

impl<E: Engine> Server<E> {
    /// Opens the ports and pre-allocates every buffer of the serving path.
    pub fn new(config: ServiceConfig, engine: E) -> Result<Self, ServerError> {
        config.validate()?;
        let domain_name = domain::resolve(config.domain.as_deref());
        let transport = Transport::open(&domain_name, &config.name)?;
        let spec = engine.spec().clone();
        let models = engine.models();
        let sampler = match &spec.sampling {
            Some(s) if spec.points_per_view > 0 => Some(Sampler::new(s.clone())?),
            _ => None,
        };
        let max_batch = config.batching.max_batch;
        let per_view_points = spec.views.len() * spec.points_per_view;
        let out = BatchOutput::with_capacity(&spec, max_batch);
        let action = vec![0.0; spec.action_dim];
        info!(name = %config.name, domain = %domain_name, engine = %spec.description,
              wait_mode = ?config.wait_mode, batching = ?config.batching,
              model_thread = config.model_thread, "service ports open");
        let executor = if config.model_thread {
            let (domain, name) = (domain_name.clone(), config.name.clone());
            let priority = config.compute_priority;
            Executor::thread(engine, move || {
                crate::priority::set_this_thread_or_warn(priority, "samtm-model");
                match Waker::open(&domain, &name) {
                    Ok(w) => Some(w),
                    Err(e) => {
                        warn!(error = %e, "the model thread cannot wake the loop; it polls");
                        None
                    }
                }
            })?
        } else {
            Executor::inline(engine)
        };
        let dead_node_watch = transport.watch_dead_nodes(REAP_INTERVAL)?;
        Ok(Self {
            executor,
            spec,
            dead_node_watch,
            sessions: SessionTable::new(config.max_sessions),
            metrics: Metrics::new(),
            sampler,
            models,
            scratch: Scratch::new(),
            pending: Vec::with_capacity(QUEUE_CAPACITY.max(max_batch)),
            batch: Vec::with_capacity(max_batch),
            batch_clock: BatchClock {
                start: Instant::now(),
                sampled: Instant::now(),
            },
            batch_before: Vec::with_capacity(max_batch),
            job_inputs: Vec::with_capacity(max_batch),
            reap_due: false,
            batch_started: None,
            out,
            query_points: vec![0.0; max_batch * per_view_points * 2],
            query_labels: vec![0; max_batch * per_view_points],
            states: Vec::with_capacity(max_batch),
            staging: vec![0; MAX_RESPONSE_BYTES],
            action,
            alive: Vec::with_capacity(64),
            dead_nodes: Vec::with_capacity(16),
            dead_clients: Vec::with_capacity(16),
            last_housekeeping: Instant::now(),
            last_reap: Instant::now(),
            stop: Arc::new(AtomicBool::new(false)),
            transport,
            config,
        })
    }

    /// A flag that stops `serve` when set (for in-process use; signals also stop it).
    pub fn stop_flag(&self) -> Arc<AtomicBool> {
        self.stop.clone()
    }

    /// Serves until SIGTERM/SIGINT or the stop flag.
    pub fn serve(&mut self) -> Result<(), ServerError> {
        info!(name = %self.config.name, "serving");
        let housekeeping = Duration::from_millis(self.config.housekeeping_ms);
        let max_wait = Duration::from_micros(self.config.batching.max_wait_us);
        let spin = Duration::from_micros(self.config.spin_before_sleep_us);
        let wake_spin = Duration::from_micros(self.config.wake_spin_us);
        let mut last_activity = Instant::now();
        // After a client's wake-up: spin until then for its request (`wake_spin_us`).
        let mut spin_until = Instant::now();
        loop {
            let now = Instant::now();
            if now.duration_since(self.last_housekeeping) >= housekeeping {
                self.last_housekeeping = now;
                if self.housekeeping(now) == Signal::Stop {
                    break;
                }
            }
            let mut received = false;
            loop {
                let request = match self.transport.receive() {
                    Ok(Some(request)) => request,
                    Ok(None) => break,
                    Err(e) => {
                        // A client that died mid-send can break its connection; keep serving.
                        debug!(error = %e, "receive failed");
                        break;
                    }
                };
                received = true;
                spin_until = Instant::now(); // what a wake-up announced has come
                if request.user_header().kind == RequestKind::Step as u32 {
                    timeline::mark(Mark::ServiceReceived, request.user_header().step_index);
                }
                self.handle(request, Instant::now());
            }
            if let Some(job) = self.executor.finished(false) {
                self.finish_batch(job);
                last_activity = Instant::now();
            }
            // Everything received so far is queued before any of it runs: a client that sends
            // again at once must not overtake the others (iceoryx2 hands out requests by
            // connection order, so running mid-drain starved the later clients).
            if let (Some(started), false) = (self.batch_started, self.executor.busy()) {
                if !self.config.batching.enabled
                    || self.pending.len() >= self.config.batching.max_batch
                    || started.elapsed() >= max_wait
                    || self.nobody_else_due()
                {
                    self.start_batch();
                    last_activity = Instant::now();
                    continue;
                }
            }
            if received {
                last_activity = Instant::now();
                continue;
            }
            match self.config.wait_mode {
                WaitMode::Poll => std::hint::spin_loop(),
                WaitMode::Blocking
                    if last_activity.elapsed() < spin || Instant::now() < spin_until =>
                {
                    std::hint::spin_loop()
                }
                WaitMode::Blocking => {
                    // Notifications of requests already taken while spinning would end the
                    // sleep at once: forget them, then look once more before sleeping (a
                    // request is sent before its notification, so none is lost).
                    if self.transport.drain_notifications() {
                        continue;
                    }
                    let mut timeout = housekeeping.saturating_sub(self.last_housekeeping.elapsed());
                    if let (Some(started), false) = (self.batch_started, self.executor.busy()) {
                        timeout = timeout.min(max_wait.saturating_sub(started.elapsed()));
                    }
                    match self
                        .transport
                        .wait_for_requests(timeout.max(Duration::from_micros(1)))
                    {
                        // A client's wake-up: its request is sent or follows (a pre-wake).
                        Ok(true) => {
                            timeline::mark(Mark::ServiceWoken, u64::MAX);
                            spin_until = Instant::now() + wake_spin;
                        }
                        Ok(false) => {}
                        Err(e) => {
                            // EINTR from SIGTERM/SIGINT lands here; the next housekeeping stops.
                            debug!(error = %e, "waiting for requests failed");
                            std::thread::sleep(Duration::from_millis(1));
                        }
                    }
                }
            }
        }
        self.run_pending();
        if let Err(e) = timeline::dump() {
            warn!(error = %e, "writing the timeline failed");
        }
        info!(name = %self.config.name, requests = self.metrics.get(Metric::Requests),
              "service stopped");
        Ok(())
    }

    /// True when no open session outside the batch is due for a model step, so waiting longer
    /// cannot grow the batch.
    fn nobody_else_due(&self) -> bool {
        let (pending, running) = (&self.pending, &self.batch);
        self.sessions.due_excluding(self.spec.lookback, |id| {
            pending
                .iter()
                .chain(running.iter())
                .any(|p| p.request.user_header().session_id == id)
        }) == 0
    }

    fn housekeeping(&mut self, now: Instant) -> Signal {
        let _span = trace_span!("housekeeping").entered();
        if self.stop.load(Ordering::Relaxed) || self.transport.check_signals() == Signal::Stop {
            info!("termination requested");
            return Signal::Stop;
        }
        if self.config.wait_mode == WaitMode::Poll {
            self.transport.drain_notifications();
        }
        // Listing the nodes reads a directory and one file per node: the watch thread does it
        // and the loop lists them itself only when one is dead (or a cleanup is still due).
        if now.duration_since(self.last_reap) >= REAP_INTERVAL {
            self.last_reap = now;
            if self.dead_node_watch.take_seen() || self.reap_due {
                self.reap_dead_processes();
            }
        }
        if !self.sessions.is_empty() {
            let mut alive = std::mem::take(&mut self.alive);
            let transport = &self.transport;
            let dead = self.sessions.release_dead(|out| {
                alive.clear();
                transport.alive_clients(&mut alive);
                out.extend_from_slice(&alive);
            });
            self.alive = alive;
            let idle = self.sessions.expire_idle(now, self.config.idle_timeout());
            if dead + idle > 0 {
                info!(dead, idle, open = self.sessions.len(), "sessions released");
            }
            self.metrics.add(Metric::SessionsReleasedDead, dead as u64);
            self.metrics.add(Metric::SessionsReleasedIdle, idle as u64);
        }
        Signal::None
    }

    /// Removes what killed processes left in shared memory, after letting go of everything of
    /// theirs that the server still holds.
    ///
    /// Why in this order: iceoryx2 0.10's server keeps the connection of a removed client in a
    /// side list while one of its requests is unread or borrowed, and that list can lose
    /// entries (its indices and reused slot keys go stale), leaking a `.connection` file and a
    /// mapped segment each time (D3 in docs/reliability.md). Dropping the dead clients' queued
    /// requests and draining their unread ones before the cleanup means their connections are
    /// removed at once. samtm clients never clean up dead nodes themselves
    /// (`domain::client_config`), so this is the only place it happens while serving.
    fn reap_dead_processes(&mut self) {
        // A batch out on the model thread reads its members' payloads in their clients'
        // segments: nothing is removed until it is back (`finish_batch` calls this again).
        if self.executor.busy() {
            self.reap_due = true;
            return;
        }
        self.reap_due = false;
        self.dead_nodes.clear();
        self.transport.dead_nodes(&mut self.dead_nodes);
        if self.dead_nodes.is_empty() {
            return;
        }
        let _span = trace_span!("reap", nodes = self.dead_nodes.len()).entered();
        self.dead_clients.clear();
        self.transport
            .clients_of(&self.dead_nodes, &mut self.dead_clients);
        let dead = &self.dead_clients;
        self.pending.retain(|p| !dead.contains(&p.request.origin()));
        if self.pending.is_empty() {
            self.batch_started = None;
        }
        while let Ok(Some(request)) = self.transport.receive() {
            if self.dead_clients.contains(&request.origin()) {
                continue;
            }
            self.handle(request, Instant::now());
        }
        let nodes = self.dead_nodes.len();
        // Exactly the processes prepared for above: one that died since is handled next time.
        self.transport.remove_dead_nodes(&mut self.dead_nodes);
        debug!(
            nodes,
            clients = self.dead_clients.len(),
            "dead processes cleaned up"
        );
    }

    /// Runs every queued model step, in the order received, and waits for the last batch
    /// (at shutdown).
    fn run_pending(&mut self) {
        loop {
            if let Some(job) = self.executor.finished(true) {
                self.finish_batch(job);
            }
            if self.pending.is_empty() && !self.executor.busy() {
                return;
            }
            if !self.executor.busy() {
                self.start_batch();
            }
        }
    }

    fn handle(&mut self, request: Request, received: Instant) {
        self.metrics.add(Metric::Requests, 1);
        let header = *request.user_header();
        let kind = {
            let _span = trace_span!("validate").entered();
            validate::kind(&header)
        };
        match kind {
            Err(e) => self.reply_error(request, &header, e.into()),
            Ok(RequestKind::Health) => {
                let values = self.metrics.snapshot(self.sessions.len());
                for (chunk, v) in self.staging.chunks_exact_mut(8).zip(values) {
                    chunk.copy_from_slice(&v.to_le_bytes());
                }
                let mut resp = response_for(&header, Status::Ok);
                let len = values.len() * 8;
                self.send(request, &mut resp, len, received);
            }
            Ok(RequestKind::EndSession) => {
                self.sessions.remove(header.session_id);
                let mut resp = response_for(&header, Status::Ok);
                self.send(request, &mut resp, 0, received);
            }
            Ok(RequestKind::Step) => self.handle_step(request, header, received),
        }
    }

    fn handle_step(&mut self, request: Request, header: RequestHeader, received: Instant) {
        let mut timings = [0u32; NUM_STAGES];
        // Validate against the slice and the model; keep only facts, so `request` can move.
        let checked = {
            let _span = trace_span!("validate").entered();
            match validate::step(request.user_header(), request.payload()) {
                Err(e) => Err(e.into()),
                Ok(step) => self.check_fits_model(&step),
            }
        };
        if let Err(refusal) = checked {
            return self.reply_error(request, &header, refusal);
        }
        let after_validate = Instant::now();
        timings[Stage::Validate as usize] = us(after_validate - received);

        let span = trace_span!(
            "session",
            session = header.session_id,
            step = header.step_index
        );
        let guard = span.enter();
        if header.flags & samtm_shm_schemas::client_to_service::FLAG_EPISODE_START != 0 {
            if let Err(refusal) = self.start_session(&request, &header, after_validate) {
                drop(guard);
                return self.reply_error(request, &header, refusal);
            }
        }
        let session =
            match self
                .sessions
                .get_for_step(header.session_id, header.step_index, after_validate)
            {
                Ok(s) => s,
                Err(SessionError::Resent(step)) => {
                    drop(guard);
                    return self.answer_resent_step(request, &header, step, received);
                }
                Err(e) => {
                    drop(guard);
                    return self.reply_error(request, &header, e.into());
                }
            };
        let query =
            session.is_query_step(header.step_index) || session.ensembler.latest().is_none();
        let observe = !query && session.needs_observe(header.step_index, self.spec.lookback);
        let generation = session.generation;
        session.last_step = Some(header.step_index);
        drop(guard);
        let now = Instant::now();
        timings[Stage::Session as usize] = us(now - after_validate);

        if query || observe {
            if self.pending.is_empty() {
                self.batch_started = Some(now);
            }
            self.pending.push(Pending {
                request,
                received,
                queued: now,
                timings,
                observe_only: observe,
                generation,
            });
        } else {
            self.reply_from_chunks(request, &header, received, timings);
        }
    }

    /// Answers a step received before (the client's timeout fired first, so it sent the step
    /// again): with the copy of its reply if it was answered, with `StepRunning` while it is
    /// queued or on the model. Nothing runs and the session does not change.
    fn answer_resent_step(
        &mut self,
        request: Request,
        header: &RequestHeader,
        step: u64,
        received: Instant,
    ) {
        let id = header.session_id;
        let running = self
            .pending
            .iter()
            .chain(self.batch.iter())
            .any(|p| p.request.user_header().session_id == id);
        if running {
            return self.reply_error(
                request,
                header,
                Refusal::StepRunning(format!(
                    "step {step} is still running; send it again later to get its answer"
                )),
            );
        }
        let copy = self.sessions.get_mut(id).and_then(|s| {
            (s.episode_id == header.episode_id)
                .then(|| s.last_reply.of(step))
                .flatten()
        });
        let Some((first, body)) = copy else {
            return self.reply_error(
                request,
                header,
                Refusal::OutOfOrder(format!(
                    "step {step} was received before and its answer is gone; restart the episode"
                )),
            );
        };
        let mut resp = *first;
        let len = body.len().min(self.staging.len());
        self.staging[..len].copy_from_slice(&body[..len]);
        resp.flags |= RESP_FLAG_REPLAYED;
        resp.timings_us = [0; NUM_STAGES];
        self.metrics.add(Metric::Replays, 1);
        self.send(request, &mut resp, len, received);
    }

    fn check_fits_model(&self, step: &StepRef<'_>) -> Result<(), Refusal> {
        let spec = &self.spec;
        if step.num_views != spec.views.len() {
            return Err(Refusal::InvalidInput(format!(
                "{} views sent, the model takes {}",
                step.num_views,
                spec.views.len()
            )));
        }
        for (i, (view, role)) in step.views().zip(&spec.views).enumerate() {
            if view.role != *role {
                return Err(Refusal::InvalidInput(format!(
                    "view {i} is {:?}, the model expects {role:?}",
                    view.role
                )));
            }
        }
        if step.proprio_len() != spec.proprio_dim {
            return Err(Refusal::InvalidInput(format!(
                "{} proprio values sent, the model takes {}",
                step.proprio_len(),
                spec.proprio_dim
            )));
        }
        // Checked here, not in the engine: a bad task must fail its own step only, never the
        // batch it would have joined.
        match step.task {
            TaskRef::None => {}
            TaskRef::Embedding(bytes) if bytes.len() == spec.task_dim * 4 => {}
            TaskRef::Embedding(bytes) => {
                return Err(Refusal::InvalidInput(format!(
                    "task embedding has {} values, the model takes {}",
                    bytes.len() / 4,
                    spec.task_dim
                )));
            }
            TaskRef::Text(_) => {
                return Err(Refusal::InvalidInput(
                    "this checkpoint has no text encoder; send a task embedding".to_owned(),
                ));
            }
        }
        if let Some(sampler) = &self.sampler {
            query_points::check_masks(sampler, step)
                .map_err(|e| Refusal::MasksRequired(e.to_string()))?;
        }
        Ok(())
    }

    fn start_session(
        &mut self,
        request: &Request,
        header: &RequestHeader,
        now: Instant,
    ) -> Result<(), Refusal> {
        match (header.model_name(), &self.models) {
            (None, _) => return Err(Refusal::InvalidInput("the model name is not UTF-8".into())),
            (Some(name), Some(models)) => models.check(name).map_err(Refusal::InvalidInput)?,
            (Some(""), None) => {}
            (Some(name), None) => {
                return Err(Refusal::InvalidInput(format!(
                    "no model {name:?}: this service serves one model ({}); send no model name",
                    self.spec.description
                )))
            }
        }
        let spec = &self.spec;
        let chunk = if header.override_chunk == 0 {
            spec.chunk
        } else {
            header.override_chunk as usize
        };
        if chunk > spec.chunk {
            return Err(Refusal::InvalidInput(format!(
                "chunk override {chunk} exceeds the model's k = {}",
                spec.chunk
            )));
        }
        let period = if header.override_period == 0 {
            spec.period.min(chunk)
        } else {
            header.override_period as usize
        };
        let decay = if header.flags & FLAG_OVERRIDE_DECAY != 0 {
            header.override_decay
        } else {
            spec.decay
        };
        let params = EnsembleParams {
            chunk,
            period,
            action_dim: spec.action_dim,
            decay,
        };
        let origin = request.origin().value();
        match self.sessions.start(
            header.session_id,
            header.episode_id,
            origin,
            header.step_index,
            header.seed,
            params,
            now,
        ) {
            Ok(_) => {
                debug!(
                    session = header.session_id,
                    chunk, period, decay, "session started"
                );
                Ok(())
            }
            Err(e) => Err(e.into()),
        }
    }

    fn reply_from_chunks(
        &mut self,
        request: Request,
        header: &RequestHeader,
        received: Instant,
        mut timings: [u32; NUM_STAGES],
    ) {
        let start = Instant::now();
        let _span = trace_span!("ensemble", session = header.session_id).entered();
        let Some(session) = self.sessions.get_mut(header.session_id) else {
            return self.reply_error(
                request,
                header,
                Refusal::UnknownSession("session released".into()),
            );
        };
        let params = *session.ensembler.params();
        let layout = match ResponseLayout::plan(params.action_dim, params.chunk, 0, 0, 0) {
            Ok(l) => l,
            Err(e) => return self.reply_error(request, header, Refusal::Internal(e.to_string())),
        };
        if let Err(e) = session
            .ensembler
            .action(header.step_index, &mut self.action)
        {
            return self.reply_error(request, header, Refusal::Internal(e.to_string()));
        }
        if !all_finite(&self.action) {
            return self.reply_error(
                request,
                header,
                Refusal::Internal("non-finite ensembled action".into()),
            );
        }
        let Some((chunk_start, chunk)) = session.ensembler.latest() else {
            return self.reply_error(request, header, Refusal::Internal("no chunk stored".into()));
        };
        write_f32s(&mut self.staging, layout.action_offset, &self.action);
        write_f32s(&mut self.staging, layout.chunk_offset, chunk);
        let mut resp = response_for(header, Status::Ok);
        layout.fill_header(&mut resp);
        resp.chunk_row = (header.step_index - chunk_start) as u32;
        resp.period = params.period as u32;
        timings[Stage::Ensemble as usize] = us(start.elapsed());
        resp.timings_us = timings;
        self.send(request, &mut resp, layout.total_len, received);
    }

    /// Starts the next batch: up to `max_batch` (1 with batching off) queued model steps from
    /// the front of the queue, all queries or all frames to observe. The model runs inline or
    /// on its thread; `finish_batch` answers the members.
    fn start_batch(&mut self) {
        let size = if self.config.batching.enabled {
            self.config.batching.max_batch
        } else {
            1
        };
        let mut pending = std::mem::take(&mut self.batch);
        pending.clear();
        let observe_only = self.pending.first().is_some_and(|p| p.observe_only);
        let n = self
            .pending
            .iter()
            .take(size)
            .take_while(|p| p.observe_only == observe_only)
            .count();
        pending.extend(self.pending.drain(..n));
        if self.pending.is_empty() {
            self.batch_started = None;
        }
        let _span = debug_span!("batch_start", size = n).entered();
        let batch_start = Instant::now();
        self.sample_batch_queries(&mut pending);
        self.batch_clock = BatchClock {
            start: batch_start,
            sampled: Instant::now(),
        };
        self.batch = pending;
        if self.batch.is_empty() {
            return;
        }
        let job = self.build_job(observe_only);
        // Alone, the session has nobody to keep waiting: the loop runs its batch itself.
        let inline = self.sessions.len() <= 1;
        self.executor.start(job, inline);
        if let Some(job) = self.executor.finished(false) {
            self.finish_batch(job);
        }
    }

    /// Answers every member of the batch that `job` ran, and takes its buffers back.
    fn finish_batch(&mut self, mut job: Job<E::State>) {
        // DEBUG, not INFO: one span per batch is per request at batch size 1.
        let _span = debug_span!("batch", size = self.batch.len()).entered();
        // The metrics count passes that produce chunks; frames only observed (between
        // queries) are not model steps in the protocol's sense.
        if !job.observe_only {
            self.metrics.add(Metric::ModelRuns, 1);
            self.metrics
                .add(Metric::ModelSteps, self.batch.len() as u64);
        }
        let ran = Instant::now();
        for p in &self.batch {
            timeline::mark(Mark::ModelDone, p.request.user_header().step_index);
        }
        let result = std::mem::replace(&mut job.result, Ok(EngineTimings::default()));
        let mut states = std::mem::take(&mut job.states);
        let mut before = std::mem::take(&mut self.batch_before);
        let mut pending = std::mem::take(&mut self.batch);
        self.out = std::mem::replace(&mut job.out, BatchOutput::empty());
        self.query_points = std::mem::take(&mut job.query_points);
        let clock = self.batch_clock;
        for (b, ((p, state), old)) in pending
            .drain(..)
            .zip(states.drain(..))
            .zip(before.drain(..))
            .enumerate()
        {
            if job.observe_only {
                self.answer_observed_step(p, state, old, &result, clock);
            } else {
                self.answer_model_step(b, p, state, &old, &result, clock);
            }
        }
        debug!(us = us(ran - clock.start), "batch done");
        self.batch = pending;
        self.states = states;
        self.batch_before = before;
        job.inputs.clear();
        self.job_inputs = job.inputs;
        if self.reap_due {
            self.reap_dead_processes();
        }
    }

    /// Samples every batch member's query points; a request that no longer validates (its
    /// memory was changed after sending) or cannot be sampled is answered with an error and
    /// leaves the batch.
    fn sample_batch_queries(&mut self, pending: &mut Vec<Pending>) {
        let spec = &self.spec;
        let (views, points) = (spec.views.len(), spec.points_per_view);
        let qp_len = views * points * 2;
        let mut i = 0;
        while i < pending.len() {
            let p = &pending[i];
            let header = *p.request.user_header();
            let seed = self
                .sessions
                .get_mut(header.session_id)
                .map_or(0, |s| s.seed);
            let result = match validate::step(p.request.user_header(), p.request.payload()) {
                Err(e) => Err(Refusal::from(e)),
                Ok(step) => match &self.sampler {
                    None => Ok(()),
                    Some(sampler) => {
                        let _s = trace_span!("query_points").entered();
                        let b = i;
                        query_points::sample(
                            sampler,
                            &mut self.scratch,
                            &step,
                            seed,
                            &mut self.query_points[b * qp_len..(b + 1) * qp_len],
                            &mut self.query_labels[b * views * points..(b + 1) * views * points],
                        )
                        .map_err(Refusal::from)
                    }
                },
            };
            match result {
                Ok(()) => i += 1,
                Err(refusal) => {
                    let p = pending.remove(i);
                    self.reply_error(p.request, &header, refusal);
                }
            }
        }
    }

    /// The job for the batch: every member's header and payload, the query points, the
    /// sessions' states (taken out of the sessions; `batch_before` keeps a copy, so a step
    /// whose output is refused leaves its session's history as it was) and the output buffers.
    fn build_job(&mut self, observe_only: bool) -> Job<E::State> {
        let spec = &self.spec;
        let points_per_member = spec.views.len() * spec.points_per_view * 2;
        let mut states = std::mem::take(&mut self.states);
        states.clear();
        let mut inputs = std::mem::take(&mut self.job_inputs);
        inputs.clear();
        for p in &self.batch {
            let id = p.request.user_header().session_id;
            states.push(
                self.sessions
                    .get_mut(id)
                    .map(|s| std::mem::take(&mut s.state))
                    .unwrap_or_default(),
            );
            inputs.push((
                *p.request.user_header(),
                SharedPayload::new(p.request.payload()),
            ));
        }
        self.batch_before.clear();
        self.batch_before.extend(states.iter().cloned());
        Job {
            inputs,
            query_points: std::mem::take(&mut self.query_points),
            points_per_member,
            states,
            observe_only,
            out: std::mem::replace(&mut self.out, BatchOutput::empty()),
            result: Ok(EngineTimings::default()),
        }
    }

    /// Answers a step whose frame was added to its session's history: from the session's
    /// chunks, as any step between queries, or with an error that leaves the session as
    /// before the step.
    fn answer_observed_step(
        &mut self,
        p: Pending,
        state: E::State,
        before: E::State,
        result: &Result<EngineTimings, EngineError>,
        clock: BatchClock,
    ) {
        let header = *p.request.user_header();
        let session = match member_session(&mut self.sessions, &p) {
            Ok(s) => s,
            Err(refusal) => return self.reply_error(p.request, &header, refusal),
        };
        match result {
            Ok(t) => {
                session.state = state;
                let timings = model_timings(&p, t, clock);
                self.reply_from_chunks(p.request, &header, p.received, timings);
            }
            Err(e) => self.refuse_failed_step(p, &before, e),
        }
    }

    /// Answers a member of a failed batch: its session keeps the history from before the
    /// step (a failed batch must not reset the episode) and forgets the step, so the client
    /// can send it again.
    fn refuse_failed_step(&mut self, p: Pending, before: &E::State, e: &EngineError) {
        warn!(error = %e, "batch failed");
        let header = *p.request.user_header();
        if let Ok(session) = member_session(&mut self.sessions, &p) {
            session.state = before.clone();
            session.unrecord(header.step_index);
        }
        self.reply_error(
            p.request,
            &header,
            Refusal::Internal(format!("step not recorded, send it again: {e}")),
        );
    }

    /// Answers batch member `b` from the model's output: ensembled action, chunk and (when
    /// asked for) tracks, or an error that leaves its session as before the step.
    fn answer_model_step(
        &mut self,
        b: usize,
        p: Pending,
        state: E::State,
        before: &E::State,
        result: &Result<EngineTimings, EngineError>,
        clock: BatchClock,
    ) {
        let spec = &self.spec;
        let (k_model, a) = (spec.chunk, spec.action_dim);
        let (views, points, track_len) = (spec.views.len(), spec.points_per_view, spec.track_len);
        let qp_len = views * points * 2;
        let tracks_len = views * points * track_len * 2;
        let header = *p.request.user_header();
        let timings = match &result {
            Ok(t) => model_timings(&p, t, clock),
            Err(e) => return self.refuse_failed_step(p, before, e),
        };
        let session = match member_session(&mut self.sessions, &p) {
            Ok(s) => s,
            Err(refusal) => return self.reply_error(p.request, &header, refusal),
        };
        let ens_start = Instant::now();
        let params = *session.ensembler.params();
        let chunk = &self.out.chunks[b * k_model * a..b * k_model * a + params.chunk * a];
        let want_tracks = header.flags & FLAG_WANT_TRACKS != 0 && points > 0;
        let tv = if want_tracks { views } else { 0 };
        // The service checks its own output: a non-finite chunk (bad weights, an input the
        // network overflows on) is an error, never an Ok reply, and is not ensembled; the
        // session keeps its history from before this step.
        if !all_finite(chunk) {
            session.state = before.clone();
            session.unrecord(header.step_index);
            self.reply_error(
                p.request,
                &header,
                Refusal::Internal(
                    "non-finite action chunk from the model (weights or inputs out of range); step not recorded".into(),
                ),
            );
            return;
        }
        session.state = state;
        let pushed = session
            .ensembler
            .push(header.step_index, chunk)
            .and_then(|()| {
                session
                    .ensembler
                    .action(header.step_index, &mut self.action)
            });
        let layout = ResponseLayout::plan(a, params.chunk, tv, points, track_len);
        let (layout, ()) = match (layout, pushed) {
            (Ok(l), Ok(())) => (l, ()),
            (Err(e), _) => {
                self.reply_error(p.request, &header, Refusal::Internal(e.to_string()));
                return;
            }
            (_, Err(e)) => {
                self.reply_error(p.request, &header, Refusal::Internal(e.to_string()));
                return;
            }
        };
        write_f32s(&mut self.staging, layout.action_offset, &self.action);
        write_f32s(&mut self.staging, layout.chunk_offset, chunk);
        let mut resp = response_for(&header, Status::Ok);
        resp.flags = RESP_FLAG_MODEL_RAN;
        if want_tracks {
            write_f32s(
                &mut self.staging,
                layout.tracks_offset,
                &self.out.tracks[b * tracks_len..(b + 1) * tracks_len],
            );
            write_f32s(
                &mut self.staging,
                layout.query_points_offset,
                &self.query_points[b * qp_len..(b + 1) * qp_len],
            );
            resp.flags |= RESP_FLAG_HAS_TRACKS;
        }
        layout.fill_header(&mut resp);
        resp.period = params.period as u32;
        let mut timings = timings;
        timings[Stage::Ensemble as usize] = us(ens_start.elapsed());
        resp.timings_us = timings;
        self.send(p.request, &mut resp, layout.total_len, p.received);
    }

    fn reply_error(&mut self, request: Request, header: &RequestHeader, refusal: Refusal) {
        let status = refusal.status();
        debug!(?status, %refusal, session = header.session_id, "request refused");
        self.metrics.add(Metric::Errors, 1);
        let mut resp = response_for(header, status);
        resp.set_message(&refusal.to_string());
        self.send(request, &mut resp, 0, Instant::now());
    }

    fn send(&mut self, request: Request, resp: &mut ResponseHeader, len: usize, received: Instant) {
        let _span = trace_span!("send").entered();
        let body = &self.staging[..len.min(self.staging.len())];
        let flags = request.user_header().flags;
        let listener = request.user_header().listener_id_u128();
        resp.timings_us[Stage::Total as usize] = us(received.elapsed());
        let step = (resp.kind == RequestKind::Step as u32).then_some(resp.step_index);
        let mark = |m| timeline::mark_step(step, m);
        match request.loan_slice_uninit(body.len()) {
            Ok(mut loan) => {
                mark(Mark::ServiceLoaned);
                *loan.user_header_mut() = *resp;
                if let Err(e) = loan.write_from_slice(body).send() {
                    debug!(?e, "sending a response failed (client gone?)");
                }
                mark(Mark::ServiceSent);
            }
            Err(e) => warn!(?e, "loaning a response failed"),
        }
        if resp.kind == RequestKind::Step as u32 && resp.status == Status::Ok as u32 {
            self.metrics
                .record_latency(received.elapsed().as_nanos() as u64);
            if resp.flags & RESP_FLAG_REPLAYED == 0 {
                if let Some(session) = self.sessions.get_mut(resp.session_id) {
                    session.last_reply.store(resp, body);
                }
            }
        }
        drop(request);
        if flags & FLAG_NOTIFY != 0 {
            self.transport.notify(listener);
            mark(Mark::ServiceNotified);
        }
    }
}

/// A model step's per-stage timings: the request's own so far, then the batch's wait,
/// preprocessing (sampling included), planner and policy.
fn model_timings(p: &Pending, t: &EngineTimings, clock: BatchClock) -> [u32; NUM_STAGES] {
    let mut timings = p.timings;
    timings[Stage::BatchWait as usize] = us(clock.start - p.queued);
    timings[Stage::Preprocess as usize] = us(clock.sampled - clock.start) + t.preprocess_us;
    timings[Stage::Planner as usize] = t.planner_us;
    timings[Stage::Policy as usize] = t.policy_us;
    timings
}

/// The session of a queued or running step, unless it was released or restarted since (a
/// client that gave up on the step and started over owns another session now).
fn member_session<'a, S: Default>(
    sessions: &'a mut SessionTable<S>,
    p: &Pending,
) -> Result<&'a mut Session<S>, Refusal> {
    match sessions.get_mut(p.request.user_header().session_id) {
        Some(s) if s.generation == p.generation => Ok(s),
        Some(_) => Err(Refusal::UnknownSession(
            "the session was restarted while this step ran".into(),
        )),
        None => Err(Refusal::UnknownSession(
            "session released while queued".into(),
        )),
    }
}

fn response_for(header: &RequestHeader, status: Status) -> ResponseHeader {
    ResponseHeader {
        status: status as u32,
        kind: header.kind,
        session_id: header.session_id,
        episode_id: header.episode_id,
        step_index: header.step_index,
        ..ResponseHeader::default()
    }
}

/// Whether every value is finite (no NaN, no infinity).
fn all_finite(values: &[f32]) -> bool {
    values.iter().all(|v| v.is_finite())
}
