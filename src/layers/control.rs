//! The control layer's actor (Eq. 14–16): sums the interneuron outputs through the command
//! connections into the control vector, scales it to the tracked speed and answers the tick.
//! The command connections are read from the session's [`CommandCell`] once per tick, so the
//! `Learn` RPC, online adaptation and publishes of shared weights take effect at the next tick.

use super::commands::CommandCell;
use super::{elapsed_ns, LayerTx, Routed, TickData, TickError, TickReply};
use crate::model::closed_loop::{tracked_control, SpeedProfile, TrackedControl};
use crate::model::grid::Discretization;
use crate::model::interneuron::InterneuronOutputs;
use std::sync::Arc;
use std::time::Instant;
use tokio::sync::mpsc;

/// The interneuron layer's message: the outputs of the interneurons around the plant.
#[derive(Debug)]
pub struct InterneuronActivity {
    /// What travels with the tick.
    pub data: TickData,
    /// Interneuron outputs and the planned speed.
    pub outputs: InterneuronOutputs,
}

/// What the control layer works with.
#[derive(Clone)]
pub struct ControlSettings {
    /// The discretization.
    pub disc: Arc<dyn Discretization>,
    /// Command connections.
    pub commands: Arc<CommandCell>,
    /// Tracked speed.
    pub speed: SpeedProfile,
    /// Reach tolerance.
    pub tolerance: f64,
}

/// Stage 3 of a tick: the control vector and the answer.
pub fn stage(settings: &ControlSettings, msg: InterneuronActivity) -> TickReply {
    let TickData {
        session,
        seq,
        distance,
        distance_to_go,
        solve,
        mut timings_ns,
        entered,
        span: parent,
    } = msg.data;
    let span = tracing::trace_span!(parent: &parent, "control", session = %session, seq, distance);
    let _enter = span.enter();
    let t0 = Instant::now();
    let commands = settings.commands.current();
    let speed = settings
        .speed
        .tracked(distance, msg.outputs.reach, settings.tolerance);
    let TrackedControl {
        control,
        planned_velocity,
        ..
    } = tracked_control(
        settings.disc.as_ref(),
        &msg.outputs,
        commands.as_ref(),
        speed,
    );
    timings_ns[2] = elapsed_ns(t0);
    tracing::trace!(
        distance,
        pipeline_ns = elapsed_ns(entered),
        "control vector"
    );
    let reached = distance <= settings.tolerance;
    TickReply {
        seq,
        control,
        planned_velocity,
        distance,
        distance_to_go,
        reached,
        stalled: !reached && msg.outputs.stalled,
        timings_ns,
        solve,
    }
}

/// Handle to a session's control actor.
#[derive(Debug, Clone)]
pub struct ControlHandle {
    tx: LayerTx<Routed<InterneuronActivity>>,
}

impl ControlHandle {
    /// Spawns the actor on `rt`.
    pub fn spawn(rt: &tokio::runtime::Handle, settings: ControlSettings, capacity: usize) -> Self {
        let (tx, rx) = LayerTx::channel(capacity, "control");
        rt.spawn(Control { settings }.run(rx));
        ControlHandle { tx }
    }

    /// Sends a message (waits while the queue is full). Fails when the actor is gone.
    pub async fn send(&self, msg: Routed<InterneuronActivity>) -> Result<(), TickError> {
        self.tx.send(msg).await
    }
}

struct Control {
    settings: ControlSettings,
}

impl Control {
    async fn run(self, mut rx: mpsc::Receiver<Routed<InterneuronActivity>>) {
        while let Some(Routed { msg, reply }) = rx.recv().await {
            let _ = reply.send(Ok(stage(&self.settings, msg)));
        }
        tracing::debug!("control layer stopped");
    }
}
