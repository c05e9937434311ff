//! Plant in the loop over shared memory (iceoryx2): a plant simulator process and the bridge
//! that connects it to a controller.
//!
//! - [`wire`]: the fixed-size `#[repr(C)]` payloads ([`wire::PlantState`], [`wire::ControlMsg`],
//!   up to [`wire::MAX_DIM`] states and [`wire::MAX_CONTROLS`] controls), the service names
//!   derived from a plant's name (`neuropilot/<name>/state`, `…/control`, and the event services
//!   `…/to_plant`, `…/from_plant` that wake either side), and how both sides open them.
//! - [`plant`]: `neuropilot plant`, the simulator process (lock-step or real time,
//!   heartbeats, holding still when the controller goes silent, stale-resource cleanup).
//! - [`link`]: [`link::PlantLink`], the controller side: threads that own the iceoryx2 ports and
//!   talk to async code through bounded channels, fault detection, and a mode where a handler
//!   answers each state on the link's thread (no async hop in the loop).
//! - [`attach`]: a session attached to a plant process (`Drive` with `shm_plant`), and babbling
//!   against one (`Learn` with `shm_plant`).
//!
//! Nothing here is imported by [`crate::model`] or [`crate::service`]: both stay free of shared
//! memory.

pub mod attach;
pub mod error;
pub mod link;
pub mod plant;
pub mod stats;
pub mod wire;

pub use error::ShmError;
pub use link::{
    BridgeConfig, ControlHandler, ControllerHandler, HandlerError, LinkEvent, PlantLink, Reply,
};
pub use plant::{run_plant, PlantConfig, PlantModel};
