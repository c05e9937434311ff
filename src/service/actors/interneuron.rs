//! The interneuron layer's actor (Eq. 5–8): reads the activity flows `I_ij = w_ij (σ_i − σ_j)` on
//! the connections leaving the plant's blob, and the planned speed `d = Σ_i (s_i/s) Σ_j I_ij g_ij`.
//!
//! It gets only the blob and the σ of the blob's neurons and their neighbours (a few dozen values),
//! never the whole field: it scatters them into its own buffer over the free space's slots and
//! runs the library's [`InterneuronOutputs::read`], which reads exactly those slots. A field relaxed
//! once per target (target and descent fields) is shared instead, never copied.

use super::control::{ControlHandle, InterneuronActivity};
use super::{elapsed_ns, PipelineClosed, TickMeta};
use crate::model::coding::Blob;
use crate::model::freespace::FreeSpace;
use crate::model::grid::Lattice;
use crate::model::interneuron::{Guard, InterneuronOutputs, ReadSettings, Reading, Rectification};
use std::sync::Arc;
use std::time::Instant;
use tokio::sync::mpsc;

/// The discretizing layer's message: the plant's blob and the σ values around it.
#[derive(Debug)]
pub struct BlobActivity {
    /// What travels with the tick.
    pub meta: TickMeta,
    /// The free-space layout the slots refer to (shared, not copied).
    pub space: Arc<FreeSpace>,
    /// The plant's blob (slots and coding activities).
    pub blob: Blob,
    /// The field's values the reading needs.
    pub values: FieldValues,
    /// Blocked directions at the plant (the wall guard).
    pub guard: Guard,
    /// The plant's state.
    pub state: Vec<f64>,
    /// The target.
    pub target: Vec<f64>,
    /// Descent field: the slot of the target's home neuron (the descent reading).
    pub sink: Option<usize>,
}

/// The equilibrium as the discretizing layer passes it on.
#[derive(Debug, Clone)]
pub enum FieldValues {
    /// `(slot, σ)` of the blob's neurons and their active neighbours (a field relaxed anew every
    /// tick: only what the blob reading looks at).
    Patch(Vec<(u32, f64)>),
    /// The whole equilibrium, shared (a field relaxed once per target).
    Shared(Arc<Vec<f64>>),
}

/// Interneuron settings.
#[derive(Debug, Clone, Copy)]
pub struct InterneuronSettings {
    /// Rectification of the flows.
    pub rectification: Rectification,
    /// Divisive normalisation per blob neuron.
    pub normalise: bool,
}

/// Handle to a session's interneuron actor.
#[derive(Debug, Clone)]
pub struct InterneuronHandle {
    tx: mpsc::Sender<BlobActivity>,
}

impl InterneuronHandle {
    /// Starts the actor as a tokio task feeding `next`.
    pub fn spawn(
        session: String,
        disc: Arc<Lattice>,
        settings: InterneuronSettings,
        capacity: usize,
        next: ControlHandle,
    ) -> Self {
        let (tx, mut rx) = mpsc::channel::<BlobActivity>(capacity);
        tokio::spawn(async move {
            let mut sigma: Vec<f64> = Vec::new();
            let mut generation = 0;
            while let Some(msg) = rx.recv().await {
                let span = tracing::trace_span!(
                    parent: &msg.meta.span,
                    "interneuron",
                    session = %session,
                    seq = msg.meta.seq,
                    units = tracing::field::Empty
                );
                let _enter = span.enter();
                let t0 = Instant::now();
                let sigma: &[f64] = match &msg.values {
                    FieldValues::Shared(all) => all,
                    FieldValues::Patch(patch) => {
                        if generation != msg.space.generation() || sigma.len() != msg.space.len() {
                            sigma.clear();
                            sigma.resize(msg.space.len(), 0.0);
                            generation = msg.space.generation();
                        }
                        for &(a, v) in patch {
                            sigma[a as usize] = v;
                        }
                        &sigma
                    }
                };
                let mut outputs = InterneuronOutputs::default();
                outputs.read(
                    &Reading {
                        disc: disc.as_ref(),
                        space: &msg.space,
                        sigma,
                        blob: &msg.blob,
                        state: &msg.state,
                        target: &msg.target,
                        sink: msg.sink,
                    },
                    &ReadSettings {
                        rectification: settings.rectification,
                        normalise: settings.normalise,
                        guard: &msg.guard,
                    },
                );
                let mut meta = msg.meta;
                meta.timings_ns[1] = elapsed_ns(t0);
                span.record("units", outputs.units.len());
                tracing::trace!(units = outputs.units.len(), "flows read");
                drop(_enter);
                if next
                    .send(InterneuronActivity { meta, outputs })
                    .await
                    .is_err()
                {
                    break;
                }
            }
            tracing::debug!(session = %session, "interneuron layer stopped");
        });
        InterneuronHandle { tx }
    }

    /// Sends (waits while the layer's queue is full). Fails when the actor is gone.
    pub async fn send(&self, msg: BlobActivity) -> Result<(), PipelineClosed> {
        self.tx.send(msg).await.map_err(|_| PipelineClosed)
    }
}
