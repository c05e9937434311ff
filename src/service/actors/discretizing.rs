//! The discretizing layer's actor: coarse-codes state and target, relaxes the field (Eq. 4), and
//! passes on only the neurons around the plant's blob (their σ and their neighbours' σ).
//!
//! Relaxation is CPU-heavy, so this actor never runs on the service's async worker threads: each
//! session has its own *layer thread*, a single-threaded runtime that carries this actor together
//! with the session's interneuron and control actors (see [`super`]).

use super::interneuron::{BlobActivity, InterneuronHandle};
use super::{elapsed_ns, ReplyTx, TickMeta};
use crate::model::closed_loop::{dist, geodesic, target_rhs, FieldMode};
use crate::model::coding::CoarseCoder;
use crate::model::field::{equilibrium, ExternalFlow};
use crate::model::freespace::FreeSpace;
use crate::model::grid::{Discretization, Lattice};
use crate::model::interneuron::Guard;
use crate::model::obstacles::Obstacles;
use crate::model::relax::{solver_by_name, RelaxOptions, Relaxation, SolveStats};
use crate::model::ModelError;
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
    /// The lattice.
    pub disc: Arc<Lattice>,
    /// Receptive fields.
    pub coder: CoarseCoder,
    /// Free space.
    pub space: Arc<FreeSpace>,
    /// Obstacles.
    pub obstacles: Arc<Obstacles>,
    /// Solver name (used again when the world changes).
    pub solver: String,
    /// The solver, already prepared for `space` (its memory is accounted for).
    pub prepared: Box<dyn Relaxation>,
    /// Relaxation options.
    pub relax: RelaxOptions,
    /// Whether the wall guard silences interneurons pushing out of free space.
    pub wall_guard: bool,
    /// Which equilibrium the control follows.
    pub field: FieldMode,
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
        let solver = init.prepared;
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
            disc: init.disc,
            coder: init.coder,
            space: init.space,
            obstacles: init.obstacles,
            solver,
            solver_name: init.solver,
            relax: init.relax,
            wall_guard: init.wall_guard,
            field: init.field,
            target_stats: None,
            geodesic: None,
            flow: ExternalFlow::default(),
            sigma: Vec::new(),
            coded_target: None,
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
    disc: Arc<Lattice>,
    coder: CoarseCoder,
    space: Arc<FreeSpace>,
    obstacles: Arc<Obstacles>,
    solver: Box<dyn Relaxation>,
    solver_name: String,
    relax: RelaxOptions,
    wall_guard: bool,
    field: FieldMode,
    /// In [`FieldMode::Target`], the solve of the current target's field (None = to do).
    target_stats: Option<SolveStats>,
    geodesic: Option<Vec<f64>>,
    flow: ExternalFlow,
    sigma: Vec<f64>,
    coded_target: Option<Vec<f64>>,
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
                        self.tick(&state, &target).map_err(ServiceError::from)
                    }))
                    .unwrap_or_else(|_| {
                        self.sigma.clear();
                        self.coded_target = None;
                        self.geodesic = None;
                        self.target_stats = None;
                        Err(ServiceError::Internal(
                            "the discretizing layer failed on this state (a panic in the numerics)"
                                .into(),
                        ))
                    });
                    match result {
                        Ok((patch, guard, distance_to_go, solve)) => {
                            span.record("solver", solve.solver);
                            span.record("iterations", solve.iterations);
                            span.record("residual", solve.residual);
                            span.record("blob", self.flow.start.len());
                            tracing::trace!(
                                iterations = solve.iterations,
                                residual = solve.residual,
                                blob = self.flow.start.len(),
                                "relaxed"
                            );
                            let meta = TickMeta {
                                seq,
                                distance: dist(&state, &target),
                                distance_to_go,
                                solve,
                                timings_ns: [elapsed_ns(t0), 0, 0],
                                entered: t0,
                                reply,
                                span: parent.clone(),
                            };
                            let msg = BlobActivity {
                                meta,
                                space: self.space.clone(),
                                blob: self.flow.start.clone(),
                                patch,
                                guard,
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
                    match solver_by_name(&self.solver_name, &space, self.disc.dim()) {
                        Ok(s) => self.solver = s,
                        Err(e) => tracing::warn!(error = %e, "keeping the old solver"),
                    }
                    self.space = space;
                    self.obstacles = obstacles;
                    self.sigma.clear(); // the warm start lives on other slots
                    self.coded_target = None;
                    self.geodesic = None;
                    self.target_stats = None;
                    tracing::debug!(session = %self.session, active = self.space.len(), "world updated");
                    let _ = done.send(());
                }
            }
        }
        tracing::debug!(session = %self.session, "discretizing layer stopped");
    }

    fn check(&self, what: &str, q: &[f64]) -> Result<(), ModelError> {
        self.disc.check_point(what, q)?;
        if self.obstacles.contains(q) {
            return Err(ModelError::InObstacle {
                what: what.into(),
                point: q.to_vec(),
            });
        }
        Ok(())
    }

    #[allow(clippy::type_complexity)]
    fn tick(
        &mut self,
        state: &[f64],
        target: &[f64],
    ) -> Result<(Vec<(u32, f64)>, Guard, f64, SolveStats), ModelError> {
        self.check("state", state)?;
        let new_target = self.coded_target.as_deref() != Some(target);
        if new_target {
            self.coded_target = None;
            self.geodesic = None;
            self.target_stats = None;
            self.check("target", target)?;
        }
        self.flow.update(
            self.disc.as_ref(),
            &self.space,
            &self.coder,
            state,
            new_target.then_some(target),
        )?;
        if new_target {
            self.coded_target = Some(target.to_vec());
        }
        let stats = match self.field {
            FieldMode::Dipole => equilibrium(
                self.solver.as_mut(),
                &self.space,
                &self.flow,
                &mut self.sigma,
                &self.relax,
            )?,
            FieldMode::Target => match self.target_stats {
                Some(s) => SolveStats { iterations: 0, ..s },
                None => {
                    let rhs = target_rhs(&self.space, &self.flow);
                    self.sigma.clear();
                    self.sigma.resize(self.space.len(), 0.0);
                    let s = self
                        .solver
                        .relax(&self.space, &rhs, &mut self.sigma, &self.relax)?;
                    self.target_stats = Some(s);
                    s
                }
            },
        };
        // only what the interneurons around the plant read: σ on the blob and its neighbours
        let blob = &self.flow.start;
        let mut patch = Vec::with_capacity(blob.len() * (1 + self.disc.max_neighbours()));
        for &a in &blob.slots {
            patch.push((a, self.sigma[a as usize]));
            for &b in self.space.neighbours(a as usize) {
                patch.push((b, self.sigma[b as usize]));
            }
        }
        let guard = if self.wall_guard {
            Guard::at(self.disc.as_ref(), &self.space, state)
        } else {
            Guard::default()
        };
        // free-space distance to go (the stall measure), as the library's controller has it
        let geo = self.geodesic.get_or_insert_with(|| {
            geodesic(
                self.disc.as_ref(),
                &self.space,
                &self.flow.target.slots,
                target,
            )
        });
        let mut c = vec![0.0; state.len()];
        let to_go = blob
            .slots
            .iter()
            .map(|&a| {
                self.disc.centre(self.space.neuron(a as usize), &mut c);
                geo[a as usize] + dist(&c, state)
            })
            .fold(f64::INFINITY, f64::min);
        Ok((patch, guard, to_go, stats))
    }
}
