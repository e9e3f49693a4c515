//! Typed errors of the client.

use std::time::Duration;

/// Why `Client::connect` failed.
#[derive(Debug, thiserror::Error)]
pub enum ConnectError {
    /// Bad domain name.
    #[error(transparent)]
    Domain(#[from] samtm_shm_schemas::domain::DomainError),
    /// iceoryx2 could not create the node or a port.
    #[error("iceoryx2: {0}")]
    Ipc(String),
    /// The services exist with other types or limits (another protocol version?).
    #[error(transparent)]
    Ports(#[from] samtm_shm_schemas::ports::PortsError),
    /// The service had no free slot for this client's ports within the connect timeout: as
    /// many clients as it takes are connected (or killed ones not yet cleaned up after).
    #[error(
        "samtm service {name:?} is full: no free {what} (at most {limit} clients) within {timeout:?}"
    )]
    Full {
        /// Instance name.
        name: String,
        /// The port that found no slot.
        what: &'static str,
        /// Most clients at once.
        limit: usize,
        /// Connect timeout.
        timeout: Duration,
    },
    /// No service answered within the connect timeout.
    #[error("no samtm service {name:?} appeared within {timeout:?}")]
    Timeout {
        /// Instance name.
        name: String,
        /// Timeout.
        timeout: Duration,
    },
    /// The service answered the health query with another protocol version.
    #[error("service speaks protocol version {service}, this client {client}")]
    VersionMismatch {
        /// Service's version.
        service: u32,
        /// Ours.
        client: u32,
    },
}

/// Why a step (or health query) failed.
#[derive(Debug, thiserror::Error)]
pub enum StepError {
    /// No response within the request timeout while the service is still registered. The
    /// step counter did not move: calling `step` again resends the same step, and the service
    /// answers it once (`StepResult::replayed` when it had answered it already).
    #[error("no response within {0:?}")]
    Timeout(Duration),
    /// The service is gone (crashed, stopped or restarted); call `Client::reconnect`.
    #[error("the samtm service is gone; reconnect")]
    ServiceGone,
    /// The service speaks another protocol version.
    #[error("service speaks protocol version {service}, this client {client}")]
    VersionMismatch {
        /// Service's version.
        service: u32,
        /// Ours.
        client: u32,
    },
    /// The observation is malformed (caught locally or by the service).
    #[error("invalid input: {0}")]
    InvalidInput(String),
    /// The checkpoint samples query points in masks and the observation had none.
    #[error("masks required: {0}")]
    MasksRequired(String),
    /// The service knows no such session (no episode start, or it was released).
    #[error("unknown session: {0}")]
    UnknownSession(String),
    /// The service refused (full, shutting down).
    #[error("rejected: {0}")]
    Rejected(String),
    /// The model failed on the service side. The session is kept and, when the message says
    /// so ("send it again"), the step was not recorded: `step` again resends it.
    #[error("service error: {0}")]
    Internal(String),
    /// The step index is not the one the service expects (the message names it), or a resent
    /// step's answer is gone: restart the episode (`Client::start_episode`).
    #[error("out of order: {0}")]
    OutOfOrder(String),
    /// A resent step (after `Timeout`) is still queued or running: send it again later (call
    /// `step` with the same observation) to get its answer.
    #[error("step still running: {0}")]
    StepRunning(String),
    /// The response did not match the protocol.
    #[error("malformed response: {0}")]
    Protocol(String),
    /// iceoryx2 failed locally (loan, send, wait).
    #[error("iceoryx2: {0}")]
    Ipc(String),
}
