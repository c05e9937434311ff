//! The discretizing layer's actor: coarse-codes state and target, relaxes the field (Eq. 4), and
//! passes on only the neurons around the plant's blob (their σ and their neighbours' σ).
//!
//! Relaxation is CPU-heavy, so this actor never runs on the service's async worker threads: each
//! session has its own *layer thread*, a single-threaded runtime that carries this actor together
//! with the session's interneuron and control actors (see [`super`]).

use super::interneuron::{BlobActivity, FieldValues, InterneuronHandle};
use super::{elapsed_ns, ReplyTx, TickMeta};
use crate::model::closed_loop::FieldMode;
use crate::model::discretizing::DiscretizingLayer;
use crate::model::freespace::FreeSpace;
use crate::model::obstacles::Obstacles;
use crate::service::status::ServiceError;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Instant;
use tokio::sync::{mpsc, oneshot};

/// A message to the discretizing layer.
#[derive(Debug)]
pub enum DiscretizingMsg {
    /// One closed-loop tick.
    Tick {
        /// Sequence number.
        seq: u64,
        /// Plant state.
        state: Vec<f64>,
        /// Target (the stream's current one).
        target: Vec<f64>,
        /// Where the answer goes.
        reply: ReplyTx,
        /// Parent of the layer spans of this tick (telemetry).
        span: tracing::Span,
    },
    /// New obstacles and free space on the same lattice, from the next tick on.
    SetWorld {
        /// The free space.
        space: Arc<FreeSpace>,
        /// The obstacles.
        obstacles: Arc<Obstacles>,
        /// Acknowledged once in force.
        done: oneshot::Sender<()>,
    },
}

/// Handle to a session's discretizing actor.
#[derive(Debug, Clone)]
pub struct DiscretizingHandle {
    tx: mpsc::Sender<DiscretizingMsg>,
    lend: mpsc::Sender<oneshot::Sender<LayerLease>>,
    lent: Arc<AtomicBool>,
}

/// The session's layer runtime, lent to another thread (a shared-memory bridge) which then drives
/// the three layer actors itself: a tick is answered without any cross-thread wake-up. While the
/// lease is out the layer thread sleeps, so the session's layers only run when the borrower
/// drives them (`block_on`); dropping the lease gives the runtime back.
pub struct LayerLease {
    rt: Arc<tokio::runtime::Runtime>,
    lent: Arc<AtomicBool>,
    // dropped after `lent` is cleared: wakes the layer thread
    _back: std::sync::mpsc::Sender<()>,
}

impl std::fmt::Debug for LayerLease {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("LayerLease").finish_non_exhaustive()
    }
}

impl LayerLease {
    /// Runs `fut` to completion on this thread, driving the session's layer actors meanwhile.
    /// Must not be called from inside an async runtime.
    pub fn block_on<F: std::future::Future>(&self, fut: F) -> F::Output {
        self.rt.block_on(fut)
    }
}

impl Drop for LayerLease {
    fn drop(&mut self) {
        self.lent.store(false, Ordering::Release);
    }
}

/// What the discretizing actor starts with.
pub struct DiscretizingInit {
    /// Session id (for logs).
    pub session: String,
    /// The layer, with its per-layout work made (its memory is accounted for).
    pub layer: DiscretizingLayer,
    /// Channel capacity.
    pub capacity: usize,
}

impl DiscretizingHandle {
    /// Starts the session's layer thread: a single-threaded runtime on which `next_layers` spawns
    /// the interneuron and control actors (it runs inside that runtime's context) and this actor
    /// then runs, feeding the interneuron actor `next_layers` returned.
    pub fn spawn(
        init: DiscretizingInit,
        next_layers: impl FnOnce() -> InterneuronHandle,
    ) -> Result<Self, ServiceError> {
        let (tx, rx) = mpsc::channel(init.capacity);
        let name = format!("layers-{}", init.session);
        let rt = tokio::runtime::Builder::new_current_thread()
            .build()
            .map_err(|e| ServiceError::Internal(format!("cannot start a layer runtime: {e}")))?;
        let next = {
            let _in_layer_runtime = rt.enter();
            next_layers()
        };
        let actor = Discretizing {
            session: init.session,
            layer: init.layer,
            next,
        };
        let rt = Arc::new(rt);
        let (lend, lend_rx) = mpsc::channel(1);
        let run = rt.spawn(actor.run(rx));
        let layer_rt = rt.clone();
        let lent = Arc::new(AtomicBool::new(false));
        let layer_lent = lent.clone();
        std::thread::Builder::new()
            .name(name)
            .stack_size(1 << 20)
            // the runtime (with the other two layers' tasks) ends when this actor does
            .spawn(move || layer_thread(layer_rt, layer_lent, run, lend_rx))
            .map_err(|e| ServiceError::Internal(format!("cannot start a layer thread: {e}")))?;
        Ok(DiscretizingHandle { tx, lend, lent })
    }

    /// Borrows the session's layer runtime (see [`LayerLease`]); None when it is lent already
    /// (another bridge drives this session) or the layers have stopped.
    pub async fn lend(&self) -> Option<LayerLease> {
        if self.lent.swap(true, Ordering::AcqRel) {
            return None;
        }
        let (ask, answer) = oneshot::channel();
        let lease = match self.lend.try_send(ask) {
            Ok(()) => answer.await.ok(),
            Err(_) => None,
        };
        if lease.is_none() {
            self.lent.store(false, Ordering::Release);
        }
        lease
    }

    /// Sends a message (waits while the layer's queue is full). Fails when the actor is gone.
    pub async fn send(&self, msg: DiscretizingMsg) -> Result<(), ServiceError> {
        self.tx
            .send(msg)
            .await
            .map_err(|_| ServiceError::Internal("the discretizing layer has stopped".into()))
    }
}

/// The layer thread: drives the layer runtime until the discretizing actor ends, stepping aside
/// while the runtime is lent.
fn layer_thread(
    rt: Arc<tokio::runtime::Runtime>,
    lent: Arc<AtomicBool>,
    mut run: tokio::task::JoinHandle<()>,
    mut lend_rx: mpsc::Receiver<oneshot::Sender<LayerLease>>,
) {
    loop {
        let ask = rt.block_on(async {
            tokio::select! {
                biased;
                _ = &mut run => None,
                ask = lend_rx.recv() => ask,
            }
        });
        let Some(ask) = ask else { break };
        let (back, returned) = std::sync::mpsc::channel();
        let lease = LayerLease {
            rt: rt.clone(),
            lent: lent.clone(),
            _back: back,
        };
        // a requester that went away drops the lease, which clears the flag; otherwise wait
        // until the borrower drops it (its sender with it)
        if ask.send(lease).is_ok() {
            let _ = returned.recv();
        }
    }
    // every handle is gone: let the actor finish what it holds
    if !run.is_finished() {
        let _ = rt.block_on(run);
    }
}

struct Discretizing {
    session: String,
    layer: DiscretizingLayer,
    next: InterneuronHandle,
}

impl Discretizing {
    async fn run(mut self, mut rx: mpsc::Receiver<DiscretizingMsg>) {
        tracing::debug!(session = %self.session, "discretizing layer started");
        while let Some(msg) = rx.recv().await {
            match msg {
                DiscretizingMsg::Tick {
                    seq,
                    state,
                    target,
                    reply,
                    span: parent,
                } => {
                    let span = tracing::trace_span!(
                        parent: &parent,
                        "discretizing",
                        session = %self.session,
                        seq,
                        solver = tracing::field::Empty,
                        iterations = tracing::field::Empty,
                        residual = tracing::field::Empty,
                        blob = tracing::field::Empty
                    );
                    let _enter = span.enter();
                    let t0 = Instant::now();
                    // a panic in the numerics fails this tick, not the session's actor
                    let result = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
                        self.layer.tick(&state, &target).map_err(ServiceError::from)
                    }))
                    .unwrap_or_else(|_| {
                        let (space, obstacles) = (
                            self.layer.free_space().clone(),
                            self.layer.obstacles().clone(),
                        );
                        self.layer.set_world(space, obstacles);
                        Err(ServiceError::Internal(
                            "the discretizing layer failed on this state (a panic in the numerics)"
                                .into(),
                        ))
                    });
                    match result {
                        Ok(coded) => {
                            let solve = coded.solve;
                            let blob = self.layer.blob().clone();
                            span.record("solver", solve.solver);
                            span.record("iterations", solve.iterations);
                            span.record("residual", solve.residual);
                            span.record("blob", blob.len());
                            tracing::trace!(
                                iterations = solve.iterations,
                                residual = solve.residual,
                                blob = blob.len(),
                                "relaxed"
                            );
                            // a field relaxed once per target is shared as it is; the dipole's,
                            // relaxed every tick, travels as the patch the blob reading needs
                            let values = if self.layer.field() == FieldMode::Dipole {
                                FieldValues::Patch(self.layer.patch())
                            } else {
                                FieldValues::Shared(self.layer.sigma().clone())
                            };
                            let meta = TickMeta {
                                seq,
                                distance: coded.distance,
                                distance_to_go: coded.distance_to_go,
                                solve,
                                timings_ns: [elapsed_ns(t0), 0, 0],
                                entered: t0,
                                reply,
                                span: parent.clone(),
                            };
                            let msg = BlobActivity {
                                meta,
                                space: self.layer.free_space().clone(),
                                blob,
                                values,
                                guard: coded.guard,
                                state,
                                target,
                                sink: self.layer.sink(),
                            };
                            // the span is entered only while this actor computes, not while
                            // the runtime runs the other layers
                            drop(_enter);
                            if self.next.send(msg).await.is_err() {
                                break; // the pipeline is shutting down
                            }
                        }
                        Err(e) => {
                            tracing::trace!(seq, error = %e, "tick refused");
                            let _ = reply.send(Err(e));
                        }
                    }
                }
                DiscretizingMsg::SetWorld {
                    space,
                    obstacles,
                    done,
                } => {
                    self.layer.set_world(space, obstacles);
                    tracing::debug!(session = %self.session, active = self.layer.free_space().len(), "world updated");
                    let _ = done.send(());
                }
            }
        }
        tracing::debug!(session = %self.session, "discretizing layer stopped");
    }
}
