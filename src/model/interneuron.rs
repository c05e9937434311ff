//! Interneurons (Eq. 5–8): one on each directed neighbour connection (i, j), reading the activity
//! flow `I_ij = w_ij (σ_i − σ_j)` with `w_ij = 1/|c_j − c_i|` (Eq. 6–7) and emitting `s_i I_ij`.
//!
//! Only the interneurons of the plant's blob matter for control (s_i = 0 elsewhere), so they are
//! evaluated there alone: a few dozen neurons, not the whole layer.

use super::coding::Blob;
use super::freespace::FreeSpace;
use super::grid::Discretization;

/// The output of one interneuron around the plant.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Interneuron {
    /// Discretizing neuron i (the connection's origin).
    pub from: u32,
    /// Discretizing neuron j.
    pub to: u32,
    /// Directed connection id (for the command connections).
    pub connection: u32,
    /// Activity flow I_ij (positive when activity flows from i to j, i.e. towards the target).
    pub flow: f64,
    /// Normalised coding activity of neuron i, `s_i / s`.
    pub weight: f64,
}

/// The interneuron layer's reading of one equilibrium at the plant.
#[derive(Debug, Clone, Default)]
pub struct InterneuronOutputs {
    /// One entry per connection leaving a blob neuron into free space.
    pub units: Vec<Interneuron>,
    /// Planned speed vector `d = Σ_i (s_i/s) d_i`, `d_i = Σ_j I_ij g_ij` (Eq. 5, 8).
    pub planned: Vec<f64>,
}

/// Whether interneurons pass negative flows (the paper is silent; READING-NOTES question 1).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Rectification {
    /// Pass I_ij as it is: with both directions' interneurons, d_i is a central difference.
    #[default]
    Signed,
    /// Pass only positive flows (max(I_ij, 0)): each interneuron reports flow in its own direction.
    Rectified,
}

impl InterneuronOutputs {
    /// Reads the flows around `blob` from `sigma` (active slots).
    pub fn compute(
        &mut self,
        disc: &dyn Discretization,
        space: &FreeSpace,
        sigma: &[f64],
        blob: &Blob,
        rect: Rectification,
    ) {
        let n = disc.dim();
        self.units.clear();
        self.planned.clear();
        self.planned.resize(n, 0.0);
        let total = blob.total();
        if total <= 0.0 {
            return;
        }
        let mut ci = vec![0.0; n];
        let mut cj = vec![0.0; n];
        for (&a, &s) in blob.slots.iter().zip(&blob.activity) {
            let i = space.neuron(a as usize);
            disc.centre(i, &mut ci);
            let sigma_i = sigma[a as usize];
            let weight = s / total;
            disc.for_each_connection(i, &mut |j, id| {
                let Some(b) = space.slot(j) else { return };
                disc.centre(j, &mut cj);
                let len = ci
                    .iter()
                    .zip(&cj)
                    .map(|(x, y)| (y - x).powi(2))
                    .sum::<f64>()
                    .sqrt();
                let mut flow = (sigma_i - sigma[b]) / len;
                if rect == Rectification::Rectified {
                    flow = flow.max(0.0);
                }
                for k in 0..n {
                    self.planned[k] += weight * flow * (cj[k] - ci[k]);
                }
                self.units.push(Interneuron {
                    from: i as u32,
                    to: j as u32,
                    connection: id as u32,
                    flow,
                    weight,
                });
            });
        }
    }
}
