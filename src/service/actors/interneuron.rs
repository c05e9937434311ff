//! The interneuron layer's actor (Eq. 5–8): reads the activity flows `I_ij = w_ij (σ_i − σ_j)` on
//! the connections leaving the plant's blob, and the planned speed `d = Σ_i (s_i/s) Σ_j I_ij g_ij`.
//!
//! It gets only the blob's neurons and their neighbours' σ, never the whole field; it computes
//! exactly what [`InterneuronOutputs::compute`] computes from the whole field.

use super::control::{ControlHandle, InterneuronActivity};
use super::{elapsed_ns, PipelineClosed, TickMeta};
use crate::model::grid::{Discretization, Lattice};
use crate::model::interneuron::{Interneuron, InterneuronOutputs, Rectification};
use std::sync::Arc;
use std::time::Instant;
use tokio::sync::mpsc;

/// One neuron of the plant's blob.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BlobUnit {
    /// Discretizing neuron i.
    pub neuron: u32,
    /// Normalised coding activity `s_i / s`.
    pub weight: f64,
    /// Its equilibrium activity σ_i.
    pub sigma: f64,
}

/// The discretizing layer's message: the blob, and σ of every active neuron next to it.
#[derive(Debug)]
pub struct BlobActivity {
    /// What travels with the tick.
    pub meta: TickMeta,
    /// Blob neurons, in coding order.
    pub units: Vec<BlobUnit>,
    /// `(neuron, σ)` of the blob's neurons and their active neighbours, sorted by neuron.
    pub neighbours: Vec<(u32, f64)>,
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
        rectification: Rectification,
        capacity: usize,
        next: ControlHandle,
    ) -> Self {
        let (tx, mut rx) = mpsc::channel::<BlobActivity>(capacity);
        tokio::spawn(async move {
            let n = disc.dim();
            let (mut ci, mut cj) = (vec![0.0; n], vec![0.0; n]);
            while let Some(msg) = rx.recv().await {
                let span =
                    tracing::trace_span!("interneuron", session = %session, seq = msg.meta.seq);
                let _enter = span.enter();
                let t0 = Instant::now();
                let outputs = read_flows(disc.as_ref(), &msg, rectification, &mut ci, &mut cj);
                let mut meta = msg.meta;
                meta.timings_ns[1] = elapsed_ns(t0);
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

    /// Sends from a blocking thread (the discretizing actor). Fails when the actor is gone.
    pub fn blocking_send(&self, msg: BlobActivity) -> Result<(), PipelineClosed> {
        self.tx.blocking_send(msg).map_err(|_| PipelineClosed)
    }
}

/// The interneuron outputs around the blob from the local σ values.
pub fn read_flows(
    disc: &dyn Discretization,
    msg: &BlobActivity,
    rect: Rectification,
    ci: &mut [f64],
    cj: &mut [f64],
) -> InterneuronOutputs {
    let n = disc.dim();
    let mut out = InterneuronOutputs {
        units: Vec::with_capacity(msg.units.len() * disc.max_neighbours()),
        planned: vec![0.0; n],
    };
    for u in &msg.units {
        let i = u.neuron as usize;
        disc.centre(i, ci);
        disc.for_each_connection(i, &mut |j, id| {
            let Ok(k) = msg.neighbours.binary_search_by_key(&(j as u32), |p| p.0) else {
                return; // inactive neighbour: no interneuron in free space
            };
            disc.centre(j, cj);
            let len = ci
                .iter()
                .zip(cj.iter())
                .map(|(x, y)| (y - x).powi(2))
                .sum::<f64>()
                .sqrt();
            let mut flow = (u.sigma - msg.neighbours[k].1) / len;
            if rect == Rectification::Rectified {
                flow = flow.max(0.0);
            }
            for a in 0..n {
                out.planned[a] += u.weight * flow * (cj[a] - ci[a]);
            }
            out.units.push(Interneuron {
                from: i as u32,
                to: j as u32,
                connection: id as u32,
                flow,
                weight: u.weight,
            });
        });
    }
    out
}
