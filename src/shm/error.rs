//! The shared-memory layer's error type.

use crate::model::ModelError;
use std::time::Duration;

/// What can go wrong between a controller and a shared-memory plant.
#[derive(Debug, Clone, thiserror::Error)]
pub enum ShmError {
    /// The plant name cannot be used to derive service names.
    #[error("invalid plant name {name:?}: {reason}")]
    InvalidName {
        /// The name given.
        name: String,
        /// Why it was refused.
        reason: String,
    },
    /// A malformed argument (command line or API).
    #[error("invalid {what}: {reason}")]
    Invalid {
        /// What was malformed.
        what: String,
        /// Why.
        reason: String,
    },
    /// A vector longer than the fixed-size payload allows, or of the wrong size for the plant.
    #[error("{what} has dimension {got}, the limit is {max}")]
    Dimension {
        /// Which vector.
        what: String,
        /// The limit (or the expected size).
        max: usize,
        /// What was given.
        got: usize,
    },
    /// An iceoryx2 call failed.
    #[error("iceoryx2: {what}: {detail}")]
    Ipc {
        /// What was being done.
        what: String,
        /// iceoryx2's error.
        detail: String,
    },
    /// No plant of that name published a state within the attach timeout.
    #[error("no plant named {name:?} published a state within {waited:?}")]
    PlantNotFound {
        /// The plant's name.
        name: String,
        /// How long the link waited.
        waited: Duration,
    },
    /// Another live plant process already uses the name.
    #[error("a plant named {name:?} is already running (pid {pid})")]
    PlantAlreadyRunning {
        /// The plant's name.
        name: String,
        /// The running process.
        pid: u32,
    },
    /// Another link already commands the plant.
    #[error("plant {name:?} is already commanded by another link")]
    PlantBusy {
        /// The plant's name.
        name: String,
    },
    /// The plant process died (iceoryx2 found its node dead or gone).
    #[error("plant {name:?} (pid {pid}) died; noticed {after:?} after its last state")]
    PlantDied {
        /// The plant's name.
        name: String,
        /// Its process id.
        pid: u32,
        /// Time from its last state to the detection.
        after: Duration,
    },
    /// The plant stopped publishing (no state, not even a heartbeat) for longer than the bound.
    #[error("plant {name:?} (pid {pid}) published nothing for {silent:?} (bound {bound:?})")]
    PlantSilent {
        /// The plant's name.
        name: String,
        /// Its process id.
        pid: u32,
        /// How long it has been silent.
        silent: Duration,
        /// The configured fault timeout.
        bound: Duration,
    },
    /// The plant announced that it is exiting.
    #[error("plant {name:?} (pid {pid}) stopped")]
    PlantStopped {
        /// The plant's name.
        name: String,
        /// Its process id.
        pid: u32,
    },
    /// A different plant process took over the name while the link was attached.
    #[error("plant {name:?} was restarted (pid {old_pid} → {new_pid}); attach again")]
    PlantReplaced {
        /// The plant's name.
        name: String,
        /// The process the link was attached to.
        old_pid: u32,
        /// The new one.
        new_pid: u32,
    },
    /// The link is closed (after a fault, a finish, or when its threads are gone).
    #[error("the link to plant {name:?} is closed")]
    LinkClosed {
        /// The plant's name.
        name: String,
    },
    /// The link's receiving thread made no progress for `waited` (stuck in a call): the drive
    /// ended without it.
    #[error("the link to plant {name:?} made no progress for {waited:?}")]
    LinkStuck {
        /// The plant's name.
        name: String,
        /// How long it was stuck when given up.
        waited: Duration,
    },
    /// The plant was sent a control for its latest state but published only heartbeats of
    /// that state for longer than the bound: it does not advance.
    #[error("plant {name:?} (pid {pid}) got the control for its state {seq} but published no new state for {waited:?} (bound {bound:?}), only heartbeats")]
    PlantStalled {
        /// The plant's name.
        name: String,
        /// Its process id.
        pid: u32,
        /// The state answered.
        seq: u64,
        /// How long since the control was sent.
        waited: Duration,
        /// The configured fault timeout.
        bound: Duration,
    },
    /// The controller failed on a state.
    #[error("controller: {0}")]
    Controller(String),
    /// A model error (building a controller or a plant).
    #[error(transparent)]
    Model(#[from] ModelError),
}

impl ShmError {
    /// True for faults of the plant or the link (the service maps these to gRPC UNAVAILABLE);
    /// false for malformed requests and controller errors.
    pub fn is_unavailable(&self) -> bool {
        matches!(
            self,
            ShmError::PlantNotFound { .. }
                | ShmError::PlantBusy { .. }
                | ShmError::PlantDied { .. }
                | ShmError::PlantSilent { .. }
                | ShmError::PlantStalled { .. }
                | ShmError::PlantStopped { .. }
                | ShmError::PlantReplaced { .. }
                | ShmError::LinkClosed { .. }
                | ShmError::LinkStuck { .. }
                | ShmError::Ipc { .. }
        )
    }
}

impl From<ShmError> for crate::service::ServiceError {
    fn from(e: ShmError) -> Self {
        use crate::service::ServiceError;
        use ShmError as E;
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
