//! Plant in the loop over shared memory (iceoryx2): a plant simulator process and the bridge
//! that connects it to a controller.
//!
//! - [`wire`]: the fixed-size `#[repr(C)]` payloads ([`wire::PlantState`], [`wire::ControlMsg`],
//!   up to [`wire::MAX_DIM`] states and [`wire::MAX_CONTROLS`] controls), the service names
//!   derived from a plant's name (`neuropilot/<name>/state`, `…/control`, and the event services
//!   `…/to_plant`, `…/from_plant` that wake either side), and how both sides open them.
//! - [`plant_process`]: `neuropilot plant`, the simulator process (lock-step or real time,
//!   heartbeats, holding still when the controller goes silent, stale-resource cleanup).
//! - [`bridge`]: [`bridge::PlantLink`], the controller side: threads that own the iceoryx2
//!   ports and talk to async code through bounded channels, fault detection, and a mode where a
//!   handler answers each state on the bridge's thread (no async hop in the loop).
//! - [`bench`](mod@bench): `neuropilot bench shm`.
//!
//! Nothing here is imported by [`crate::model`]: the numerics stay free of shared memory.

pub mod bench;
pub mod bridge;
pub mod error;
pub mod plant_process;
pub mod stats;
pub mod wire;

pub use bridge::{BridgeConfig, ControlHandler, ControllerHandler, LinkEvent, PlantLink, Reply};
pub use error::ShmError;
pub use plant_process::{run_plant, PlantConfig, PlantModel};
