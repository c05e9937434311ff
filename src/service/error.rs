//! Everything a request to the service can fail with. The gRPC adapter maps each variant to
//! its status code, in one place ([`crate::grpc::status`]).

use crate::layers::TickError;
use crate::model::ModelError;
use thiserror::Error;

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
    /// No live world has this id (`world_ref`: no session holds it any more).
    #[error("no live world {0:?} (world_ref names the world_id of a world some session holds)")]
    WorldNotFound(String),
    /// A fleet's members must share one world (CreateSession on another, UpdateWorld of one).
    #[error("fleet: {0}")]
    FleetWorld(String),
    /// A configured limit would be exceeded.
    #[error("resource exhausted: {0}")]
    Limit(String),
    /// What the request would create exists already (weights under a `save_as` name).
    #[error("already exists: {0}")]
    AlreadyExists(String),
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
    /// The caller stopped waiting (a cancelled request); nobody reads this but the logs.
    #[error("cancelled: {0}")]
    Cancelled(String),
    /// Something that should not happen (a layer actor went away).
    #[error("internal error: {0}")]
    Internal(String),
}

impl ServiceError {
    /// Shorthand for [`ServiceError::InvalidRequest`].
    pub fn invalid(why: impl Into<String>) -> Self {
        ServiceError::InvalidRequest(why.into())
    }
}

impl From<TickError> for ServiceError {
    fn from(e: TickError) -> Self {
        match e {
            TickError::Model(m) => ServiceError::Model(m),
            e @ TickError::Busy(_) => ServiceError::Limit(e.to_string()),
            e => ServiceError::Internal(e.to_string()),
        }
    }
}

/// Longest error message sent to a client, in bytes: a message that echoes a request (a whole
/// vector, a long name) would make a trailer that clients refuse.
pub const MAX_MESSAGE_BYTES: usize = 1000;

/// `msg` cut to [`MAX_MESSAGE_BYTES`] at a character boundary, marked with an ellipsis when cut.
pub fn short_message(msg: &str) -> String {
    if msg.len() <= MAX_MESSAGE_BYTES {
        return msg.to_string();
    }
    let mut end = MAX_MESSAGE_BYTES - '…'.len_utf8();
    while !msg.is_char_boundary(end) {
        end -= 1;
    }
    format!("{}…", &msg[..end])
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn long_messages_are_cut_at_a_character_boundary() {
        assert_eq!(short_message("short"), "short");
        let long = "é".repeat(2000);
        let cut = short_message(&long);
        assert!(cut.len() <= MAX_MESSAGE_BYTES, "{}", cut.len());
        assert!(cut.ends_with('…'));
        assert!(long.starts_with(cut.trim_end_matches('…')));
    }
}
