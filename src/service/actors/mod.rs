//! The three layer actors of one session, named after the paper's layers, and the messages between
//! them. Each actor is a handle (owning a bounded `mpsc::Sender`) and a task (owning the layer's
//! state and the `Receiver`). The pipeline is forward-only:
//!
//! ```text
//! stream ──Tick──▶ discretizing ──BlobActivity──▶ interneuron ──InterneuronActivity──▶ control
//!    ▲             └──────────── the session's layer thread (one single-threaded runtime) ────┘
//!    └──────────────────────────── oneshot reply ◀─────────────────────────────────────┘
//! ```
//!
//! The three actors of a session share one *layer thread*, a single-threaded runtime of its own:
//! the relaxation is CPU-heavy, so it must stay off the service's async workers, and a hand-off
//! between two actors on one thread is a task switch, not the wake-up of a parked OS thread (tens
//! of microseconds on a VM; it set the shared-memory loop's rate when the interneuron and control
//! actors lived on the worker pool). A tick costs one cross-thread wake-up in and its reply out;
//! a shared-memory bridge borrows the runtime instead ([`discretizing::LayerLease`]) and drives the
//! three actors on its own thread, with no wake-up at all. Sessions run side by side on their own
//! layer threads.
//!
//! Replies travel on a oneshot channel carried by each message, so there is no cycle of bounded
//! channels; a layer that fails answers on the oneshot itself. When every handle to the
//! discretizing actor is dropped (no tick can be in flight then: a caller holds the session) its
//! loop ends and the layer thread's runtime drops the other two actors.

pub mod adaptation;
pub mod control;
pub mod discretizing;
pub mod interneuron;

use super::status::ServiceError;
use crate::model::relax::SolveStats;
use std::time::Instant;
use tokio::sync::oneshot;

/// The answer to one tick.
#[derive(Debug, Clone, PartialEq)]
pub struct TickReply {
    /// The request's sequence number.
    pub seq: u64,
    /// Control vector (Eq. 16 scaled to the tracked speed).
    pub control: Vec<f64>,
    /// Planned velocity, scaled like the control.
    pub planned_velocity: Vec<f64>,
    /// Distance from the state to the target.
    pub distance: f64,
    /// Distance to go through free space (shortest path on the neighbour graph).
    pub distance_to_go: f64,
    /// Within the tolerance.
    pub reached: bool,
    /// The layers found no way on (a rest point short of the target).
    pub stalled: bool,
    /// Nanoseconds of compute in the discretizing, interneuron and control layers.
    pub timings_ns: [u64; 3],
    /// The relaxation's statistics.
    pub solve: SolveStats,
}

/// Where a tick's answer goes.
pub type ReplyTx = oneshot::Sender<Result<TickReply, ServiceError>>;

/// What travels with a tick through every layer.
#[derive(Debug)]
pub struct TickMeta {
    /// Sequence number.
    pub seq: u64,
    /// Distance from the state to the target.
    pub distance: f64,
    /// Distance to go through free space.
    pub distance_to_go: f64,
    /// Relaxation statistics.
    pub solve: SolveStats,
    /// Layer compute times so far (ns).
    pub timings_ns: [u64; 3],
    /// When the tick entered the pipeline.
    pub entered: Instant,
    /// The reply channel.
    pub reply: ReplyTx,
    /// The tick's span (the `grpc` span of the request): parent of every layer's span.
    pub span: tracing::Span,
}

/// The next layer has stopped (the session is closing).
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[error("the next layer has stopped")]
pub struct PipelineClosed;

fn elapsed_ns(since: Instant) -> u64 {
    since.elapsed().as_nanos().min(u64::MAX as u128) as u64
}
