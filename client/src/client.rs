//! The blocking client: connect, write an observation straight into a loaned request, wait for
//! the response with a deadline (spinning or sleeping on the `response-ready` event).

use std::mem::MaybeUninit;
use std::time::{Duration, Instant};

use iceoryx2::config::Config as IpcConfig;
use iceoryx2::identifiers::{UniqueNodeId, UniqueServerId};
use iceoryx2::node::{Node, NodeBuilder, NodeState, NodeView};
use iceoryx2::pending_response::PendingResponse;
use iceoryx2::port::client::Client as IpcClient;
use iceoryx2::port::listener::{Listener, ListenerCreateError, ListenerWaitError};
use iceoryx2::port::notifier::{Notifier, NotifierCreateError};
use iceoryx2::prelude::SignalHandlingMode;
use iceoryx2::prelude::{ipc, AllocationStrategy, CallbackProgression, PortFactory};
use iceoryx2::request_mut::RequestMut;
use iceoryx2::request_mut_uninit::RequestMutUninit;
use iceoryx2::response::Response;
use iceoryx2::service::port_factory::client::ClientCreateError;
use samtm_shm_schemas::client_to_service::{
    FLAG_EPISODE_START, FLAG_NOTIFY, FLAG_OVERRIDE_DECAY, FLAG_WANT_TRACKS,
};
use samtm_shm_schemas::payload::{read_f32s, RequestLayout};
use samtm_shm_schemas::ports::{self, EventService, StepService};
use samtm_shm_schemas::service_to_client::{
    RESP_FLAG_HAS_TRACKS, RESP_FLAG_MODEL_RAN, RESP_FLAG_REPLAYED,
};
use samtm_shm_schemas::timeline::{self, Mark};
use samtm_shm_schemas::{
    domain, names, RequestHeader, RequestKind, ResponseHeader, Status, NUM_METRICS,
    PROTOCOL_VERSION,
};

use crate::anticipate::{ServiceTimes, WaitPlan};
use crate::error::{ConnectError, StepError};
use crate::in_place::{StepLoan, StepShape};
use crate::observation::{EpisodeOptions, Observation};
use crate::result::{Health, StepResult};

/// How the client waits for a response.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ClientWait {
    /// Spin on the response queue (lowest latency, burns the core while waiting).
    Poll,
    /// Sleep on the `response-ready` event until the service wakes this client.
    Blocking,
}

/// Client settings.
#[derive(Debug, Clone)]
pub struct ClientConfig {
    /// Instance name of the service.
    pub name: String,
    /// Domain (None = `SAMTM_DOMAIN` or the default).
    pub domain: Option<String>,
    /// How long `connect` waits for a service.
    pub connect_timeout: Duration,
    /// How long a step waits for its response.
    pub request_timeout: Duration,
    /// Wait mode.
    pub wait: ClientWait,
    /// Notify `request-ready` after each send (needed when the service runs in blocking mode;
    /// a polling service does not need it).
    pub notify_service: bool,
    /// Initial request slice size in bytes; grows (power of two) if an observation needs more.
    pub initial_request_bytes: usize,
    /// Blocking mode: spin this long for the response before sleeping. A response that comes
    /// that fast saves a wake-up (tens of microseconds on a VM); zero sleeps at once.
    pub spin_before_sleep: Duration,
    /// Blocking mode: sleep on a timer until just before the response is expected (from the
    /// service's recent times for this kind of step: model or stored chunk), then spin, so
    /// the client's wake-up happens while the service still works (`anticipate.rs`). The
    /// spinning costs up to about 3/64 of the expected time (plus `spin_before_sleep`) of one
    /// core per step.
    pub anticipate: bool,
    /// Let iceoryx2 catch SIGINT and SIGTERM (a wait then ends with an error). Off where the
    /// host process handles them itself (the Python extension: Ctrl+C raises
    /// `KeyboardInterrupt` there).
    pub handle_signals: bool,
}

impl Default for ClientConfig {
    fn default() -> Self {
        Self {
            name: names::DEFAULT_NAME.to_owned(),
            domain: None,
            connect_timeout: Duration::from_secs(5),
            request_timeout: Duration::from_secs(5),
            wait: ClientWait::Blocking,
            notify_service: true,
            initial_request_bytes: 2 * 128 * 128 * 4 + 1024,
            spin_before_sleep: Duration::from_micros(50),
            anticipate: true,
            handle_signals: true,
        }
    }
}

type Port = IpcClient<ipc::Service, [u8], RequestHeader, [u8], ResponseHeader>;
type Pending = PendingResponse<ipc::Service, [u8], RequestHeader, [u8], ResponseHeader>;
type Resp = Response<ipc::Service, [u8], ResponseHeader>;
type UninitRequest =
    RequestMutUninit<ipc::Service, [MaybeUninit<u8>], RequestHeader, [u8], ResponseHeader>;
/// A loaned, initialised step request.
pub(crate) type LoanedRequest = RequestMut<ipc::Service, [u8], RequestHeader, [u8], ResponseHeader>;

/// How often a waiting client checks whether the service still exists.
const LIVENESS_CHECK: Duration = Duration::from_millis(100);

/// Servers remembered per request; a name is served by one service, so a few are plenty.
const TRACKED_SERVERS: usize = 4;

/// The servers that were attached when a request went out (a fixed array: no allocation per
/// step). A restarted service is a different server, so a request lost with the killed one is
/// recognised at once instead of after the whole request timeout.
type ServerSet = [Option<UniqueServerId>; TRACKED_SERVERS];

/// A connected client with one session.
#[derive(Debug)]
pub struct Client {
    config: ClientConfig,
    ipc_config: IpcConfig,
    /// Owns the ports below (they live as long as their node).
    node: Node<ipc::Service>,
    step_service: StepService,
    port: Port,
    _request_ready: EventService,
    _response_ready: EventService,
    notifier: Notifier<ipc::Service>,
    listener: Listener<ipc::Service>,
    listener_id: u128,
    session_id: u64,
    episode: EpisodeOptions,
    start_pending: bool,
    next_step: u64,
    service_times: ServiceTimes,
}

fn ipc_err(what: &str, e: impl std::fmt::Debug) -> ConnectError {
    ConnectError::Ipc(format!("{what}: {e:?}"))
}

/// Creates the ports of a connecting client within its connect timeout.
struct PortSlots<'a> {
    name: &'a str,
    deadline: Instant,
    timeout: Duration,
}

impl PortSlots<'_> {
    /// Creates one port, trying again while the service has no free slot for it. A full
    /// service is often a passing state: a killed client's slots stay taken until the service
    /// cleans up after it (every 250 ms), and a client started right after a kill must not
    /// fail for that.
    fn create<T, E: std::fmt::Debug>(
        &self,
        what: &'static str,
        is_full: impl Fn(&E) -> bool,
        mut create: impl FnMut() -> Result<T, E>,
    ) -> Result<T, ConnectError> {
        loop {
            match create() {
                Ok(port) => return Ok(port),
                Err(e) if !is_full(&e) => return Err(ipc_err(what, e)),
                Err(_) if Instant::now() >= self.deadline => {
                    return Err(ConnectError::Full {
                        name: self.name.to_owned(),
                        what,
                        limit: ports::MAX_CLIENTS,
                        timeout: self.timeout,
                    })
                }
                Err(_) => std::thread::sleep(Duration::from_millis(5)),
            }
        }
    }
}

fn fresh_session_id() -> u64 {
    use std::hash::{BuildHasher, Hasher};
    let mut h = std::collections::hash_map::RandomState::new().build_hasher();
    h.write_u32(std::process::id());
    h.write_u128(
        std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.as_nanos()),
    );
    h.finish() | 1
}

impl Drop for Client {
    /// Writes the timeline's marks (only with the `timeline` feature and `$SAMTM_TIMELINE`).
    fn drop(&mut self) {
        if let Err(e) = timeline::dump() {
            tracing::warn!(error = %e, "writing the timeline failed");
        }
    }
}

impl Client {
    /// Connects to the service, waiting up to `config.connect_timeout` for it to appear, and
    /// checks its protocol version with a health query.
    pub fn connect(config: ClientConfig) -> Result<Self, ConnectError> {
        let domain_name = domain::resolve(config.domain.as_deref());
        let ipc_config = domain::client_config(&domain_name)?;
        let signals = if config.handle_signals {
            SignalHandlingMode::HandleTerminationRequests
        } else {
            SignalHandlingMode::Disabled
        };
        let node = NodeBuilder::new()
            .config(&ipc_config)
            .signal_handling_mode(signals)
            .create::<ipc::Service>()
            .map_err(|e| ipc_err("node", e))?;
        let step_service = ports::open_step_service(&node, &config.name)?;
        let request_ready = ports::open_request_ready(&node, &config.name)?;
        let response_ready = ports::open_response_ready(&node, &config.name)?;
        let slots = PortSlots {
            name: &config.name,
            deadline: Instant::now() + config.connect_timeout,
            timeout: config.connect_timeout,
        };
        let port = slots.create(
            "client port",
            |e| *e == ClientCreateError::ExceedsMaxSupportedClients,
            || {
                step_service
                    .client_builder()
                    .initial_max_slice_len(config.initial_request_bytes.max(1))
                    .allocation_strategy(AllocationStrategy::PowerOfTwo)
                    .create()
            },
        )?;
        let notifier = slots.create(
            "request-ready notifier",
            |e| *e == NotifierCreateError::ExceedsMaxSupportedNotifiers,
            || {
                request_ready
                    .notifier_builder()
                    .default_event_id(ports::request_ready_id())
                    .create()
            },
        )?;
        let listener = slots.create(
            "response-ready listener",
            |e| *e == ListenerCreateError::ExceedsMaxSupportedListeners,
            || response_ready.listener_builder().create(),
        )?;
        let connect_left = slots.deadline.saturating_duration_since(Instant::now());
        let listener_id = listener.id().value();
        let mut client = Self {
            config,
            ipc_config,
            node,
            step_service,
            port,
            _request_ready: request_ready,
            _response_ready: response_ready,
            notifier,
            listener,
            listener_id,
            session_id: fresh_session_id(),
            episode: EpisodeOptions::default(),
            start_pending: true,
            next_step: 0,
            service_times: ServiceTimes::default(),
        };
        client.wait_for_service(connect_left)?;
        Ok(client)
    }

    fn wait_for_service(&mut self, timeout: Duration) -> Result<(), ConnectError> {
        let deadline = Instant::now() + timeout;
        let name = self.config.name.clone();
        let timed_out = || ConnectError::Timeout {
            name: name.clone(),
            timeout,
        };
        loop {
            if self.service_present() {
                match self.health() {
                    Ok(_) => return Ok(()),
                    Err(StepError::VersionMismatch { service, client }) => {
                        return Err(ConnectError::VersionMismatch { service, client })
                    }
                    Err(_) if Instant::now() < deadline => {}
                    Err(_) => return Err(timed_out()),
                }
            }
            if Instant::now() >= deadline {
                return Err(timed_out());
            }
            std::thread::sleep(Duration::from_millis(2));
        }
    }

    /// Whether a server of a live process is attached to the step service.
    fn service_present(&self) -> bool {
        self.live_servers().iter().any(Option::is_some)
    }

    /// The servers attached to the step service whose processes are alive. A killed service's
    /// server stays registered until the restarted service removes it: this client never
    /// cleans up dead processes itself (`domain::client_config`, D3 in docs/reliability.md).
    fn live_servers(&self) -> ServerSet {
        let mut servers = self.attached_servers();
        let mut live: ServerSet = [None; TRACKED_SERVERS];
        if servers[0].is_none() {
            return live;
        }
        // When the nodes cannot be listed, the registered servers count as alive (the request
        // timeout still applies).
        let _ = Node::<ipc::Service>::list(&self.ipc_config, |state| {
            if let NodeState::Dead(view) = state {
                for slot in servers.iter_mut() {
                    if slot.is_some_and(|(_, node)| node == *view.id()) {
                        *slot = None;
                    }
                }
            }
            CallbackProgression::Continue
        });
        for (out, server) in live.iter_mut().zip(servers.iter().flatten()) {
            *out = Some(server.0);
        }
        live
    }

    /// The servers registered with the step service and their nodes, alive or not (cheap: a
    /// read of the service's dynamic config, no file system access).
    fn attached_servers(&self) -> [Option<(UniqueServerId, UniqueNodeId)>; TRACKED_SERVERS] {
        let mut servers = [None; TRACKED_SERVERS];
        let mut slots = servers.iter_mut();
        self.step_service
            .dynamic_config()
            .list_servers(|details| match slots.next() {
                Some(slot) => {
                    *slot = Some((details.server_id, details.node_id));
                    CallbackProgression::Continue
                }
                None => CallbackProgression::Stop,
            });
        servers
    }

    /// Whether one of the servers that received a request is still alive. False when the
    /// service died, even if a restarted one is already attached.
    fn any_server_alive(&self, received: &ServerSet) -> bool {
        let now = self.live_servers();
        received
            .iter()
            .flatten()
            .any(|id| now.iter().flatten().any(|n| n == id))
    }

    /// After `StepError::ServiceGone`: waits up to `timeout` for a (restarted) service. The
    /// next step starts a fresh episode (the old service's session is gone) at step 0.
    pub fn reconnect(&mut self, timeout: Duration) -> Result<(), ConnectError> {
        self.start_pending = true;
        self.next_step = 0;
        self.service_times.episode_start();
        self.session_id = fresh_session_id();
        self.wait_for_service(timeout)
    }

    /// This client's session id.
    pub fn session_id(&self) -> u64 {
        self.session_id
    }

    /// Changes how long a step waits for its response from now on (a resend after a
    /// `Timeout` may want longer).
    pub fn set_request_timeout(&mut self, timeout: Duration) {
        self.config.request_timeout = timeout;
    }

    /// The next step index.
    pub fn next_step(&self) -> u64 {
        self.next_step
    }

    /// Starts a new episode: the next step resets the session's history and ensembler and
    /// applies `options`.
    pub fn start_episode(&mut self, options: EpisodeOptions) {
        self.episode = options;
        self.start_pending = true;
        self.service_times.episode_start();
        self.next_step = 0;
    }

    /// Sends one observation and waits for the served action.
    pub fn step(&mut self, obs: &Observation<'_>) -> Result<StepResult, StepError> {
        let mut result = StepResult::default();
        self.step_into(obs, &mut result)?;
        Ok(result)
    }

    /// Like `step`, reusing `out`'s buffers (no allocation once warm).
    pub fn step_into(
        &mut self,
        obs: &Observation<'_>,
        out: &mut StepResult,
    ) -> Result<(), StepError> {
        let started = Instant::now();
        let mut specs = [samtm_shm_schemas::payload::ViewSpec {
            role: samtm_shm_schemas::ViewRole::External,
            width: 1,
            height: 1,
            has_segmentation: false,
        }; samtm_shm_schemas::MAX_VIEWS];
        if obs.views.is_empty() || obs.views.len() > specs.len() {
            return Err(StepError::InvalidInput(format!(
                "{} views; 1 to 4 are allowed",
                obs.views.len()
            )));
        }
        for (i, (view, spec)) in obs.views.iter().zip(specs.iter_mut()).enumerate() {
            let pixels = view.width as usize * view.height as usize;
            if view.rgb.len() != pixels * 3 {
                return Err(StepError::InvalidInput(format!(
                    "view {i}: {} RGB bytes for {}x{}",
                    view.rgb.len(),
                    view.width,
                    view.height
                )));
            }
            if view.segmentation.is_some_and(|s| s.len() != pixels) {
                return Err(StepError::InvalidInput(format!(
                    "view {i}: segmentation size differs from the image"
                )));
            }
            *spec = view.spec();
        }
        // The copy path is the in-place path with the caller's buffers as the frame source:
        // one writer of the request layout.
        let mut loan = self.loan_step(&StepShape {
            views: &specs[..obs.views.len()],
            proprio_len: obs.proprio.len(),
            task: obs.task.spec(),
            want_tracks: obs.want_tracks,
        })?;
        loan.started = started;
        for (i, view) in obs.views.iter().enumerate() {
            loan.rgb_mut(i)?.copy_from_slice(view.rgb);
            if let (Some(seg), Some(dst)) = (view.segmentation, loan.segmentation_mut(i)?) {
                dst.copy_from_slice(seg);
            }
        }
        loan.set_proprio(obs.proprio)?;
        loan.set_task(obs.task)?;
        loan.send(out)
    }

    /// Loans a step request shaped like `shape` in shared memory, for the caller to write the
    /// views into in place (a renderer or camera driver writing its frame there): no copy of
    /// the images at all. See [`StepLoan`].
    pub fn loan_step(&mut self, shape: &StepShape<'_>) -> Result<StepLoan<'_>, StepError> {
        let layout = RequestLayout::plan(shape.views, shape.proprio_len, shape.task)
            .map_err(|e| StepError::InvalidInput(e.to_string()))?;
        let header = self.step_header(&layout, shape.want_tracks);
        let mut request = self.loan(header, layout.total_len)?;
        crate::in_place::zero_outside_views(request.payload_mut(), &layout);
        // SAFETY: the bytes outside the views were just zeroed; the view regions lie in the
        // request's shared-memory data segment, which iceoryx2 zeroes when it creates it
        // (`zero_memory`, on by default; new shm pages are zero-filled by the kernel anyway)
        // and which afterwards only ever holds bytes this client wrote into earlier requests:
        // every byte is an initialised u8 (possibly a stale frame, which the caller overwrites).
        #[allow(unsafe_code)]
        let request = unsafe { request.assume_init() };
        Ok(StepLoan::new(self, request, layout))
    }

    /// Sends a filled loan and waits for the served action.
    pub(crate) fn send_loan(
        &mut self,
        request: LoanedRequest,
        out: &mut StepResult,
        started: Instant,
    ) -> Result<(), StepError> {
        let pending = self.send_initialised(request, Some(self.next_step))?;
        self.finish_step(&pending, out, started)
    }

    /// The header of this session's next step.
    fn step_header(&self, layout: &RequestLayout, want_tracks: bool) -> RequestHeader {
        let mut header = RequestHeader {
            kind: RequestKind::Step as u32,
            session_id: self.session_id,
            episode_id: self.episode.episode_id,
            step_index: self.next_step,
            ..RequestHeader::default()
        };
        layout.fill_header(&mut header);
        if want_tracks {
            header.flags |= FLAG_WANT_TRACKS;
        }
        if self.start_pending {
            header.flags |= FLAG_EPISODE_START;
            header.seed = self.episode.seed;
            header.override_chunk = self.episode.chunk.unwrap_or(0);
            header.override_period = self.episode.period.unwrap_or(0);
            if let Some(m) = self.episode.decay {
                header.flags |= FLAG_OVERRIDE_DECAY;
                header.override_decay = m;
            }
            if let Some(model) = self.episode.model {
                header.model = model.bytes();
            }
        }
        header
    }

    /// Waits for a step's response, decodes it into `out` and advances the step counter.
    fn finish_step(
        &mut self,
        pending: &Pending,
        out: &mut StepResult,
        started: Instant,
    ) -> Result<(), StepError> {
        let expected = match self.config.anticipate {
            true => self.service_times.expected(self.next_step),
            false => None,
        };
        let plan = ServiceTimes::plan(expected, self.config.spin_before_sleep);
        let step = self.next_step;
        let response = self.wait(pending, plan, Some(step))?;
        let result = decode_step(&response, out);
        drop(response);
        timeline::mark(Mark::ClientDone, step);
        result?;
        if !out.replayed {
            let service = out.timings_us[samtm_shm_schemas::Stage::Total as usize];
            self.service_times.record(
                out.step_index,
                out.model_ran,
                out.period as u64,
                Duration::from_micros(u64::from(service)),
            );
        }
        self.start_pending = false;
        self.next_step += 1;
        out.round_trip = started.elapsed();
        Ok(())
    }

    /// Tells a sleeping service that a request follows soon (call it when the next
    /// observation starts to be prepared, e.g. as the simulator step returns): it wakes and
    /// spins for the request (`wake_spin_us`, 2 ms by default), so its wake-up, about 0.1 ms
    /// on a VM, overlaps the preparation instead of following the send. A notification
    /// syscall; nothing when the service polls or `notify_service` is off.
    pub fn prewake(&self) {
        if self.config.notify_service {
            let _ = self.notifier.notify();
        }
    }

    /// Asks the service for its health and metrics.
    pub fn health(&mut self) -> Result<Health, StepError> {
        let header = RequestHeader {
            kind: RequestKind::Health as u32,
            ..RequestHeader::default()
        };
        let pending = self.send_header_only(header)?;
        let response = self.wait(&pending, self.short_wait(), None)?;
        check_status(response.user_header())?;
        let mut health = Health::default();
        let bytes = response.payload();
        if bytes.len() < NUM_METRICS * 8 {
            return Err(StepError::Protocol(format!(
                "health response has {} bytes",
                bytes.len()
            )));
        }
        for (v, c) in health.metrics.iter_mut().zip(bytes.chunks_exact(8)) {
            *v = u64::from_le_bytes([c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]]);
        }
        Ok(health)
    }

    /// Ends the session on the service side now (it is also released when this process exits).
    pub fn end_session(&mut self) -> Result<(), StepError> {
        let header = RequestHeader {
            kind: RequestKind::EndSession as u32,
            session_id: self.session_id,
            ..RequestHeader::default()
        };
        let pending = self.send_header_only(header)?;
        let response = self.wait(&pending, self.short_wait(), None)?;
        check_status(response.user_header())?;
        self.start_pending = true;
        self.next_step = 0;
        Ok(())
    }

    /// Sends a request that is all header (health, end session).
    fn send_header_only(&mut self, header: RequestHeader) -> Result<Pending, StepError> {
        let request = self.loan(header, 0)?;
        // SAFETY: the payload slice is empty, so there is no byte to initialise.
        #[allow(unsafe_code)]
        let request = unsafe { request.assume_init() };
        self.send_initialised(request, None)
    }

    /// Loans a request of `len` bytes carrying `header` (with this client's wake-up flags).
    fn loan(&mut self, mut header: RequestHeader, len: usize) -> Result<UninitRequest, StepError> {
        if self.step_service.dynamic_config().number_of_servers() == 0 {
            return Err(StepError::ServiceGone);
        }
        if self.config.wait == ClientWait::Blocking {
            header.flags |= FLAG_NOTIFY;
            header.set_listener_id(self.listener_id);
        }
        let mut request = self
            .port
            .loan_slice_uninit(len)
            .map_err(|e| StepError::Ipc(format!("loan of {len} bytes: {e:?}")))?;
        *request.user_header_mut() = header;
        Ok(request)
    }

    /// Sends a written request and notifies the service (`step`: the step's index for the
    /// timeline; None for health and end-session).
    fn send_initialised(
        &mut self,
        request: LoanedRequest,
        step: Option<u64>,
    ) -> Result<Pending, StepError> {
        let mark = |m| timeline::mark_step(step, m);
        // Forget wake-ups of earlier responses before waiting for this one (a syscall: only
        // blocking clients are woken, so only they drain).
        if self.config.wait == ClientWait::Blocking {
            let _ = self.listener.try_wait(|_| {});
        }
        mark(Mark::ClientSend);
        let pending = request
            .send()
            .map_err(|e| StepError::Ipc(format!("send: {e:?}")))?;
        mark(Mark::ClientSent);
        if self.config.notify_service {
            let _ = self.notifier.notify();
        }
        mark(Mark::ClientNotified);
        Ok(pending)
    }

    /// The wait of a request the service answers at once (health, end session).
    fn short_wait(&self) -> WaitPlan {
        ServiceTimes::plan(None, self.config.spin_before_sleep)
    }

    /// Waits for the response to `pending` as `plan` says (`step`: a step's, for the timeline).
    fn wait(
        &self,
        pending: &Pending,
        plan: WaitPlan,
        step: Option<u64>,
    ) -> Result<Resp, StepError> {
        let mark = |m| timeline::mark_step(step, m);
        let sent = Instant::now();
        let sleep_until = sent + plan.sleep;
        let spin_until = sent + plan.spin_until;
        let deadline = sent + self.config.request_timeout;
        let mut next_check = Instant::now() + LIVENESS_CHECK;
        // Per request only the cheap registry read: the node states (a directory scan) are
        // looked at in the liveness checks, after `LIVENESS_CHECK` without an answer.
        let attached = self.attached_servers();
        let mut received: ServerSet = [None; TRACKED_SERVERS];
        for (out, server) in received.iter_mut().zip(attached.iter().flatten()) {
            *out = Some(server.0);
        }
        loop {
            match pending.receive() {
                Ok(Some(response)) => {
                    mark(Mark::ClientReceived);
                    return Ok(response);
                }
                Ok(None) => {}
                Err(e) => return Err(StepError::Ipc(format!("receive: {e:?}"))),
            }
            let now = Instant::now();
            if now >= next_check {
                next_check = now + LIVENESS_CHECK;
                if !pending.is_connected() || !self.any_server_alive(&received) {
                    // The server may have answered and released the request since the
                    // receive above: a last look before calling it gone.
                    if let Ok(Some(response)) = pending.receive() {
                        return Ok(response);
                    }
                    return Err(StepError::ServiceGone);
                }
            }
            if now >= deadline {
                return Err(StepError::Timeout(self.config.request_timeout));
            }
            match self.config.wait {
                ClientWait::Poll => std::hint::spin_loop(),
                ClientWait::Blocking if now >= sleep_until && now < spin_until => {
                    std::hint::spin_loop()
                }
                ClientWait::Blocking => {
                    // Before `sleep_until` the wait ends there at the latest (the service's
                    // notification still wakes it sooner), after `spin_until` at the checks.
                    let mut until = next_check.min(deadline);
                    if now < sleep_until {
                        until = until.min(sleep_until);
                    }
                    let timeout = until.saturating_duration_since(now);
                    let woken = self.listener.timed_wait(|_| {}, timeout);
                    mark(Mark::ClientWoken);
                    match woken {
                        Ok(_) => {}
                        // EINTR. SIGINT / SIGTERM (iceoryx2's handler notes them) end the step
                        // as before; anything else, e.g. this process stopped and continued
                        // (SIGSTOP / SIGCONT), is looked past: the deadline still holds.
                        Err(ListenerWaitError::InterruptSignal) => {
                            if self.node.wait(Duration::ZERO).is_err() {
                                return Err(StepError::Ipc(
                                    "wait interrupted by SIGINT or SIGTERM".into(),
                                ));
                            }
                        }
                        Err(e) => return Err(StepError::Ipc(format!("wait: {e:?}"))),
                    }
                }
            }
        }
    }
}

fn check_status(h: &ResponseHeader) -> Result<(), StepError> {
    if h.protocol_version != PROTOCOL_VERSION {
        return Err(StepError::VersionMismatch {
            service: h.protocol_version,
            client: PROTOCOL_VERSION,
        });
    }
    match Status::from_u32(h.status) {
        Some(Status::Ok) => Ok(()),
        Some(Status::VersionMismatch) => Err(StepError::VersionMismatch {
            service: h.protocol_version,
            client: PROTOCOL_VERSION,
        }),
        Some(Status::InvalidInput) => Err(StepError::InvalidInput(h.message())),
        Some(Status::UnknownSession) => Err(StepError::UnknownSession(h.message())),
        Some(Status::MasksRequired) => Err(StepError::MasksRequired(h.message())),
        Some(Status::Rejected) => Err(StepError::Rejected(h.message())),
        Some(Status::Internal) => Err(StepError::Internal(h.message())),
        Some(Status::OutOfOrder) => Err(StepError::OutOfOrder(h.message())),
        Some(Status::StepRunning) => Err(StepError::StepRunning(h.message())),
        None => Err(StepError::Protocol(format!("unknown status {}", h.status))),
    }
}

fn decode_step(response: &Resp, out: &mut StepResult) -> Result<(), StepError> {
    let h = response.user_header();
    check_status(h)?;
    let bytes = response.payload();
    let bad = |what: &str| StepError::Protocol(format!("{what} outside the response slice"));
    let (a, k) = (h.action_dim as usize, h.chunk_len as usize);
    read_f32s(bytes, h.action_offset as usize, a, &mut out.action).ok_or_else(|| bad("action"))?;
    read_f32s(bytes, h.chunk_offset as usize, k * a, &mut out.chunk).ok_or_else(|| bad("chunk"))?;
    out.step_index = h.step_index;
    out.chunk_len = k;
    out.chunk_row = h.chunk_row as usize;
    out.period = h.period as usize;
    out.model_ran = h.flags & RESP_FLAG_MODEL_RAN != 0;
    out.replayed = h.flags & RESP_FLAG_REPLAYED != 0;
    out.timings_us = h.timings_us;
    out.tracks = if h.flags & RESP_FLAG_HAS_TRACKS != 0 {
        let (v, p, t) = (
            h.track_views as usize,
            h.track_points as usize,
            h.track_len as usize,
        );
        let mut tracks = out.tracks.take().unwrap_or_default();
        read_f32s(
            bytes,
            h.tracks_offset as usize,
            v * p * t * 2,
            &mut tracks.tracks,
        )
        .ok_or_else(|| bad("tracks"))?;
        read_f32s(
            bytes,
            h.query_points_offset as usize,
            v * p * 2,
            &mut tracks.query_points,
        )
        .ok_or_else(|| bad("query points"))?;
        tracks.views = v;
        tracks.points = p;
        tracks.len = t;
        Some(tracks)
    } else {
        None
    };
    Ok(())
}
