//! The paper's neuron layers as actors (Sec. 5: the layers run in parallel and exchange
//! activity): per session a **discretizing**, an **interneuron** and a **control** actor, and an
//! **adaptation** learner beside them when the session adapts online.
//!
//! **One shape.** Every actor is a handle owning a bounded `mpsc::Sender` and a task owning the
//! layer's state and the `Receiver` (`async fn run(self, rx)`), spawned on the server's *layers
//! runtime*: a multi-threaded runtime of its own, with one worker per core, shared by all
//! sessions. So no session costs an OS thread, and the CPU-heavy work of the layers (relaxation,
//! learning) never runs on the workers that serve gRPC and health checks.
//!
//! **One tick.** Each actor wraps a numerics unit and applies one *stage* of the tick
//! ([`discretizing::stage`], [`interneuron::Reader::stage`], [`control::stage`]); the stages are the only
//! implementation of a tick in the service. The pipeline is forward-only:
//!
//! ```text
//! stream ──Tick──▶ discretizing ──BlobActivity──▶ interneuron ──InterneuronActivity──▶ control
//!    ▲                                                                                  │
//!    └───────────────────────────── oneshot reply ◀──────────────────────────────────────┘
//! ```
//!
//! Replies travel on a oneshot carried by each message, so there is no cycle of bounded channels;
//! a layer that fails answers on the oneshot itself. When every handle to the discretizing actor
//! is dropped its loop ends, and the other two follow as their senders go.
//!
//! **Lending.** A borrower that must answer a plant within microseconds on a thread of its own
//! (the shared-memory bridge) asks the discretizing actor for its layer
//! ([`discretizing::DiscretizingHandle::lend`]) and runs the same three stages in a row on its
//! thread ([`discretizing::LentLayers::tick`]), with no hand-off between threads; dropping the
//! lease gives the layer back.

pub mod adaptation;
pub mod commands;
pub mod control;
pub mod discretizing;
pub mod interneuron;

use crate::model::relax::SolveStats;
use crate::model::ModelError;
use std::time::Instant;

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

/// Why a tick got no answer.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum TickError {
    /// The numerics refused the state or target (outside the box, in an obstacle, no path, ...).
    #[error(transparent)]
    Model(#[from] ModelError),
    /// A layer failed on this state (a panic in the numerics was caught).
    #[error("the {0} layer failed on this state")]
    Failed(&'static str),
    /// A layer has stopped (the session is closing).
    #[error("the {0} layer has stopped")]
    Stopped(&'static str),
    /// The session's layers are lent to a shared-memory drive and this many ticks already wait
    /// for them.
    #[error(
        "{0} ticks already wait for this session's layers, lent to a shared-memory drive \
         (runtime.channel_capacity)"
    )]
    Busy(usize),
}

/// The sending end of a layer actor's queue.
pub struct LayerTx<M> {
    tx: tokio::sync::mpsc::Sender<M>,
    layer: &'static str,
}

impl<M> Clone for LayerTx<M> {
    fn clone(&self) -> Self {
        LayerTx {
            tx: self.tx.clone(),
            layer: self.layer,
        }
    }
}

impl<M> std::fmt::Debug for LayerTx<M> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("LayerTx")
            .field("tx", &self.tx)
            .field("layer", &self.layer)
            .finish()
    }
}

impl<M> LayerTx<M> {
    /// A queue of `capacity` messages (at least one) into the actor of `layer`: its sending end
    /// and the actor's receiving end.
    pub(crate) fn channel(
        capacity: usize,
        layer: &'static str,
    ) -> (Self, tokio::sync::mpsc::Receiver<M>) {
        let (tx, rx) = tokio::sync::mpsc::channel(capacity.max(1));
        (LayerTx { tx, layer }, rx)
    }

    /// Sends a message (waits while the layer's queue is full). Fails when the actor is gone.
    pub async fn send(&self, msg: M) -> Result<(), TickError> {
        self.tx
            .send(msg)
            .await
            .map_err(|_| TickError::Stopped(self.layer))
    }
}

/// Where a tick's answer goes.
pub type ReplyTx = tokio::sync::oneshot::Sender<Result<TickReply, TickError>>;

/// What travels with a tick through the stages.
#[derive(Debug, Clone)]
pub struct TickData {
    /// The session's id (a field of every layer's span).
    pub session: std::sync::Arc<str>,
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
    /// The tick's span: parent of every layer's span.
    pub span: tracing::Span,
}

/// A stage's output on its way through the actors: the data and where the answer goes.
#[derive(Debug)]
pub struct Routed<T> {
    /// The stage's output.
    pub msg: T,
    /// Where the tick's answer goes.
    pub reply: ReplyTx,
}

fn elapsed_ns(since: Instant) -> u64 {
    since.elapsed().as_nanos().min(u64::MAX as u128) as u64
}

/// The server's layers runtime: `workers` workers (`runtime.layer_threads`), threads named
/// `layers`.
pub fn runtime(workers: usize) -> std::io::Result<tokio::runtime::Runtime> {
    // the blocking pool runs relaxation set-ups, fields and babbling: bounded, and its idle
    // threads go soon, so a burst of requests leaves no threads behind
    tokio::runtime::Builder::new_multi_thread()
        .worker_threads(workers.max(1))
        .max_blocking_threads(256)
        .thread_keep_alive(std::time::Duration::from_secs(2))
        .thread_name("layers")
        .enable_time()
        .build()
}
