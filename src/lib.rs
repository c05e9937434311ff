//! # neuropilot
//!
//! Motion control and path planning with the integrated neural architecture of Szepesvári &
//! Lőrincz, "An Integrated Architecture for Motion-Control and Path-Planning" (J. Robotic Systems
//! 15(1), 1998).
//!
//! ## Layout
//!
//! The tree follows the paper's layers:
//!
//! - [`model`]: the pure numerics, with no async runtime, RPC or shared-memory imports.
//!   - [`model::grid`]: discretizing neurons (centres, neighbour graph; lattice and general graph);
//!   - [`model::coding`]: coarse coding by truncated Gaussian receptive fields;
//!   - [`model::obstacles`], [`model::freespace`]: obstacles, maps, inactive neurons, the free space F;
//!   - [`model::field`], [`model::relax`]: the external flow and spreading activation to equilibrium;
//!   - [`model::interneuron`]: interneurons on neighbour connections, activity flows, planned speed;
//!   - [`model::control`]: control neurons and command connections (prewired or stored);
//!   - [`model::learning`]: the Hebbian rule from random motor babbling;
//!   - [`model::plant`]: plants `q̇ = g(q) + f(q) u`, RK4;
//!   - [`model::closed_loop`]: the controller and the closed loop from a start to a target.
//! - [`learn`]: babbling into weights files, the learning-curve bench, online adaptation.
//! - [`reproduce`]: the experiments of Sec. 4, figure by figure (CSV, PNG, `summary.json`).
//! - [`scenarios`]: Moving AI benchmark maps and scenarios driven end to end;
//!   [`bench_maps`]: every map of a directory through the gRPC API.
//! - [`plot`]: small PNG plotting helpers on top of `plotters`.
//! - [`bench`](mod@bench): solver benchmarks and the export of the free-space system (MatrixMarket).
//! - [`demo`]: `neuropilot demo`, the shared-memory plant driven around an obstacle.
//! - [`shm`]: plant in the loop over shared memory (iceoryx2): the plant simulator process and
//!   the bridge.
//! - [`weights`]: learned weights on disk (safetensors, atomic saves, checked loads) and a
//!   directory of named weights shared between sessions.
//! - [`bench`](mod@bench): solver benchmarks and the export of the free-space system (MatrixMarket).
//! - [`service`]: the layers as actors behind the gRPC API (`neuropilot serve`): the
//!   discretizing, interneuron and control actors per session (and an adaptation learner), the
//!   bridge layer attaching a session to a shared-memory plant, the `Learn` RPC.
//! - [`telemetry`]: spans, trace file, Prometheus metrics, live dashboard.
//! - [`client`]: a Rust client of the service (worlds from map files, the closed loop over
//!   `StreamControl`).

#![warn(missing_docs)]
// Numerical kernels index several arrays in lockstep; index loops say that more plainly.
#![allow(clippy::needless_range_loop)]

pub mod bench;
pub mod bench_maps;
pub mod client;
pub mod demo;
pub mod formats;
pub mod learn;
pub mod model;
pub mod plot;
pub mod reproduce;
pub mod scenarios;
pub mod service;
pub mod shm;
pub mod telemetry;
