//! The service's iceoryx2 side: node, step server, `request-ready` listener and `response-ready`
//! notifier, plus the listener-key cache that lets one notifier wake exactly one client.

use std::collections::HashMap;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

use iceoryx2::active_request::ActiveRequest;
use iceoryx2::config::Config;
use iceoryx2::identifiers::UniqueClientId;
use iceoryx2::node::{DeadNodeView, Node, NodeBuilder, NodeState, NodeView, NodeWaitFailure};
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::{ListenerKey, Notifier};
use iceoryx2::port::server::Server;
use iceoryx2::prelude::{ipc, AllocationStrategy, CallbackProgression, NodeName, PortFactory};
use samtm_shm_schemas::domain;
use samtm_shm_schemas::ports::{self, EventService, StepService};
use samtm_shm_schemas::{RequestHeader, ResponseHeader};

/// A received request.
pub type Request = ActiveRequest<ipc::Service, [u8], RequestHeader, [u8], ResponseHeader>;

/// Why the transport failed.
#[derive(Debug, thiserror::Error)]
pub enum TransportError {
    /// Bad domain.
    #[error(transparent)]
    Domain(#[from] domain::DomainError),
    /// The node could not be created.
    #[error("creating the iceoryx2 node: {0:?}")]
    Node(iceoryx2::node::NodeCreationFailure),
    /// A service could not be opened or created.
    #[error(transparent)]
    Ports(#[from] ports::PortsError),
    /// A port could not be created.
    #[error("creating the {0} port: {1}")]
    Port(&'static str, String),
    /// Receiving failed.
    #[error("receiving a request: {0:?}")]
    Receive(iceoryx2::port::ReceiveError),
    /// Waiting on the listener failed.
    #[error("waiting for requests: {0:?}")]
    Wait(iceoryx2::port::listener::ListenerWaitError),
}

/// Wakes the serving loop from another thread: a node and a `request-ready` notifier of its
/// own (iceoryx2 ports stay on the thread that made them), for the model thread to say that a
/// batch is done while the loop sleeps in `wait_for_requests`.
#[derive(Debug)]
pub struct Waker {
    _node: Node<ipc::Service>,
    _service: EventService,
    notifier: Notifier<ipc::Service>,
}

impl Waker {
    /// Opens the waker of instance `name` in `domain` (call on the thread that will use it).
    pub fn open(domain_name: &str, name: &str) -> Result<Self, TransportError> {
        let config = domain::config(domain_name)?;
        let node = NodeBuilder::new()
            .config(&config)
            .create::<ipc::Service>()
            .map_err(TransportError::Node)?;
        let service = ports::open_request_ready(&node, name)?;
        let notifier = service
            .notifier_builder()
            .default_event_id(ports::model_done_id())
            .create()
            .map_err(|e| TransportError::Port("model-thread notifier", format!("{e:?}")))?;
        Ok(Self {
            _node: node,
            _service: service,
            notifier,
        })
    }

    /// Wakes the loop (a lost wake-up only delays it to its next housekeeping tick).
    pub fn wake(&self) {
        if let Err(e) = self.notifier.notify() {
            tracing::debug!(?e, "waking the serving loop failed");
        }
    }
}

/// The dead-node watch thread (`Transport::watch_dead_nodes`); stopped and joined on drop.
#[derive(Debug)]
pub struct DeadNodeWatch {
    seen: Arc<AtomicBool>,
    stop: Arc<AtomicBool>,
    handle: Option<std::thread::JoinHandle<()>>,
}

impl DeadNodeWatch {
    /// Whether a dead node was seen since the last call (the flag is cleared).
    pub fn take_seen(&self) -> bool {
        self.seen.swap(false, Ordering::Relaxed)
    }
}

impl Drop for DeadNodeWatch {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(h) = self.handle.take() {
            let _ = h.join();
        }
    }
}

/// What the signal check found.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Signal {
    /// Keep serving.
    None,
    /// SIGTERM or SIGINT arrived.
    Stop,
}

/// The service's ports.
#[derive(Debug)]
pub struct Transport {
    config: Config,
    node: Node<ipc::Service>,
    step: StepService,
    server: Server<ipc::Service, [u8], RequestHeader, [u8], ResponseHeader>,
    _request_ready: EventService,
    _response_ready: EventService,
    listener: Listener<ipc::Service>,
    notifier: Notifier<ipc::Service>,
    listener_keys: HashMap<u128, ListenerKey>,
}

impl Transport {
    /// Creates the node and every port of instance `name` in `domain`.
    pub fn open(domain_name: &str, name: &str) -> Result<Self, TransportError> {
        let config = domain::config(domain_name)?;
        let node_name = NodeName::new(&samtm_shm_schemas::names::service_node(name))
            .map_err(|e| TransportError::Port("node name", format!("{e:?}")))?;
        let node = NodeBuilder::new()
            .config(&config)
            .name(&node_name)
            .create::<ipc::Service>()
            .map_err(TransportError::Node)?;
        // iceoryx2 installs its SIGTERM/SIGINT handler on the first wait; do it now, so a
        // service blocked in a listener still shuts down cleanly.
        let _ = node.wait(Duration::ZERO);
        // A previous service instance killed with -9 leaves stale ports: clean them first.
        node.try_cleanup_dead_nodes();
        let step = ports::open_step_service(&node, name)?;
        let server = step
            .server_builder()
            .initial_max_slice_len(16 * 1024)
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .create()
            .map_err(|e| TransportError::Port("server", format!("{e:?}")))?;
        let request_ready = ports::open_request_ready(&node, name)?;
        let response_ready = ports::open_response_ready(&node, name)?;
        let listener = request_ready
            .listener_builder()
            .create()
            .map_err(|e| TransportError::Port("request-ready listener", format!("{e:?}")))?;
        let notifier = response_ready
            .notifier_builder()
            .default_event_id(ports::response_ready_id())
            .create()
            .map_err(|e| TransportError::Port("response-ready notifier", format!("{e:?}")))?;
        Ok(Self {
            config,
            node,
            step,
            server,
            _request_ready: request_ready,
            _response_ready: response_ready,
            listener,
            notifier,
            listener_keys: HashMap::with_capacity(ports::MAX_CLIENTS),
        })
    }

    /// The next request, if any.
    pub fn receive(&self) -> Result<Option<Request>, TransportError> {
        self.server.receive().map_err(TransportError::Receive)
    }

    /// Sleeps until a client notifies `request-ready` or `timeout` passes.
    /// Sleeps until a notification or `timeout`; true when a client's notification (a
    /// request's or a pre-wake) woke it, not only the model thread's.
    pub fn wait_for_requests(&self, timeout: Duration) -> Result<bool, TransportError> {
        let mut by_client = false;
        self.listener
            .timed_wait(|e| by_client |= e.id != ports::model_done_id(), timeout)
            .map_err(TransportError::Wait)?;
        Ok(by_client)
    }

    /// Forgets pending `request-ready` notifications (poll mode ignores them; blocking mode
    /// before it sleeps, so that a request's own notification, taken by a spin, does not
    /// wake it again for nothing); true when there were any.
    pub fn drain_notifications(&self) -> bool {
        let mut any = false;
        let _ = self.listener.try_wait(|_| any = true);
        any
    }

    /// Whether SIGTERM or SIGINT arrived.
    pub fn check_signals(&self) -> Signal {
        match self.node.wait(Duration::ZERO) {
            Ok(()) => Signal::None,
            Err(NodeWaitFailure::Interrupt | NodeWaitFailure::TerminationRequest) => Signal::Stop,
        }
    }

    /// The nodes of processes in this domain that died without cleaning up (their resources
    /// are still there).
    pub fn dead_nodes(&self, out: &mut Vec<DeadNodeView<ipc::Service>>) {
        let listed = Node::<ipc::Service>::list(&self.config, |state| {
            if let NodeState::Dead(view) = state {
                out.push(view);
            }
            CallbackProgression::Continue
        });
        if let Err(e) = listed {
            tracing::debug!(?e, "listing nodes failed");
        }
    }

    /// Starts a thread that lists this domain's nodes every `interval` and raises a flag when
    /// one of them is dead. Listing reads a directory and a file per node (11 ms with 800
    /// stale nodes on this VM): on the loop it stalled every request in flight each time.
    pub fn watch_dead_nodes(&self, interval: Duration) -> std::io::Result<DeadNodeWatch> {
        let config = self.config.clone();
        let seen = Arc::new(AtomicBool::new(false));
        let stop = Arc::new(AtomicBool::new(false));
        let (flag, quit) = (seen.clone(), stop.clone());
        let handle = std::thread::Builder::new()
            .name("samtm-reaper".into())
            .spawn(move || {
                // Housekeeping: it must never delay the loop on a shared core (a listing of
                // thousands of stale node directories takes milliseconds).
                if let Err(e) = crate::priority::lower_this_thread(19) {
                    tracing::debug!(error = %e, "cannot lower the reaper's priority");
                }
                while !quit.load(Ordering::Relaxed) {
                    let mut dead = false;
                    let listed = Node::<ipc::Service>::list(&config, |state| {
                        if let NodeState::Dead(_) = state {
                            dead = true;
                            return CallbackProgression::Stop;
                        }
                        CallbackProgression::Continue
                    });
                    if dead || listed.is_err() {
                        flag.store(true, Ordering::Relaxed);
                    }
                    std::thread::sleep(interval);
                }
            })?;
        Ok(DeadNodeWatch {
            seen,
            stop,
            handle: Some(handle),
        })
    }

    /// The client ports, still registered with the step service, that belong to `nodes`.
    pub fn clients_of(&self, nodes: &[DeadNodeView<ipc::Service>], out: &mut Vec<UniqueClientId>) {
        self.step.dynamic_config().list_clients(|details| {
            if nodes.iter().any(|n| *n.id() == details.node_id) {
                out.push(details.client_id);
            }
            CallbackProgression::Continue
        });
    }

    /// Removes the resources (ports, connections, data segments) of these dead processes.
    pub fn remove_dead_nodes(&self, nodes: &mut Vec<DeadNodeView<ipc::Service>>) {
        for node in nodes.drain(..) {
            if let Err(e) = node.try_remove_stale_resources() {
                tracing::debug!(?e, "removing a dead process's resources failed");
            }
        }
    }

    /// The client ports still connected.
    pub fn alive_clients(&self, out: &mut Vec<u128>) {
        self.step.dynamic_config().list_clients(|details| {
            out.push(details.client_id.value());
            CallbackProgression::Continue
        });
    }

    /// Wakes the client whose `response-ready` listener has id `listener_id`.
    pub fn notify(&mut self, listener_id: u128) {
        if let Some(key) = self.listener_keys.get(&listener_id) {
            if self.notifier.notify_single_listener(key).is_ok() {
                return;
            }
        }
        // Unknown or stale key: refresh the cache from the connected listeners.
        let keys = &mut self.listener_keys;
        keys.clear();
        self.notifier.for_each_listener(|monofier, details| {
            keys.insert(details.listener_id.value(), monofier.listener_key());
            CallbackProgression::Continue
        });
        match self.listener_keys.get(&listener_id) {
            Some(key) => {
                if let Err(e) = self.notifier.notify_single_listener(key) {
                    tracing::debug!(?e, "notifying a client failed");
                }
            }
            None => tracing::debug!(listener_id, "no such response-ready listener"),
        }
    }
}
