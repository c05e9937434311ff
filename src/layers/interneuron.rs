//! The interneuron layer's actor (Eq. 5–8): reads the activity flows `I_ij = w_ij (σ_i − σ_j)` on
//! the connections around the plant (the blob reading) or at its home neuron (the descent
//! reading) with the numerics' [`InterneuronOutputs::read`].
//!
//! It never gets the whole field when the field changes every tick: only the σ of the blob's
//! neurons and their neighbours, scattered into its own buffer. A field relaxed once per target
//! is shared instead, never copied.

use super::control::{ControlHandle, InterneuronActivity};
use super::{elapsed_ns, LayerTx, Routed, TickError};
use crate::model::coding::Blob;
use crate::model::freespace::FreeSpace;
use crate::model::grid::Discretization;
use crate::model::interneuron::{Guard, InterneuronOutputs, ReadSettings, Reading, Rectification};
use std::sync::Arc;
use std::time::Instant;
use tokio::sync::mpsc;

/// The discretizing layer's message: the plant's blob and the field around it.
#[derive(Debug)]
pub struct BlobActivity {
    /// What travels with the tick.
    pub data: super::TickData,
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

/// How the interneurons read the flows.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct InterneuronSettings {
    /// Rectification of the flows.
    pub rectification: Rectification,
    /// Divisive normalisation per blob neuron.
    pub normalise: bool,
}

/// The interneuron layer's state: its settings and the buffer patches are scattered into.
#[derive(Debug)]
pub struct Reader {
    settings: InterneuronSettings,
    sigma: Vec<f64>,
    generation: u64,
}

impl Reader {
    /// A reader with an empty buffer.
    pub fn new(settings: InterneuronSettings) -> Self {
        Reader {
            settings,
            sigma: Vec::new(),
            generation: 0,
        }
    }

    /// Stage 2 of a tick: the interneuron outputs around the plant.
    pub fn stage(&mut self, disc: &dyn Discretization, msg: BlobActivity) -> InterneuronActivity {
        let span = tracing::trace_span!(
            parent: &msg.data.span,
            "interneuron",
            session = %msg.data.session,
            seq = msg.data.seq,
            units = tracing::field::Empty
        );
        let _enter = span.enter();
        let t0 = Instant::now();
        let sigma: &[f64] = match &msg.values {
            FieldValues::Shared(all) => all,
            FieldValues::Patch(patch) => {
                if self.generation != msg.space.generation() || self.sigma.len() != msg.space.len()
                {
                    self.sigma.clear();
                    self.sigma.resize(msg.space.len(), 0.0);
                    self.generation = msg.space.generation();
                }
                for &(a, v) in patch {
                    self.sigma[a as usize] = v;
                }
                &self.sigma
            }
        };
        let mut outputs = InterneuronOutputs::default();
        outputs.read(
            &Reading {
                disc,
                space: &msg.space,
                sigma,
                blob: &msg.blob,
                state: &msg.state,
                target: &msg.target,
                sink: msg.sink,
            },
            &ReadSettings {
                rectification: self.settings.rectification,
                normalise: self.settings.normalise,
                guard: &msg.guard,
            },
        );
        let mut data = msg.data;
        data.timings_ns[1] = elapsed_ns(t0);
        span.record("units", outputs.units.len());
        InterneuronActivity { data, outputs }
    }
}

/// Handle to a session's interneuron actor.
#[derive(Debug, Clone)]
pub struct InterneuronHandle {
    tx: LayerTx<Routed<BlobActivity>>,
}

impl InterneuronHandle {
    /// Spawns the actor on `rt`, feeding `next`.
    pub fn spawn(
        rt: &tokio::runtime::Handle,
        disc: Arc<dyn Discretization>,
        settings: InterneuronSettings,
        capacity: usize,
        next: ControlHandle,
    ) -> Self {
        let (tx, rx) = LayerTx::channel(capacity, "interneuron");
        let actor = Interneuron {
            disc,
            reader: Reader::new(settings),
            next,
        };
        rt.spawn(actor.run(rx));
        InterneuronHandle { tx }
    }

    /// Sends (waits while the layer's queue is full). Fails when the actor is gone.
    pub async fn send(&self, msg: Routed<BlobActivity>) -> Result<(), TickError> {
        self.tx.send(msg).await
    }
}

struct Interneuron {
    disc: Arc<dyn Discretization>,
    reader: Reader,
    next: ControlHandle,
}

impl Interneuron {
    async fn run(mut self, mut rx: mpsc::Receiver<Routed<BlobActivity>>) {
        while let Some(Routed { msg, reply }) = rx.recv().await {
            let msg = self.reader.stage(self.disc.as_ref(), msg);
            if self.next.send(Routed { msg, reply }).await.is_err() {
                break;
            }
        }
        tracing::debug!("interneuron layer stopped");
    }
}
