//! The benches behind `neuropilot bench …`, each printing JSON:
//!
//! - [`solve`]: the relaxation solvers, tick after tick (`bench solve`), and the export of the
//!   free-space system (`export laplacian`);
//! - [`grpc`]: the closed loop over gRPC against direct library calls (`bench grpc`);
//! - [`tracing`](mod@tracing): what telemetry costs in that loop (`bench tracing`);
//! - [`shm`]: plant in the loop over shared memory (`bench shm`);
//! - [`maps`]: every Moving AI map of a directory through the gRPC API (`bench maps`);
//! - [`worlds`]: random worlds of boxes and balls in 2, 3 or 6 dimensions through the gRPC API,
//!   against a fine-grid optimum (`bench worlds`);
//! - [`failover`]: what a session costs when its replica drains under a drive and the client
//!   moves it to another (`bench failover`);
//! - [`contention`]: health and a small session's ticks on a quiet server and beside heavy
//!   requests of every class the limits count (`bench contention`);
//! - [`fleet`]: many sessions at once, on one shared world or each on its own, against a server
//!   process whose memory and threads are sampled (`bench fleet`);
//! - [`soak`]: hostile and faulty clients against well-behaved ones, and what the server's
//!   threads, memory and descriptors do meanwhile (`bench soak`).
//!
//! The learning curves (`bench learn`) are in [`crate::apps::learn`].

pub mod contention;
pub mod failover;
pub mod fleet;
pub mod fleet_scenario;
pub mod grpc;
pub mod maps;
pub mod shm;
pub mod soak;
pub mod solve;
pub mod tracing;
pub mod worlds;
