//! The service's core: sessions of the paper's controller, each with its three layer actors
//! ([`crate::layers`]), behind no particular protocol. The gRPC adapter ([`crate::grpc`]) and the
//! shared-memory adapter ([`crate::shm`]) drive it.
//!
//! - [`plan`]: what a session is made of (lattice, plant, controller settings, obstacles);
//! - [`registry`]: the sessions of a server (a `DashMap`), limits, memory accounting, the layers
//!   runtime;
//! - [`session`]: one session, its world, and its tick;
//! - [`stream`]: the closed loop of one control stream (target, adaptation, `stalled`);
//! - [`drive`]: the server-side closed loop with the plant model (RK4);
//! - [`field`]: the equilibrium and planned speeds for a state (`GetField`);
//! - [`learning`]: the babbling job (`Learn`);
//! - [`worlds`]: worlds shared by the sessions whose built worlds are equal;
//! - [`fleets`]: sessions that see each other as moving obstacles;
//! - [`weights`]: learned weights for LEARNED sessions (a `--weights DIR` store);
//! - [`config`]: limits and defaults (TOML);
//! - [`error`]: everything a request can fail with.

pub mod config;
pub mod drive;
pub mod error;
pub mod field;
pub mod fleets;
pub mod learning;
pub mod plan;
pub mod registry;
pub mod session;
pub mod stream;
pub mod weights;
pub mod worlds;

pub use config::ServiceConfig;
pub use error::ServiceError;
pub use registry::Registry;
pub use weights::{MemoryWeights, NoWeights, SaveRules, WeightsStore};
