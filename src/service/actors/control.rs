//! The control layer's actor (Eq. 14–16): sums the interneuron outputs through the command
//! connections into the control vector, scales it to the tracked speed and answers the tick.
//! The command connections are read from the session's [`CommandCell`] once per tick, so the
//! `Learn` RPC, online adaptation and publishes of shared weights take effect at the next tick.

use super::{elapsed_ns, PipelineClosed, TickMeta, TickReply};
use crate::model::closed_loop::{tracked_control, SpeedProfile, TrackedControl};
use crate::model::grid::Lattice;
use crate::model::interneuron::InterneuronOutputs;
use crate::service::weights::CommandCell;
use std::sync::Arc;
use std::time::Instant;
use tokio::sync::mpsc;

/// The interneuron layer's message: the outputs of the interneurons around the plant.
#[derive(Debug)]
pub struct InterneuronActivity {
    /// What travels with the tick.
    pub meta: TickMeta,
    /// Interneuron outputs and the planned speed.
    pub outputs: InterneuronOutputs,
}

/// Handle to a session's control actor.
#[derive(Debug, Clone)]
pub struct ControlHandle {
    tx: mpsc::Sender<InterneuronActivity>,
}

/// What the control actor works with.
pub struct ControlInit {
    /// Session id (for logs).
    pub session: String,
    /// The lattice.
    pub disc: Arc<Lattice>,
    /// Command connections.
    pub commands: Arc<CommandCell>,
    /// Tracked speed.
    pub speed: SpeedProfile,
    /// Reach tolerance.
    pub tolerance: f64,
    /// Channel capacity.
    pub capacity: usize,
}

impl ControlHandle {
    /// Starts the actor as a tokio task.
    pub fn spawn(init: ControlInit) -> Self {
        let (tx, mut rx) = mpsc::channel::<InterneuronActivity>(init.capacity);
        tokio::spawn(async move {
            while let Some(msg) = rx.recv().await {
                let span = tracing::trace_span!(
                    parent: &msg.meta.span,
                    "control",
                    session = %init.session,
                    seq = msg.meta.seq,
                    distance = msg.meta.distance
                );
                let _enter = span.enter();
                let t0 = Instant::now();
                let commands = init.commands.current();
                let TickMeta {
                    seq,
                    distance,
                    distance_to_go,
                    solve,
                    mut timings_ns,
                    entered,
                    reply,
                    span: _,
                } = msg.meta;
                let TrackedControl {
                    control,
                    planned_velocity,
                    ..
                } = tracked_control(
                    init.disc.as_ref(),
                    &msg.outputs,
                    commands.as_ref(),
                    init.speed
                        .tracked(distance, msg.outputs.reach, init.tolerance),
                );
                let reached = distance <= init.tolerance;
                timings_ns[2] = elapsed_ns(t0);
                tracing::trace!(
                    distance,
                    pipeline_ns = elapsed_ns(entered),
                    "control vector"
                );
                let _ = reply.send(Ok(TickReply {
                    seq,
                    control,
                    planned_velocity,
                    distance,
                    distance_to_go,
                    reached,
                    stalled: !reached && msg.outputs.stalled,
                    timings_ns,
                    solve,
                }));
            }
            tracing::debug!(session = %init.session, "control layer stopped");
        });
        ControlHandle { tx }
    }

    /// Sends a message (waits while the queue is full). Fails when the actor is gone.
    pub async fn send(&self, msg: InterneuronActivity) -> Result<(), PipelineClosed> {
        self.tx.send(msg).await.map_err(|_| PipelineClosed)
    }
}
