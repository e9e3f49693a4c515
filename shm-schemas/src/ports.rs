//! The three iceoryx2 services of a samtm instance, built by the same functions on both sides:
//! when a service is opened, the limits a port asks for are minimum requirements, so server and
//! clients must agree on them.

use iceoryx2::node::Node;
use iceoryx2::port::event_id::EventId;
use iceoryx2::prelude::ipc;
use iceoryx2::service::builder::event::EventOpenOrCreateError;
use iceoryx2::service::builder::request_response::RequestResponseOpenOrCreateError;
use iceoryx2::service::port_factory::{event, request_response};
use iceoryx2::service::service_name::ServiceName;

use crate::{names, RequestHeader, ResponseHeader};

/// Most clients connected at once (the issue asks for at least 8).
pub const MAX_CLIENTS: usize = 32;
/// Most nodes attached to one service (clients, the service, a restarted service).
pub const MAX_NODES: usize = 72;
/// Requests one client may have in flight.
pub const MAX_ACTIVE_REQUESTS_PER_CLIENT: usize = 2;
/// Event id a client sends on `request-ready`.
pub const REQUEST_READY_EVENT: usize = 1;
/// Event id the service sends on `response-ready`.
pub const RESPONSE_READY_EVENT: usize = 2;
/// Event id on `request-ready` of the service's own model thread saying a batch is done
/// (not a client's: the loop does not spin for a request after it).
pub const MODEL_DONE_EVENT: usize = 3;

/// The step request-response service type.
pub type StepService =
    request_response::PortFactory<ipc::Service, [u8], RequestHeader, [u8], ResponseHeader>;
/// An event service type.
pub type EventService = event::PortFactory<ipc::Service>;

/// Why a samtm service could not be opened or created.
#[derive(Debug, thiserror::Error)]
pub enum PortsError {
    /// The instance name does not form a valid iceoryx2 service name.
    #[error("invalid service name {0:?}")]
    InvalidName(String),
    /// The request-response service exists with other types or limits, or is corrupted.
    #[error("step service {name}: {source:?}")]
    Step {
        /// Service name.
        name: String,
        /// iceoryx2's reason.
        source: RequestResponseOpenOrCreateError,
    },
    /// An event service exists with other settings, or is corrupted.
    #[error("event service {name}: {source:?}")]
    Event {
        /// Service name.
        name: String,
        /// iceoryx2's reason.
        source: EventOpenOrCreateError,
    },
}

fn service_name(name: &str) -> Result<ServiceName, PortsError> {
    ServiceName::new(name).map_err(|_| PortsError::InvalidName(name.to_owned()))
}

/// Opens (or creates) the step service of instance `name`.
pub fn open_step_service(node: &Node<ipc::Service>, name: &str) -> Result<StepService, PortsError> {
    let full = names::step_service(name);
    node.service_builder(&service_name(&full)?)
        .request_response::<[u8], [u8]>()
        .request_user_header::<RequestHeader>()
        .response_user_header::<ResponseHeader>()
        .max_clients(MAX_CLIENTS)
        .max_servers(2)
        .max_nodes(MAX_NODES)
        .max_active_requests_per_client(MAX_ACTIVE_REQUESTS_PER_CLIENT)
        .max_loaned_requests(1)
        .max_response_buffer_size(2)
        .max_borrowed_responses_per_pending_response(1)
        .open_or_create()
        .map_err(|source| PortsError::Step { name: full, source })
}

fn open_event(node: &Node<ipc::Service>, full: String) -> Result<EventService, PortsError> {
    node.service_builder(&service_name(&full)?)
        .event()
        .max_nodes(MAX_NODES)
        .max_listeners(MAX_CLIENTS + 4)
        .max_notifiers(MAX_CLIENTS + 4)
        .event_id_max_value(8)
        .open_or_create()
        .map_err(|source| PortsError::Event { name: full, source })
}

/// Opens (or creates) the `request-ready` event service (clients notify, the service listens).
pub fn open_request_ready(
    node: &Node<ipc::Service>,
    name: &str,
) -> Result<EventService, PortsError> {
    open_event(node, names::request_ready_event(name))
}

/// Opens (or creates) the `response-ready` event service (the service notifies one client).
pub fn open_response_ready(
    node: &Node<ipc::Service>,
    name: &str,
) -> Result<EventService, PortsError> {
    open_event(node, names::response_ready_event(name))
}

/// The request-ready event id.
pub fn request_ready_id() -> EventId {
    EventId::new(REQUEST_READY_EVENT)
}

/// The model-done event id (the service's model thread to its loop).
pub fn model_done_id() -> EventId {
    EventId::new(MODEL_DONE_EVENT)
}

/// The response-ready event id.
pub fn response_ready_id() -> EventId {
    EventId::new(RESPONSE_READY_EVENT)
}
