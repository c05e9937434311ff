//! # neuropilot
//!
//! Motion control and path planning with the integrated neural architecture of Szepesvári &
//! Lőrincz, "An Integrated Architecture for Motion-Control and Path-Planning" (J. Robotic Systems
//! 15(1), 1998).
//!
//! ## Layout
//!
//! The tree is the architecture; a module imports only modules above it in this list (checked
//! by `tests/architecture.rs`):
//!
//! 1. [`model`]: the numerics, the paper's layers each a unit (discretizing, interneuron,
//!    control), relaxation, learning, plants, the closed loop. No async runtime, RPC or shared
//!    memory.
//! 2. [`formats`]: map files, weights files, CSV tables. [`telemetry`]: spans, metrics, trace
//!    file, the dashboard (which reads the server through a narrow trait).
//! 3. [`layers`]: the layer actors of a session, one shape, each wrapping a numerics unit.
//! 4. [`service`]: sessions, the registry, the drive loop, learning jobs; no protocol.
//! 5. Adapters: [`grpc`] (the API, the one error → `Status` mapping) and [`shm`] (plant
//!    processes over iceoryx2 shared memory, a session attached to one).
//! 6. [`client`]: the Rust client of the API.
//! 7. [`apps`]: the experiments, scenarios, demos and benches the binary runs.

#![warn(missing_docs)]
// Numerical kernels index several arrays in lockstep; index loops say that more plainly.
#![allow(clippy::needless_range_loop)]

pub mod apps;
pub mod client;
pub mod formats;
pub mod grpc;
pub mod layers;
pub mod model;
pub mod service;
pub mod shm;
pub mod telemetry;
