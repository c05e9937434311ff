//! Spreading activation: relaxing the discretizing layer to its equilibrium (Eq. 4).
//!
//! Every solver implements [`Relaxation`] and returns the same thing: the zero-mean (per connected
//! component) solution of `L σ = I` on the free space, to a stated relative residual
//! `‖I − Lσ‖₂ / ‖I‖₂`. [`Recurrent`] is the paper's dynamics, the reference; [`ConjugateGradient`] is
//! an exact Krylov solver for small grids. Solvers may cache per-layout work keyed on
//! [`FreeSpace::generation`], so the same solver object should be reused tick after tick.

mod cg;
mod recurrent;

pub use cg::ConjugateGradient;
pub use recurrent::Recurrent;

use super::error::ModelError;
use super::freespace::FreeSpace;

/// Residual and iteration budget of a relaxation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RelaxOptions {
    /// Relative residual `‖I − Lσ‖₂ / ‖I‖₂` to reach.
    pub tolerance: f64,
    /// Iterations (sweeps for the recurrent dynamics) before giving up with
    /// [`ModelError::NotConverged`].
    pub max_iterations: usize,
}

impl Default for RelaxOptions {
    fn default() -> Self {
        RelaxOptions {
            tolerance: 1e-8,
            max_iterations: 100_000,
        }
    }
}

/// What a solve did.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SolveStats {
    /// Solver name.
    pub solver: &'static str,
    /// Iterations (or sweeps) spent.
    pub iterations: usize,
    /// Relative residual reached.
    pub residual: f64,
}

/// A way to relax spreading activation to its equilibrium.
pub trait Relaxation: Send {
    /// The solver's name (`recurrent`, `cg`, `direct`, `multigrid`, ...).
    fn name(&self) -> &'static str;

    /// Solves `L σ = rhs` on `space`. `rhs` must sum to zero on every component that it touches
    /// (see [`check_rhs`]); `sigma` holds a warm start on entry (zeros are fine) and the zero-mean
    /// equilibrium on exit.
    fn relax(
        &mut self,
        space: &FreeSpace,
        rhs: &[f64],
        sigma: &mut [f64],
        opts: &RelaxOptions,
    ) -> Result<SolveStats, ModelError>;
}

/// Checks lengths and that `rhs` sums to zero on every component (else there is no equilibrium:
/// the field would drift without bound). Returns `‖rhs‖₂`.
pub fn check_rhs(space: &FreeSpace, rhs: &[f64], sigma: &[f64]) -> Result<f64, ModelError> {
    for (what, v) in [("right-hand side", rhs), ("sigma", sigma)] {
        if v.len() != space.len() {
            return Err(ModelError::Dimension {
                what: what.into(),
                expected: space.len(),
                got: v.len(),
            });
        }
    }
    super::error::check_finite("right-hand side", rhs)?;
    let mut sums = vec![0.0; space.component_count()];
    let mut mags = vec![0.0; space.component_count()];
    for (a, r) in rhs.iter().enumerate() {
        sums[space.component(a)] += r;
        mags[space.component(a)] += r.abs();
    }
    if let Some(c) = (0..sums.len()).find(|&c| sums[c].abs() > 1e-9 * mags[c].max(1e-300)) {
        return Err(ModelError::invalid(
            "right-hand side",
            format!(
                "sums to {:e} on component {c}: source and sink are not in one component",
                sums[c]
            ),
        ));
    }
    Ok(rhs.iter().map(|r| r * r).sum::<f64>().sqrt())
}

/// Relative residual `‖rhs − Lσ‖₂ / ‖rhs‖₂` (absolute when `rhs` is zero).
pub fn relative_residual(space: &FreeSpace, rhs: &[f64], sigma: &[f64]) -> f64 {
    let mut y = vec![0.0; rhs.len()];
    space.laplacian_apply(sigma, &mut y);
    let r: f64 = rhs
        .iter()
        .zip(&y)
        .map(|(b, l)| (b - l).powi(2))
        .sum::<f64>()
        .sqrt();
    let b: f64 = rhs.iter().map(|x| x * x).sum::<f64>().sqrt();
    if b > 0.0 {
        r / b
    } else {
        r
    }
}

/// The names [`solver_by_name`] knows.
pub const SOLVER_NAMES: &[&str] = &["auto", "recurrent", "cg"];

/// A solver by name; `auto` picks by the free space's size and dimension.
pub fn solver_by_name(
    name: &str,
    space: &FreeSpace,
    dim: usize,
) -> Result<Box<dyn Relaxation>, ModelError> {
    match name {
        "auto" => Ok(auto_solver(space, dim)),
        "recurrent" => Ok(Box::new(Recurrent::default())),
        "cg" => Ok(Box::new(ConjugateGradient::default())),
        other => Err(ModelError::invalid(
            "solver",
            format!("unknown solver {other:?}; known: {SOLVER_NAMES:?}"),
        )),
    }
}

/// The fastest exact solver available for this size.
pub fn auto_solver(_space: &FreeSpace, _dim: usize) -> Box<dyn Relaxation> {
    Box::new(ConjugateGradient::default())
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::model::grid::{Discretization, Lattice};
    use crate::model::rng::Rng;

    /// A random obstacle layout and a valid dipole right-hand side on its largest component.
    pub(crate) fn random_problem(seed: u64, dim: usize, k: usize) -> (FreeSpace, Vec<f64>) {
        let l = Lattice::unit(dim, k).unwrap();
        let mut rng = Rng::new(seed);
        let mask: Vec<bool> = (0..l.len()).map(|_| rng.uniform() > 0.2).collect();
        let f = FreeSpace::new(&l, &mask).unwrap();
        let big = (0..f.component_count())
            .max_by_key(|&c| f.component_sizes()[c])
            .unwrap();
        let members: Vec<usize> = (0..f.len()).filter(|&a| f.component(a) == big).collect();
        let mut rhs = vec![0.0; f.len()];
        let s = members[rng.below(members.len())];
        let mut t = s;
        while t == s {
            t = members[rng.below(members.len())];
        }
        rhs[s] += 1.0;
        rhs[t] -= 1.0;
        (f, rhs)
    }

    #[test]
    fn recurrent_and_cg_agree() {
        for (seed, dim, k) in [(1, 1, 30), (2, 2, 12), (3, 3, 6)] {
            let (f, rhs) = random_problem(seed, dim, k);
            let opts = RelaxOptions {
                tolerance: 1e-10,
                max_iterations: 2_000_000,
            };
            let mut a = vec![0.0; f.len()];
            let mut b = vec![0.0; f.len()];
            let sa = Recurrent::default().relax(&f, &rhs, &mut a, &opts).unwrap();
            let sb = ConjugateGradient::default()
                .relax(&f, &rhs, &mut b, &opts)
                .unwrap();
            assert!(sa.residual <= 1e-10 && sb.residual <= 1e-10);
            let range = b.iter().cloned().fold(f64::MIN, f64::max)
                - b.iter().cloned().fold(f64::MAX, f64::min);
            let diff = a
                .iter()
                .zip(&b)
                .map(|(x, y)| (x - y).abs())
                .fold(0.0, f64::max);
            assert!(diff < 1e-6 * range, "dim {dim}: diff {diff} range {range}");
            assert!(sa.iterations > 10 * sb.iterations);
        }
    }

    #[test]
    fn unbalanced_rhs_is_refused() {
        let l = Lattice::unit(1, 6).unwrap();
        let mask = [true, true, false, true, true, true];
        let f = FreeSpace::new(&l, &mask).unwrap();
        let rhs = [1.0, 0.0, 0.0, -1.0, 0.0];
        let mut s = vec![0.0; 5];
        for solver in [
            &mut Recurrent::default() as &mut dyn Relaxation,
            &mut ConjugateGradient::default(),
        ] {
            let e = solver
                .relax(&f, &rhs, &mut s, &RelaxOptions::default())
                .unwrap_err();
            assert!(e.to_string().contains("component"), "{e}");
        }
    }

    #[test]
    fn budget_is_enforced() {
        let (f, rhs) = random_problem(5, 2, 20);
        let mut s = vec![0.0; f.len()];
        let e = Recurrent::default()
            .relax(
                &f,
                &rhs,
                &mut s,
                &RelaxOptions {
                    tolerance: 1e-12,
                    max_iterations: 50,
                },
            )
            .unwrap_err();
        assert!(matches!(e, ModelError::NotConverged { .. }));
    }
}
