//! The one place where errors become gRPC status codes.
//!
//! | error | code |
//! |---|---|
//! | malformed spec, wrong dimension, NaN/inf, outside the box, inside an obstacle, bad map | INVALID_ARGUMENT |
//! | unknown session | NOT_FOUND |
//! | no path between start and target (or only through a passage the lattice does not keep); LEARNED without (loadable, fitting) weights; a fleet member on another world than its fleet's, or re-worlded | FAILED_PRECONDITION |
//! | limits: sessions, neurons per session, total memory, streams, samples, steps, weights names, a relaxation's work, the pools | RESOURCE_EXHAUSTED |
//! | `save_as` names existing weights and the request does not ask to overwrite them | ALREADY_EXISTS |
//! | a drive stalled or collided; the session closed while streaming | ABORTED |
//! | a drive ran out of steps | DEADLINE_EXCEEDED |
//! | the server is shutting down; a shared-memory plant died, went silent, stopped, is absent or busy | UNAVAILABLE |
//! | a relaxation that broke down numerically, I/O, a broken pipeline | INTERNAL |
//! | the client stopped waiting | CANCELLED |

use crate::model::ModelError;
use crate::service::ServiceError;
use tonic::{Code, Status};

/// The gRPC code of a service error.
pub fn code(e: &ServiceError) -> Code {
    match e {
        ServiceError::Model(m) => match m {
            ModelError::Invalid { .. }
            | ModelError::Dimension { .. }
            | ModelError::NotFinite { .. }
            | ModelError::OutsideBox { .. }
            | ModelError::InObstacle { .. }
            | ModelError::Map { .. } => Code::InvalidArgument,
            ModelError::NoPath { .. } | ModelError::Passage(_) | ModelError::WeightsMismatch(_) => {
                Code::FailedPrecondition
            }
            ModelError::RelaxWork { .. } | ModelError::SetupMemory { .. } => {
                Code::ResourceExhausted
            }
            ModelError::Cancelled(_) => Code::Cancelled,
            ModelError::NotConverged { .. } | ModelError::Io { .. } => Code::Internal,
        },
        ServiceError::InvalidRequest(_) => Code::InvalidArgument,
        ServiceError::SessionNotFound(_) | ServiceError::WorldNotFound(_) => Code::NotFound,
        ServiceError::Limit(_) => Code::ResourceExhausted,
        ServiceError::NoWeights(_) | ServiceError::FleetWorld(_) => Code::FailedPrecondition,
        ServiceError::AlreadyExists(_) => Code::AlreadyExists,
        ServiceError::SessionClosed(_) | ServiceError::DriveAborted(_) => Code::Aborted,
        ServiceError::ShuttingDown | ServiceError::PlantUnavailable(_) => Code::Unavailable,
        ServiceError::OutOfSteps(_) => Code::DeadlineExceeded,
        ServiceError::Internal(_) => Code::Internal,
        ServiceError::Cancelled(_) => Code::Cancelled,
    }
}

/// The status of a service error (counted in the metrics): its code and its message, cut to
/// [`crate::service::error::MAX_MESSAGE_BYTES`].
pub fn status(e: ServiceError) -> Status {
    crate::telemetry::metrics::record_error(code(&e));
    Status::new(
        code(&e),
        crate::service::error::short_message(&e.to_string()),
    )
}

impl From<ServiceError> for Status {
    fn from(e: ServiceError) -> Status {
        status(e)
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
