//! Why the service answers a request with an error status instead of an action: one typed
//! value per refusal, carrying its wire status and the message the client reads.

use samtm_shm_schemas::service_to_client::Status;
use samtm_shm_schemas::validate::ValidationError;

use crate::query_points::QueryPointError;
use crate::session::SessionError;

/// A refused request. The variant decides the wire status; the text is the reply's message.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum Refusal {
    /// The request's protocol version is not the service's.
    #[error("{0}")]
    VersionMismatch(String),
    /// Malformed, or does not fit the loaded model (views, proprio, task, overrides, order).
    #[error("{0}")]
    InvalidInput(String),
    /// The checkpoint samples query points in masks and a view carried none.
    #[error("{0}")]
    MasksRequired(String),
    /// No such session (never started, released, expired).
    #[error("{0}")]
    UnknownSession(String),
    /// Refused for capacity (the session table is full).
    #[error("{0}")]
    Rejected(String),
    /// The model or the service failed on this step; the session is kept.
    #[error("{0}")]
    Internal(String),
    /// The step index is not the session's next one.
    #[error("{0}")]
    OutOfOrder(String),
    /// A resend of a step that is still queued or running.
    #[error("{0}")]
    StepRunning(String),
}

impl Refusal {
    /// The wire status of this refusal.
    pub fn status(&self) -> Status {
        match self {
            Self::VersionMismatch(_) => Status::VersionMismatch,
            Self::InvalidInput(_) => Status::InvalidInput,
            Self::MasksRequired(_) => Status::MasksRequired,
            Self::UnknownSession(_) => Status::UnknownSession,
            Self::Rejected(_) => Status::Rejected,
            Self::Internal(_) => Status::Internal,
            Self::OutOfOrder(_) => Status::OutOfOrder,
            Self::StepRunning(_) => Status::StepRunning,
        }
    }
}

impl From<ValidationError> for Refusal {
    fn from(e: ValidationError) -> Self {
        match e.status() {
            Status::VersionMismatch => Self::VersionMismatch(e.to_string()),
            _ => Self::InvalidInput(e.to_string()),
        }
    }
}

impl From<SessionError> for Refusal {
    fn from(e: SessionError) -> Self {
        match e {
            SessionError::Unknown(_) => Self::UnknownSession(e.to_string()),
            SessionError::Full(_) => Self::Rejected(e.to_string()),
            SessionError::Params(_) => Self::InvalidInput(e.to_string()),
            SessionError::OutOfOrder { .. } | SessionError::Resent(_) => {
                Self::OutOfOrder(e.to_string())
            }
        }
    }
}

impl From<QueryPointError> for Refusal {
    fn from(e: QueryPointError) -> Self {
        match e {
            QueryPointError::MasksRequired(_) => Self::MasksRequired(e.to_string()),
            QueryPointError::Sample(..) => Self::InvalidInput(e.to_string()),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn each_source_error_maps_to_its_status() {
        assert_eq!(
            Refusal::from(SessionError::Unknown(3)).status(),
            Status::UnknownSession
        );
        assert_eq!(
            Refusal::from(SessionError::Full(2)).status(),
            Status::Rejected
        );
        assert_eq!(
            Refusal::from(SessionError::OutOfOrder {
                got: 5,
                expected: 4
            })
            .status(),
            Status::OutOfOrder
        );
        assert_eq!(
            Refusal::from(QueryPointError::MasksRequired(0)).status(),
            Status::MasksRequired
        );
        let r = Refusal::Internal("model failed".into());
        assert_eq!(
            (r.status(), r.to_string().as_str()),
            (Status::Internal, "model failed")
        );
    }
}
