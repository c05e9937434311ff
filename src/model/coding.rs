//! Coarse coding (Sec. 3.1): spatially tuned, overlapping receptive fields.
//!
//! Neuron i responds to a point q with a truncated Gaussian of the distance measured in lattice
//! spacings per axis, `s_i = exp(−r²/2w²) − exp(−R²/2w²)` for `r ≤ R = cutoff·w`, 0 beyond. The
//! subtracted constant makes the response continuous at the cutoff, so fields and controls stay
//! continuous as the plant moves (the paper's smoothness argument), while a state touches only the
//! neurons within R (about 20 in 2-D with the defaults).

use super::error::{check_finite, ModelError};
use super::freespace::FreeSpace;
use super::grid::Discretization;

/// The receptive-field shape shared by all discretizing neurons.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CoarseCoder {
    width: f64,
    cutoff: f64,
}

/// Default receptive-field width, in lattice spacings.
pub const DEFAULT_WIDTH: f64 = 1.0;
/// Default cutoff, in widths.
pub const DEFAULT_CUTOFF: f64 = 2.5;

impl Default for CoarseCoder {
    fn default() -> Self {
        CoarseCoder {
            width: DEFAULT_WIDTH,
            cutoff: DEFAULT_CUTOFF,
        }
    }
}

/// The coarse code of a point restricted to free space: active slots and their activities.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Blob {
    /// Active slots (indices into the free space) of the coding neurons.
    pub slots: Vec<u32>,
    /// Their activities s_i (positive, unnormalised).
    pub activity: Vec<f64>,
    /// The connected component the point was coded in.
    pub component: usize,
}

impl Blob {
    /// Σ s_i.
    pub fn total(&self) -> f64 {
        self.activity.iter().sum()
    }
    /// Number of coding neurons.
    pub fn len(&self) -> usize {
        self.slots.len()
    }
    /// True when no neuron codes the point.
    pub fn is_empty(&self) -> bool {
        self.slots.is_empty()
    }
}

impl CoarseCoder {
    /// Receptive fields of `width` spacings truncated at `cutoff` widths.
    pub fn new(width: f64, cutoff: f64) -> Result<Self, ModelError> {
        if !(width.is_finite() && width > 0.0 && width <= 64.0) {
            return Err(ModelError::invalid(
                "receptive field width",
                format!("{width} (must be in (0, 64] lattice spacings)"),
            ));
        }
        if !(cutoff.is_finite() && (0.5..=8.0).contains(&cutoff)) {
            return Err(ModelError::invalid(
                "receptive field cutoff",
                format!("{cutoff} (must be in [0.5, 8] widths)"),
            ));
        }
        Ok(CoarseCoder { width, cutoff })
    }

    /// Width in lattice spacings.
    pub fn width(&self) -> f64 {
        self.width
    }

    /// Support radius in lattice spacings.
    pub fn radius(&self) -> f64 {
        self.width * self.cutoff
    }

    /// The most neurons one coding visits on a lattice of `cells` per axis: the box around the
    /// support, `2⌈radius⌉ + 1` neurons along each axis or the whole axis (saturating).
    pub fn support_neurons(&self, cells: &[usize]) -> u64 {
        let span = 2.0 * self.radius().ceil() + 1.0;
        cells.iter().fold(1u64, |acc, &k| {
            let along = if span >= k as f64 {
                k as u64
            } else {
                span as u64
            };
            acc.saturating_mul(along)
        })
    }

    /// The response of a neuron at scaled squared distance `r2` (spacings²).
    pub fn response(&self, r2: f64) -> f64 {
        let w2 = 2.0 * self.width * self.width;
        let r_max2 = self.radius() * self.radius();
        if r2 > r_max2 {
            0.0
        } else {
            ((-r2 / w2).exp() - (-r_max2 / w2).exp()).max(0.0)
        }
    }

    /// Responses of all neurons (active or not) to `q`: (neuron, s_i) with s_i > 0.
    pub fn code_all(&self, disc: &dyn Discretization, q: &[f64], out: &mut Vec<(usize, f64)>) {
        let mut near = Vec::new();
        disc.near(q, self.radius(), &mut near);
        let h = disc.spacing();
        let mut c = vec![0.0; disc.dim()];
        out.clear();
        for i in near {
            disc.centre(i, &mut c);
            let r2: f64 = (0..c.len()).map(|a| ((c[a] - q[a]) / h[a]).powi(2)).sum();
            let s = self.response(r2);
            if s > 0.0 {
                out.push((i, s));
            }
        }
    }

    /// Codes `q` on the free space: the responses of the active neurons that are connected to the
    /// most responsive active neuron *within the receptive-field support* (a flood fill over
    /// neighbour connections inside the ball). So source and sink of the external flow always
    /// balance on one component, and a neuron behind a thin wall, whose flow has nothing to do
    /// with the plant's side, does not steer the plant into the wall. `what` names the point in
    /// errors.
    pub fn code(
        &self,
        disc: &dyn Discretization,
        space: &FreeSpace,
        what: &str,
        q: &[f64],
        out: &mut Blob,
    ) -> Result<(), ModelError> {
        check_finite(what, q)?;
        disc.check_point(what, q)?;
        let mut all = Vec::new();
        self.code_all(disc, q, &mut all);
        out.slots.clear();
        out.activity.clear();
        let best = all
            .iter()
            .filter_map(|&(i, s)| space.slot(i).map(|a| (a, s)))
            .max_by(|x, y| x.1.total_cmp(&y.1));
        let Some((best_slot, _)) = best else {
            return Err(ModelError::InObstacle {
                what: format!("{what} (its receptive field touches no free-space neuron)"),
                point: q.to_vec(),
            });
        };
        let comp = space.component(best_slot);
        // flood fill from the best neuron through active candidates
        let cand: Vec<(usize, f64)> = all
            .iter()
            .filter_map(|&(i, s)| space.slot(i).map(|a| (a, s)))
            .collect();
        let mut taken = vec![false; cand.len()];
        // candidate index by slot: the fill is linear in the blob, not quadratic (a wide
        // receptive field holds 10^5 neurons)
        let index: std::collections::HashMap<usize, usize> =
            cand.iter().enumerate().map(|(k, c)| (c.0, k)).collect();
        let pos = |a: usize| index.get(&a).copied();
        let mut stack = vec![best_slot];
        if let Some(p) = pos(best_slot) {
            taken[p] = true;
        }
        while let Some(a) = stack.pop() {
            for &b in space.neighbours(a) {
                if let Some(p) = pos(b as usize) {
                    if !taken[p] {
                        taken[p] = true;
                        stack.push(b as usize);
                    }
                }
            }
        }
        for (k, &(a, s)) in cand.iter().enumerate() {
            if taken[k] {
                out.slots.push(a as u32);
                out.activity.push(s);
            }
        }
        out.component = comp;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::grid::Lattice;

    #[test]
    fn blob_is_local_and_centred() {
        let l = Lattice::unit(2, 20).unwrap();
        let f = FreeSpace::all(&l).unwrap();
        let coder = CoarseCoder::default();
        let mut b = Blob::default();
        let q = [0.52, 0.31];
        coder.code(&l, &f, "state", &q, &mut b).unwrap();
        assert!(b.len() > 10 && b.len() < 40, "{}", b.len());
        // the activity-weighted centre is close to q (coarse coding recovers the state)
        let mut m = [0.0; 2];
        for (a, s) in b.slots.iter().zip(&b.activity) {
            let c = l.centre_vec(f.neuron(*a as usize));
            m[0] += s * c[0];
            m[1] += s * c[1];
        }
        let t = b.total();
        assert!((m[0] / t - q[0]).abs() < 0.01 && (m[1] / t - q[1]).abs() < 0.01);
        assert_eq!(coder.response(coder.radius().powi(2)), 0.0);
    }

    #[test]
    fn bad_widths_are_refused() {
        assert!(CoarseCoder::new(0.0, 2.0).is_err());
        assert!(CoarseCoder::new(-1.0, 2.0).is_err());
        assert!(CoarseCoder::new(f64::NAN, 2.0).is_err());
        assert!(CoarseCoder::new(1.0, 0.0).is_err());
    }

    #[test]
    fn blob_keeps_one_component() {
        let l = Lattice::unit(1, 10).unwrap();
        let mut mask = vec![true; 10];
        mask[5] = false;
        let f = FreeSpace::new(&l, &mask).unwrap();
        let mut b = Blob::default();
        CoarseCoder::default()
            .code(&l, &f, "state", &[0.42], &mut b)
            .unwrap();
        assert!(b
            .slots
            .iter()
            .all(|a| f.component(*a as usize) == b.component));
        assert!(b.slots.iter().all(|a| f.neuron(*a as usize) < 5));
    }
}
