//! The discretizing layer's state for one path-planning problem: start and target coded on the free
//! space, the external flow `I_i = s_i/s − t_i/t` (Sec. 3.1) and its equilibrium.
//!
//! **Sign convention** (READING-NOTES, "Sign convention"): the source (+) is at the plant and the sink
//! (−) at the target, as Sec. 2 states Eq. 4; the equilibrium is highest at the plant,
//! activity flows from the plant to the target, and the interneuron on connection (i, j) reads the
//! flow from i to j, `I_ij = w_ij (σ_i − σ_j)`, positive when j lies downstream, i.e. towards the
//! target. The planned speed `d_i = Σ_j I_ij g_ij` (Eq. 5) therefore points at the target.

use super::coding::{Blob, CoarseCoder};
use super::error::ModelError;
use super::freespace::FreeSpace;
use super::grid::Discretization;
use super::obstacles::Coverage;
use super::relax::{RelaxOptions, Relaxation, SolveStats};

/// Start and target coded on one free space, and the external flow between them.
#[derive(Debug, Clone, Default)]
pub struct ExternalFlow {
    /// The plant's blob {s_i}.
    pub start: Blob,
    /// The target's blob {t_i}.
    pub target: Blob,
    /// `I` over the active slots.
    pub rhs: Vec<f64>,
}

impl ExternalFlow {
    /// Codes `state` and `target` and builds I. Fails with [`ModelError::NoPath`] when they lie in
    /// different components of free space.
    pub fn build(
        disc: &dyn Discretization,
        space: &FreeSpace,
        coder: &CoarseCoder,
        state: &[f64],
        target: &[f64],
    ) -> Result<Self, ModelError> {
        let mut f = ExternalFlow::default();
        f.update(disc, space, coder, state, Some(target))?;
        Ok(f)
    }

    /// Re-codes the state (and the target when given), reusing buffers.
    pub fn update(
        &mut self,
        disc: &dyn Discretization,
        space: &FreeSpace,
        coder: &CoarseCoder,
        state: &[f64],
        target: Option<&[f64]>,
    ) -> Result<(), ModelError> {
        // the rhs is zero but at the blobs' slots of the last update: zero those (a tick then
        // costs the blobs, not a pass over every neuron), or size it anew for a new layout
        if self.rhs.len() == space.len() {
            for a in self.start.slots.iter().chain(&self.target.slots) {
                if let Some(x) = self.rhs.get_mut(*a as usize) {
                    *x = 0.0;
                }
            }
        } else {
            self.rhs.clear();
            self.rhs.resize(space.len(), 0.0);
        }
        if let Some(t) = target {
            coder.code(disc, space, "target", t, &mut self.target)?;
        }
        coder.code(disc, space, "state", state, &mut self.start)?;
        if self.start.component != self.target.component {
            return Err(ModelError::NoPath {
                start_what: "state".into(),
                start_component: self.start.component,
                target_component: self.target.component,
            });
        }
        let (s, t) = (self.start.total(), self.target.total());
        for (a, v) in self.start.slots.iter().zip(&self.start.activity) {
            self.rhs[*a as usize] += v / s;
        }
        for (a, v) in self.target.slots.iter().zip(&self.target.activity) {
            self.rhs[*a as usize] -= v / t;
        }
        Ok(())
    }
}

/// Which equilibrium the controller follows.
///
/// The equilibrium is linear in I, so the paper's field splits exactly into the plant's own part
/// and the target's part: `σ = L⁺(s/s) − L⁺(t/t)`. Near a wall the plant's own part pushes the
/// plant away from the wall (its Neumann image); this is the edge effect of the paper's Fig. 4, and
/// far from the target it outweighs the target's pull (which falls like 1/distance in 2-D), so on
/// large maps the plant can come to rest in open space short of the target.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FieldMode {
    /// The paper: `I = s/s − t/t`, relaxed again at every tick as the plant moves.
    #[default]
    Dipole,
    /// The target's part alone: `I = c − t/t` with the compensating source `c` spread uniformly
    /// over the target's component. Away from the target its field is superharmonic with zero
    /// normal derivative at the walls, so its only minimum is the target: no spurious rest points.
    /// Relaxed once per target and layout; a tick only reads the interneurons.
    Target,
    /// The target's home neuron as a unit sink with the uniform compensating source, read by the
    /// *descent* reading of the interneuron layer
    /// ([`InterneuronOutputs::compute_descent`](super::interneuron::InterneuronOutputs::compute_descent)):
    /// the plant is steered from its home neuron towards the flow-weighted blend of the lower
    /// neighbours, never across the corner of a silent cell, so it reaches the target from every
    /// start of its component without touching an inactive neuron's cell. Relaxed once per target
    /// and layout. The default for occupancy maps.
    Descent,
}

impl FieldMode {
    /// How the lattice covers obstacles for this field: the descent reading steers through
    /// partly covered cells along their centre lines, so it keeps them
    /// ([`Coverage::Connected`]); the blob readings need wholly free cells
    /// ([`Coverage::Prudent`]).
    pub fn coverage(self) -> Coverage {
        match self {
            FieldMode::Descent => Coverage::Connected,
            FieldMode::Dipole | FieldMode::Target => Coverage::Prudent,
        }
    }

    /// The name used on the wire and the command line.
    pub fn name(self) -> &'static str {
        match self {
            FieldMode::Dipole => "dipole",
            FieldMode::Target => "target",
            FieldMode::Descent => "descent",
        }
    }

    /// The mode called `name` ("dipole", "target" or "descent").
    pub fn from_name(name: &str) -> Option<Self> {
        match name {
            "dipole" => Some(FieldMode::Dipole),
            "target" => Some(FieldMode::Target),
            "descent" => Some(FieldMode::Descent),
            _ => None,
        }
    }
}

/// The right-hand side of [`FieldMode::Target`]: −t/t plus a uniform source on its component.
pub fn target_rhs(space: &FreeSpace, flow: &ExternalFlow) -> Vec<f64> {
    let mut rhs = vec![0.0; space.len()];
    let comp = flow.target.component;
    let size = space.component_sizes()[comp] as f64;
    for (a, r) in rhs.iter_mut().enumerate() {
        if space.component(a) == comp {
            *r = 1.0 / size;
        }
    }
    let t = flow.target.total();
    for (a, v) in flow.target.slots.iter().zip(&flow.target.activity) {
        rhs[*a as usize] -= v / t;
    }
    rhs
}

/// Relaxes `flow` with `solver` into `sigma` (warm start on entry).
pub fn equilibrium(
    solver: &mut dyn Relaxation,
    space: &FreeSpace,
    flow: &ExternalFlow,
    sigma: &mut Vec<f64>,
    opts: &RelaxOptions,
) -> Result<SolveStats, ModelError> {
    if sigma.len() != space.len() {
        sigma.clear();
        sigma.resize(space.len(), 0.0);
    }
    solver.relax(space, &flow.rhs, sigma, opts)
}

/// The equilibrium over all neurons, NaN at inactive ones (for pictures and the `GetField` RPC).
pub fn full_field(space: &FreeSpace, sigma: &[f64]) -> Vec<f64> {
    let mut out = vec![f64::NAN; space.neurons()];
    for (a, v) in sigma.iter().enumerate() {
        out[space.neuron(a)] = *v;
    }
    out
}

/// An equilibrium over a lattice's neurons, as it is pictured: neurons per axis (axis 0 fastest
/// in the other two), the activity per neuron (NaN at inactive neurons) and whether each neuron
/// is in free space.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct EquilibriumMap {
    /// Neurons per axis.
    pub cells: Vec<u32>,
    /// Equilibrium activity per neuron, NaN at inactive neurons.
    pub activity: Vec<f64>,
    /// Whether each neuron is in free space.
    pub active: Vec<bool>,
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::grid::Lattice;
    use crate::model::relax::ConjugateGradient;

    /// Updating in place, state after state (new targets, a refused state between), gives the
    /// flow a fresh build gives.
    #[test]
    fn an_updated_flow_equals_a_fresh_one() {
        let mut mask = vec![true; 64];
        mask[27] = false;
        let (l, space) = setup(&mask);
        let c = CoarseCoder::default();
        let mut f = ExternalFlow::build(&l, &space, &c, &[0.1, 0.1], &[0.9, 0.9]).unwrap();
        let steps: [(&[f64], Option<&[f64]>); 5] = [
            (&[0.2, 0.15], None),
            (&[0.5, 0.2], Some(&[0.1, 0.9])),
            (&[7.0, 0.2], None), // outside the box: refused
            (&[0.6, 0.3], None),
            (&[0.3, 0.8], Some(&[0.9, 0.1])),
        ];
        let mut target = vec![0.9, 0.9];
        for (q, t) in steps {
            if let Some(t) = t {
                target = t.to_vec();
            }
            if f.update(&l, &space, &c, q, t).is_err() {
                continue;
            }
            let fresh = ExternalFlow::build(&l, &space, &c, q, &target).unwrap();
            assert_eq!(f.rhs, fresh.rhs, "at {q:?}");
        }
    }

    fn setup(mask: &[bool]) -> (Lattice, FreeSpace) {
        let l = Lattice::new(&[0.0, 0.0], &[1.0, 1.0], &[8, 8], false).unwrap();
        let space = FreeSpace::new(&l, mask).unwrap();
        (l, space)
    }

    /// The external flow from `state` to `target` on the 8 × 8 square with `mask`.
    fn coded(
        mask: &[bool],
        state: &[f64],
        target: &[f64],
    ) -> (FreeSpace, Result<ExternalFlow, ModelError>) {
        let (l, space) = setup(mask);
        let f = ExternalFlow::build(&l, &space, &CoarseCoder::default(), state, target);
        (space, f)
    }

    #[test]
    fn the_external_flow_is_a_unit_source_at_the_plant_and_a_unit_sink_at_the_target() {
        let (_, f) = coded(&[true; 64], &[0.8, 0.8], &[0.2, 0.1]);
        let f = f.unwrap();
        let at = |slots: &[u32]| slots.iter().map(|&a| f.rhs[a as usize]).sum::<f64>();
        assert!((at(&f.start.slots) - 1.0).abs() < 1e-12);
        assert!((at(&f.target.slots) + 1.0).abs() < 1e-12);
        assert!(f.rhs.iter().sum::<f64>().abs() < 1e-12);
        assert!(f.start.slots.iter().all(|a| !f.target.slots.contains(a)));
    }

    #[test]
    fn the_equilibrium_solves_eq_4_and_falls_from_the_plant_to_the_target() {
        let (space, f) = coded(&[true; 64], &[0.8, 0.8], &[0.2, 0.1]);
        let f = f.unwrap();
        let mut sigma = vec![];
        let opts = RelaxOptions {
            tolerance: 1e-10,
            max_iterations: 10_000,
            max_work: 0,
        };
        equilibrium(
            &mut ConjugateGradient::default(),
            &space,
            &f,
            &mut sigma,
            &opts,
        )
        .unwrap();
        // Eq. 4 at rest: I_i + Σ_{k ∈ N_i ∩ F} (σ_k − σ_i) = 0 for every active neuron
        for a in 0..space.len() {
            let lap: f64 = space
                .neighbours(a)
                .iter()
                .map(|&k| sigma[k as usize] - sigma[a])
                .sum();
            assert!(
                (f.rhs[a] + lap).abs() < 1e-7,
                "neuron {a}: {}",
                f.rhs[a] + lap
            );
        }
        let mean = |slots: &[u32]| {
            slots.iter().map(|&a| sigma[a as usize]).sum::<f64>() / slots.len() as f64
        };
        assert!(mean(&f.start.slots) > mean(&f.target.slots));
        let full = full_field(&space, &sigma);
        assert_eq!(full.len(), 64);
        assert!(full.iter().all(|x| x.is_finite()));
    }

    #[test]
    fn start_and_target_in_different_components_have_no_path() {
        // a silent column x = 3 splits the 8 × 8 square in two
        let mask: Vec<bool> = (0..64).map(|i| i % 8 != 3).collect();
        let (_, e) = coded(&mask, &[0.1, 0.5], &[0.9, 0.5]);
        let e = e.unwrap_err();
        assert!(matches!(e, ModelError::NoPath { .. }), "{e}");
        let (_, ok) = coded(&mask, &[0.1, 0.5], &[0.2, 0.9]);
        assert!(ok.is_ok());
    }

    #[test]
    fn the_target_field_has_a_compensating_source_over_its_component_only() {
        let mask: Vec<bool> = (0..64).map(|i| i % 8 != 3).collect();
        let (space, f) = coded(&mask, &[0.9, 0.9], &[0.9, 0.1]);
        let f = f.unwrap();
        let rhs = target_rhs(&space, &f);
        assert!(rhs.iter().sum::<f64>().abs() < 1e-12);
        let comp = f.target.component;
        for (a, r) in rhs.iter().enumerate() {
            if space.component(a) != comp {
                assert_eq!(*r, 0.0);
            } else if !f.target.slots.contains(&(a as u32)) {
                assert!((r - 1.0 / space.component_sizes()[comp] as f64).abs() < 1e-15);
            }
        }
        for m in [FieldMode::Dipole, FieldMode::Target, FieldMode::Descent] {
            assert_eq!(FieldMode::from_name(m.name()), Some(m));
        }
        assert_eq!(FieldMode::from_name("Dipole"), None);
    }
}
