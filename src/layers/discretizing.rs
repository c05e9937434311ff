//! The discretizing layer's actor: wraps the numerics' [`DiscretizingLayer`] (coding state and
//! target, relaxing the field, the wall guard) and passes on what the interneurons read: the
//! plant's blob and the field around it.

use super::control::{self, ControlSettings};
use super::interneuron::{self, BlobActivity, FieldValues, InterneuronHandle, InterneuronSettings};
use super::{elapsed_ns, LayerTx, ReplyTx, Routed, TickData, TickError, TickReply};
use crate::model::closed_loop::FieldMode;
use crate::model::discretizing::{DiscretizingLayer, Prepared};
use crate::model::freespace::FreeSpace;
use crate::model::obstacles::Obstacles;
use std::collections::VecDeque;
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
        /// The world's per-layout work, made for `space`.
        prepared: Arc<Prepared>,
        /// Acknowledged once in force.
        done: oneshot::Sender<()>,
    },
    /// Hands the layer to a borrower (see [`LentLayers`]); `None` when it is lent already.
    Lend(oneshot::Sender<Option<LentLayers>>),
}

/// Stage 1 of a tick: the discretizing layer codes `state` and `target`, relaxes the field when it
/// must and reads the guard; what it passes on is all the interneuron layer reads (the dipole's
/// field, relaxed every tick, as the patch around the blob; a field relaxed once per target
/// shared, not copied). A panic in the numerics fails this tick, not the layer.
pub fn stage(
    layer: &mut DiscretizingLayer,
    session: &Arc<str>,
    seq: u64,
    state: Vec<f64>,
    target: Vec<f64>,
    parent: &tracing::Span,
) -> Result<BlobActivity, TickError> {
    let span = tracing::trace_span!(
        parent: parent,
        "discretizing",
        session = %session,
        seq,
        solver = tracing::field::Empty,
        iterations = tracing::field::Empty,
        residual = tracing::field::Empty,
        blob = tracing::field::Empty
    );
    let _enter = span.enter();
    let t0 = Instant::now();
    let coded = match std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
        layer.tick(&state, &target)
    })) {
        Ok(coded) => coded?,
        Err(_) => {
            // forget whatever the failed tick left half done
            let (space, obstacles) = (layer.free_space().clone(), layer.obstacles().clone());
            layer.set_world(space, obstacles, None);
            return Err(TickError::Failed("discretizing"));
        }
    };
    let solve = coded.solve;
    let blob = layer.blob().clone();
    span.record("solver", solve.solver);
    span.record("iterations", solve.iterations);
    span.record("residual", solve.residual);
    span.record("blob", blob.len());
    let values = if layer.field() == FieldMode::Dipole {
        FieldValues::Patch(layer.patch())
    } else {
        FieldValues::Shared(layer.sigma().clone())
    };
    Ok(BlobActivity {
        data: TickData {
            session: session.clone(),
            seq,
            distance: coded.distance,
            distance_to_go: coded.distance_to_go,
            solve,
            timings_ns: [elapsed_ns(t0), 0, 0],
            entered: t0,
            span: parent.clone(),
        },
        space: layer.free_space().clone(),
        blob,
        values,
        guard: coded.guard,
        state,
        target,
        sink: layer.sink(),
    })
}

/// Handle to a session's discretizing actor (the head of its layer pipeline).
#[derive(Debug, Clone)]
pub struct DiscretizingHandle {
    tx: LayerTx<DiscretizingMsg>,
}

/// What a session's layer pipeline starts with.
pub struct LayersInit {
    /// Session id (for logs).
    pub session: String,
    /// The discretizing layer, with its per-layout work made (its memory is accounted for).
    pub layer: DiscretizingLayer,
    /// How the interneurons read the flows.
    pub interneuron: InterneuronSettings,
    /// The control layer's commands, speed profile and tolerance.
    pub control: ControlSettings,
    /// Capacity of every channel between the layers.
    pub capacity: usize,
    /// Where the session's long ticks run.
    pub long_ticks: LongTicks,
}

/// Where long ticks run: the layers runtime's blocking threads, as many at once as the runtime
/// has workers. A session whose last discretizing stage took longer than [`LONG_TICK`] runs its
/// next one there, so that long relaxations never occupy the workers that run every session's
/// short ticks (which then wait for the processor, not for another session's tick).
#[derive(Debug, Clone)]
pub struct LongTicks {
    rt: tokio::runtime::Handle,
    slots: Arc<tokio::sync::Semaphore>,
}

impl LongTicks {
    /// Long ticks on `rt`'s blocking threads, `at_once` of them at a time.
    pub fn new(rt: tokio::runtime::Handle, at_once: usize) -> Self {
        LongTicks {
            rt,
            slots: Arc::new(tokio::sync::Semaphore::new(at_once.max(1))),
        }
    }
}

/// A discretizing stage longer than this sends the session's next tick to [`LongTicks`].
pub const LONG_TICK: std::time::Duration = std::time::Duration::from_millis(2);

impl DiscretizingHandle {
    /// Spawns the session's three layer actors on `rt` (the server's layers runtime).
    pub fn spawn(rt: &tokio::runtime::Handle, init: LayersInit) -> Self {
        let disc = init.layer.discretization().clone();
        let control = control::ControlHandle::spawn(rt, init.control.clone(), init.capacity);
        let next = InterneuronHandle::spawn(rt, disc, init.interneuron, init.capacity, control);
        let (tx, rx) = LayerTx::channel(init.capacity, "discretizing");
        let actor = Discretizing {
            session: init.session.into(),
            layer: Some(init.layer),
            interneuron: init.interneuron,
            control: init.control,
            next,
            long_ticks: init.long_ticks,
            last: std::time::Duration::ZERO,
            capacity: init.capacity,
        };
        rt.spawn(actor.run(rx));
        DiscretizingHandle { tx }
    }

    /// Sends a message (waits while the layer's queue is full). Fails when the actor is gone.
    pub async fn send(&self, msg: DiscretizingMsg) -> Result<(), TickError> {
        self.tx.send(msg).await
    }

    /// Borrows the session's layer (see [`LentLayers`]); `None` when another borrower holds it or
    /// the layers have stopped.
    pub async fn lend(&self) -> Option<LentLayers> {
        let (ask, answer) = oneshot::channel();
        self.send(DiscretizingMsg::Lend(ask)).await.ok()?;
        answer.await.ok().flatten()
    }
}

struct Discretizing {
    session: Arc<str>,
    /// `None` while lent.
    layer: Option<DiscretizingLayer>,
    interneuron: InterneuronSettings,
    control: ControlSettings,
    next: InterneuronHandle,
    long_ticks: LongTicks,
    /// How long the last discretizing stage took.
    last: std::time::Duration,
    /// At most this many ticks wait while the layer is lent.
    capacity: usize,
}

impl Discretizing {
    /// Stage 1 of a tick, on this worker or, after a long one, on the long-tick threads.
    /// `None` when the runtime is shutting down.
    async fn stage(
        &mut self,
        seq: u64,
        state: Vec<f64>,
        target: Vec<f64>,
        span: &tracing::Span,
    ) -> Option<Result<BlobActivity, TickError>> {
        let t0 = Instant::now();
        let out = if self.last > LONG_TICK {
            let permit = self.long_ticks.slots.clone().acquire_owned().await.ok()?;
            let mut layer = self.layer.take().expect("not lent while ticking");
            let (session, span) = (self.session.clone(), span.clone());
            let (layer, out) = self
                .long_ticks
                .rt
                .spawn_blocking(move || {
                    let _held = permit;
                    let out = stage(&mut layer, &session, seq, state, target, &span);
                    (layer, out)
                })
                .await
                .ok()?;
            self.layer = Some(layer);
            out
        } else {
            let layer = self.layer.as_mut().expect("checked");
            stage(layer, &self.session, seq, state, target, span)
        };
        self.last = t0.elapsed();
        Some(out)
    }

    async fn run(mut self, mut rx: mpsc::Receiver<DiscretizingMsg>) {
        tracing::debug!(session = %self.session, "discretizing layer started");
        // ticks that arrived while the layer was lent, in order
        let mut waiting: VecDeque<DiscretizingMsg> = VecDeque::new();
        let mut back: Option<oneshot::Receiver<DiscretizingLayer>> = None;
        loop {
            let msg = match (&mut back, waiting.is_empty()) {
                (Some(b), _) => {
                    tokio::select! {
                        layer = b => {
                            back = None;
                            // a borrower that vanished without returning it took it down
                            let Ok(layer) = layer else { break };
                            self.layer = Some(layer);
                            continue;
                        }
                        m = rx.recv() => m,
                    }
                }
                (None, false) => waiting.pop_front(),
                (None, true) => rx.recv().await,
            };
            let Some(msg) = msg else { break };
            match msg {
                DiscretizingMsg::Tick { reply, .. }
                    if self.layer.is_none() && waiting.len() >= self.capacity =>
                {
                    // a borrower that never gives the layer back must not make its session's
                    // other streams a queue without bound
                    let _ = reply.send(Err(TickError::Busy(self.capacity)));
                }
                DiscretizingMsg::Tick { .. } if self.layer.is_none() => waiting.push_back(msg),
                DiscretizingMsg::Tick {
                    seq,
                    state,
                    target,
                    reply,
                    span,
                } => {
                    let Some(staged) = self.stage(seq, state, target, &span).await else {
                        break; // the runtime is shutting down
                    };
                    match staged {
                        Ok(msg) => {
                            if self.next.send(Routed { msg, reply }).await.is_err() {
                                break; // the pipeline is shutting down
                            }
                        }
                        Err(e) => {
                            tracing::trace!(seq, error = %e, "tick refused");
                            let _ = reply.send(Err(e));
                        }
                    }
                    // fairness: the session's next queued tick goes behind every other
                    // session's ready work (a queue that is never empty would otherwise keep
                    // this worker until the cooperative budget runs out)
                    tokio::task::yield_now().await;
                }
                DiscretizingMsg::SetWorld {
                    space,
                    obstacles,
                    prepared,
                    done,
                } => {
                    // while lent, the borrower takes the session's world itself at its next tick
                    if let Some(layer) = self.layer.as_mut() {
                        layer.set_world(space, obstacles, Some(&prepared));
                        tracing::debug!(session = %self.session, active = layer.free_space().len(), "world updated");
                    }
                    let _ = done.send(());
                }
                DiscretizingMsg::Lend(ask) => {
                    let Some(layer) = self.layer.take() else {
                        let _ = ask.send(None);
                        continue;
                    };
                    let (give_back, returned) = oneshot::channel();
                    let lent = LentLayers {
                        session: self.session.clone(),
                        layer: Some(layer),
                        back: Some(give_back),
                        interneuron: interneuron::Reader::new(self.interneuron),
                        control: self.control.clone(),
                    };
                    match ask.send(Some(lent)) {
                        Ok(()) => back = Some(returned),
                        // the asker went away: the lease's drop already sent the layer back
                        Err(Some(mut lent)) => self.layer = lent.layer.take(),
                        Err(None) => {}
                    }
                }
            }
        }
        tracing::debug!(session = %self.session, "discretizing layer stopped");
    }
}

/// A session's discretizing layer lent to a borrower, with what the other two layers need: the
/// borrower runs the three stages of a tick in a row on its own thread. Dropping it gives the layer
/// back to the actor, which meanwhile queues the session's other ticks.
pub struct LentLayers {
    session: Arc<str>,
    layer: Option<DiscretizingLayer>,
    back: Option<oneshot::Sender<DiscretizingLayer>>,
    interneuron: interneuron::Reader,
    control: ControlSettings,
}

impl std::fmt::Debug for LentLayers {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("LentLayers").finish_non_exhaustive()
    }
}

impl LentLayers {
    /// The lent layer (e.g. to give it the session's current world).
    pub fn layer_mut(&mut self) -> &mut DiscretizingLayer {
        self.layer.as_mut().expect("held until drop")
    }

    /// One tick through the three stages, here.
    pub fn tick(
        &mut self,
        seq: u64,
        state: Vec<f64>,
        target: Vec<f64>,
        span: &tracing::Span,
    ) -> Result<TickReply, TickError> {
        let session = self.session.clone();
        let blob = stage(self.layer_mut(), &session, seq, state, target, span)?;
        let disc = self.layer_mut().discretization().clone();
        let read = self.interneuron.stage(disc.as_ref(), blob);
        Ok(control::stage(&self.control, read))
    }
}

impl Drop for LentLayers {
    fn drop(&mut self) {
        if let (Some(layer), Some(back)) = (self.layer.take(), self.back.take()) {
            let _ = back.send(layer);
        }
    }
}
