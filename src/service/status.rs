//! The one place where errors become gRPC status codes.
//!
//! | error | code |
//! |---|---|
//! | malformed spec, wrong dimension, NaN/inf, outside the box, inside an obstacle, bad map | INVALID_ARGUMENT |
//! | unknown session | NOT_FOUND |
//! | no path between start and target; LEARNED without (loadable, fitting) weights | FAILED_PRECONDITION |
//! | limits: sessions, neurons per session, total memory, streams, samples, steps | RESOURCE_EXHAUSTED |
//! | a drive stalled or collided; the session closed while streaming | ABORTED |
//! | a drive ran out of steps | DEADLINE_EXCEEDED |
//! | the server is shutting down; a shared-memory plant died, went silent, stopped, is absent or busy | UNAVAILABLE |
//! | a relaxation that did not converge, I/O, a broken pipeline | INTERNAL |

use crate::model::ModelError;
use thiserror::Error;
use tonic::{Code, Status};

/// Everything a request can fail with.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum ServiceError {
    /// A model error (bad numbers, bad geometry, no path, ...).
    #[error(transparent)]
    Model(#[from] ModelError),
    /// A request field is missing or malformed at the protocol level.
    #[error("invalid request: {0}")]
    InvalidRequest(String),
    /// No session with this id.
    #[error("session {0:?} not found")]
    SessionNotFound(String),
    /// A configured limit would be exceeded.
    #[error("resource exhausted: {0}")]
    Limit(String),
    /// LEARNED commands without usable weights.
    #[error("learned weights unavailable: {0}")]
    NoWeights(String),
    /// The session was closed while the request ran.
    #[error("session {0:?} was closed")]
    SessionClosed(String),
    /// The server is shutting down.
    #[error("the server is shutting down")]
    ShuttingDown,
    /// A drive made no progress (stall, oscillation) or collided.
    #[error("drive aborted: {0}")]
    DriveAborted(String),
    /// A drive ran out of steps.
    #[error("drive ran out of steps: {0}")]
    OutOfSteps(String),
    /// A shared-memory plant cannot be driven (died, silent, stopped, not found, busy).
    #[error("plant unavailable: {0}")]
    PlantUnavailable(String),
    /// Something that should not happen (a layer actor went away).
    #[error("internal error: {0}")]
    Internal(String),
}

impl ServiceError {
    /// The gRPC code of this error.
    pub fn code(&self) -> Code {
        match self {
            ServiceError::Model(m) => match m {
                ModelError::Invalid { .. }
                | ModelError::Dimension { .. }
                | ModelError::NotFinite { .. }
                | ModelError::OutsideBox { .. }
                | ModelError::InObstacle { .. }
                | ModelError::Map { .. } => Code::InvalidArgument,
                ModelError::NoPath { .. } | ModelError::WeightsMismatch(_) => {
                    Code::FailedPrecondition
                }
                ModelError::NotConverged { .. } | ModelError::Io { .. } => Code::Internal,
            },
            ServiceError::InvalidRequest(_) => Code::InvalidArgument,
            ServiceError::SessionNotFound(_) => Code::NotFound,
            ServiceError::Limit(_) => Code::ResourceExhausted,
            ServiceError::NoWeights(_) => Code::FailedPrecondition,
            ServiceError::SessionClosed(_) | ServiceError::DriveAborted(_) => Code::Aborted,
            ServiceError::ShuttingDown | ServiceError::PlantUnavailable(_) => Code::Unavailable,
            ServiceError::OutOfSteps(_) => Code::DeadlineExceeded,
            ServiceError::Internal(_) => Code::Internal,
        }
    }

    /// Shorthand for [`ServiceError::InvalidRequest`].
    pub fn invalid(why: impl Into<String>) -> Self {
        ServiceError::InvalidRequest(why.into())
    }
}

impl From<crate::shm::ShmError> for ServiceError {
    fn from(e: crate::shm::ShmError) -> Self {
        use crate::shm::ShmError as E;
        match e {
            e if e.is_unavailable() => ServiceError::PlantUnavailable(e.to_string()),
            E::Model(m) => ServiceError::Model(m),
            E::Controller(c) => ServiceError::Internal(format!("controller on the bridge: {c}")),
            e @ (E::InvalidName { .. } | E::Invalid { .. } | E::Dimension { .. }) => {
                ServiceError::InvalidRequest(e.to_string())
            }
            e => ServiceError::PlantUnavailable(e.to_string()),
        }
    }
}

impl From<ServiceError> for Status {
    fn from(e: ServiceError) -> Status {
        crate::telemetry::metrics::record_error(e.code());
        Status::new(e.code(), e.to_string())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn codes() {
        let no_path = ModelError::NoPath {
            start_what: "state".into(),
            start_component: 0,
            target_component: 1,
        };
        assert_eq!(
            Status::from(ServiceError::from(no_path)).code(),
            Code::FailedPrecondition
        );
        let bad = ModelError::invalid("cells", "none");
        let s = Status::from(ServiceError::from(bad));
        assert_eq!(s.code(), Code::InvalidArgument);
        assert!(s.message().contains("cells"));
        assert_eq!(
            Status::from(ServiceError::SessionNotFound("x".into())).code(),
            Code::NotFound
        );
    }
}
