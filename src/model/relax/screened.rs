//! The screened equilibrium of the descent field: spreading activation with a leak,
//! `σ_i' = −λ σ_i + Σ_{k ∈ N_i ∩ F} (σ_k − σ_i) − δ_ik`, whose equilibrium `(L + λ) φ = δ_k`
//! (σ = −φ) has one sink, the target's neuron k, and no compensating source.
//!
//! **Why a leak.** Without one the Neumann system needs a source to balance the sink; spread
//! uniformly it turns the field into a drainage whose flow lines bend towards where most free
//! space lies, not towards the target (measured on the arena map: median path 1.13× the grid
//! optimum, single paths 1.6×). With a leak the field of a unit sink falls off like
//! `exp(−√λ r)`, and its logarithm approaches the free-space distance to the target (Varadhan's
//! formula, the "heat method" for geodesics): the descent reading, which only compares a neuron's
//! flows with each other (ratios of differences of φ), then steers along nearly shortest paths.
//! The minimum principle holds as before: `(deg_i + λ) φ_i = Σ_j φ_j` away from the sink, so
//! every other neuron has a neighbour with more activity.
//!
//! **Why a factorization.** φ spans hundreds of orders of magnitude over a large map, and the
//! reading needs each value to its own relative precision, not to a residual relative to the
//! largest. `L + λ` is a nonsingular M-matrix, and its Cholesky factor has non-positive
//! off-diagonal entries, so the forward and backward solves with the nonnegative `δ_k` add only
//! nonnegative terms: every entry of φ comes out with a small relative error, however small it
//! is. So the screened field is made with the sparse direct solver wherever that one is used
//! ([`super::auto_solver_name`]); elsewhere the descent field falls back to the uniform source.
//!
//! **The leak rate.** The larger the decay per neuron `t` (with `λ = 2 cosh t − 2`), the closer
//! the flow lines follow shortest paths (measured: median path over the grid optimum on the
//! 512² maze 1.15 at t = 0.05, 1.04 at 0.2, 1.00 at 0.8), until the field underflows beyond
//! `700 / t` neurons from the sink and the plant finds no lower neighbour there. So t is
//! [`DECAY_PER_NEURON`] halved as often as needed to keep `t · E ≤` [`MAX_DECAY`], with E the
//! sink's breadth-first eccentricity (an upper bound on the decay to its farthest neuron). The
//! factor is made once per layout and level (most targets of a map share a level), so a new
//! target usually costs a breadth-first pass and two triangular solves.

use super::direct::{CholScratch, GroundedCholesky};
use super::{Setup, SolveStats};
use crate::model::error::ModelError;
use crate::model::freespace::FreeSpace;
use std::sync::Arc;

/// Largest decay of the field per neuron on a free run, `ln(φ_i / φ_{i+1})`.
pub const DECAY_PER_NEURON: f64 = 0.8;

/// Largest decay, in natural-log units, from the sink to the farthest neuron of its component
/// (φ stays above about `1e-260`, far from underflow).
pub const MAX_DECAY: f64 = 600.0;

/// The screened solver: a Cholesky factor of `L + λ` per layout and decay level (shared with
/// the solvers [`Screened::share`] makes).
#[derive(Default)]
pub struct Screened {
    generation: u64,
    /// The decay level of the factor: the decay per neuron is `DECAY_PER_NEURON / 2^level`.
    level: u32,
    factor: Option<Arc<GroundedCholesky>>,
    scratch: CholScratch,
    lambda: f64,
    rhs: Vec<f64>,
    depth: Vec<u32>,
    factorizations: usize,
}

impl std::fmt::Debug for Screened {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Screened")
            .field("lambda", &self.lambda)
            .field("level", &self.level)
            .field("factored", &self.factor.is_some())
            .finish()
    }
}

/// The leak rate of decay level `level`: `λ = 2 cosh t − 2` for the decay per neuron
/// `t = DECAY_PER_NEURON / 2^level` (on a free run of neurons, `φ_{i+1} = e^{−t} φ_i`).
pub fn leak_rate(level: u32) -> f64 {
    let t = decay(level);
    2.0 * t.cosh() - 2.0
}

fn decay(level: u32) -> f64 {
    DECAY_PER_NEURON / f64::from(1u32 << level.min(30))
}

/// The decay level for a sink whose farthest neuron is `hops` connections away: the smallest
/// level whose decay over `hops` stays within [`MAX_DECAY`].
pub fn level_for(hops: usize) -> u32 {
    let mut level = 0;
    while level < 30 && decay(level) * hops as f64 > MAX_DECAY {
        level += 1;
    }
    level
}

impl Screened {
    /// Makes the factor of decay level 0 for `space` (the level of every sink within
    /// `MAX_DECAY / DECAY_PER_NEURON` connections of the rest of its component) unless a factor
    /// for this layout is made already.
    pub fn prepare(&mut self, space: &FreeSpace) -> Result<(), ModelError> {
        super::unlimited(|setup| self.prepare_within(space, setup))
    }

    /// [`Screened::prepare`] within a memory budget, stopping when no longer wanted.
    pub fn prepare_within(
        &mut self,
        space: &FreeSpace,
        setup: &Setup<'_>,
    ) -> Result<(), ModelError> {
        if !self.is_prepared_for(space) {
            self.factor_for(space, 0, setup)?;
        }
        Ok(())
    }

    /// True when a factor for `space`'s layout is made.
    pub fn is_prepared_for(&self, space: &FreeSpace) -> bool {
        self.factor.is_some() && self.generation == space.generation()
    }

    /// The identity of the factor (equal for solvers that share it; `None` before one is made).
    pub fn setup_id(&self) -> Option<usize> {
        self.factor.as_ref().map(|f| Arc::as_ptr(f) as usize)
    }

    /// A screened solver holding the same factor (shared) and scratch of its own.
    pub fn share(&self) -> Screened {
        Screened {
            generation: self.generation,
            level: self.level,
            factor: self.factor.clone(),
            lambda: self.lambda,
            ..Default::default()
        }
    }

    fn factor_for(
        &mut self,
        space: &FreeSpace,
        level: u32,
        setup: &Setup<'_>,
    ) -> Result<(), ModelError> {
        self.factor = None; // free the old factor before making the new one
        self.lambda = leak_rate(level);
        self.factor = Some(Arc::new(GroundedCholesky::within(
            space,
            self.lambda,
            setup,
            "screened",
        )?));
        self.generation = space.generation();
        self.level = level;
        self.factorizations += 1;
        Ok(())
    }

    /// The leak rate of the current factor (0 before the first one).
    pub fn lambda(&self) -> f64 {
        self.lambda
    }

    /// How many factorizations this solver has made.
    pub fn factorizations(&self) -> usize {
        self.factorizations
    }

    /// Connections from `sink` to the farthest neuron of its component (breadth first).
    fn eccentricity(&mut self, space: &FreeSpace, sink: usize) -> usize {
        self.depth.clear();
        self.depth.resize(space.len(), u32::MAX);
        let mut queue = std::collections::VecDeque::new();
        self.depth[sink] = 0;
        queue.push_back(sink);
        let mut ecc = 0;
        while let Some(a) = queue.pop_front() {
            let d = self.depth[a];
            ecc = ecc.max(d as usize);
            for &b in space.neighbours(a) {
                if self.depth[b as usize] == u32::MAX {
                    self.depth[b as usize] = d + 1;
                    queue.push_back(b as usize);
                }
            }
        }
        ecc
    }

    /// The field of a unit sink at slot `sink` on `space`, as σ = −φ / φ_sink (the sink at −1,
    /// every other neuron of its component above it and below zero, other components at 0).
    pub fn solve(
        &mut self,
        space: &FreeSpace,
        sink: usize,
        sigma: &mut Vec<f64>,
    ) -> Result<SolveStats, ModelError> {
        let level = level_for(self.eccentricity(space, sink));
        if !self.is_prepared_for(space) || self.level != level {
            super::unlimited(|setup| self.factor_for(space, level, setup))?;
        }
        let factor = self.factor.as_deref().expect("factored");
        self.rhs.clear();
        self.rhs.resize(space.len(), 0.0);
        self.rhs[sink] = 1.0;
        sigma.clear();
        sigma.resize(space.len(), 0.0);
        factor.solve(&self.rhs, sigma, &mut self.scratch);
        let top = sigma[sink];
        if !(top.is_finite() && top > 0.0) {
            return Err(ModelError::invalid(
                "screened field",
                format!("the sink's activity is {top}"),
            ));
        }
        // the residual of (L + λ) φ = δ, row by row relative to the row's own entry: the
        // precision the reading needs
        let comp = space.component(sink);
        let mut worst: f64 = 0.0;
        for a in (0..space.len()).filter(|&a| space.component(a) == comp) {
            let diag = space.degree(a) as f64 + self.lambda;
            let mut y = diag * sigma[a];
            for &b in space.neighbours(a) {
                y -= sigma[b as usize];
            }
            let r = (y - self.rhs[a]).abs() / diag;
            worst = worst.max(if sigma[a] > 0.0 {
                r / sigma[a]
            } else {
                f64::INFINITY
            });
        }
        for v in sigma.iter_mut() {
            *v = -*v / top;
        }
        Ok(SolveStats::new("screened", 1, worst))
    }

    /// Bytes held.
    pub fn heap_bytes(&self) -> usize {
        self.factor.as_ref().map_or(0, |f| f.heap_bytes())
            + self.scratch.heap_bytes()
            + 8 * self.rhs.capacity()
            + 4 * self.depth.capacity()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::grid::{Discretization, Lattice};

    #[test]
    fn the_screened_field_falls_away_from_the_sink_with_every_neuron() {
        let l = Lattice::unit(2, 40).unwrap();
        let mut mask = vec![true; l.len()];
        // a wall with a gap
        for y in 0..36 {
            mask[l.index(&[20, y])] = false;
        }
        let space = FreeSpace::new(&l, &mask).unwrap();
        let sink = space.slot(l.index(&[5, 5])).unwrap();
        let mut s = Screened::default();
        let mut sigma = Vec::new();
        let st = s.solve(&space, sink, &mut sigma).unwrap();
        assert!(st.residual < 1e-10, "{st:?}");
        assert_eq!(s.factorizations(), 1);
        assert_eq!(sigma[sink], -1.0);
        // every neuron but the sink has a strictly lower neighbour, far behind the wall too
        for a in 0..space.len() {
            if a == sink {
                continue;
            }
            let lower = space
                .neighbours(a)
                .iter()
                .any(|&b| sigma[b as usize] < sigma[a]);
            assert!(lower, "slot {a} has no lower neighbour");
            assert!(sigma[a] < 0.0);
        }
    }
}
