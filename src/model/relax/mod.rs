//! Spreading activation: relaxing the discretizing layer to its equilibrium (Eq. 4).
//!
//! Every solver implements [`Relaxation`] and returns the same thing: the zero-mean (per connected
//! component) solution of `L σ = I` on the free space, to a stated relative residual
//! `‖I − Lσ‖₂ / ‖I‖₂`, with the iterations spent and the residual reached ([`SolveStats`]):
//!
//! - [`Recurrent`]: the paper's dynamics, the reference (number of sweeps grows with the grid);
//! - [`ConjugateGradient`]: plain CG, no set-up;
//! - [`Direct`]: a grounded sparse Cholesky factorization (faer, AMD ordering), made once per
//!   layout and reused every tick;
//! - [`Multigrid`]: CG preconditioned by an aggregation-AMG V-cycle built from the CSR graph,
//!   warm-started; for 3-D..6-D where a factor's fill explodes.
//!
//! [`auto_solver`] picks by size and dimension ([`auto_solver_name`] states the rule).
//!
//! **What is exploited, exactly.** Solvers cache per-layout work keyed on
//! [`FreeSpace::generation`] (a factor, a hierarchy), so the same solver object should be reused
//! tick after tick and only a new obstacle layout rebuilds it. The field is linear in I and only
//! the plant's part of I moves: the target's coarse code is kept while the target stays
//! ([`crate::model::field::ExternalFlow::update`] with no target), the direct solver's forward
//! substitution skips the parts of the elimination tree the two blobs do not reach, and the
//! iterative solvers start from the previous tick's field. Splitting σ into a cached target part
//! and a per-tick plant part (superposition) was considered and not done: with the residual
//! measured against ‖I‖ it leaves the per-tick work of every solver unchanged (one triangular
//! solve pair, or the same number of CG iterations, since the warm start's residual is the same
//! change of the plant's blob either way).

mod cg;
mod direct;
mod graph;
mod multigrid;
mod par;
pub mod problem;
mod recurrent;
pub mod screened;
mod stencil;

pub use cg::ConjugateGradient;
pub use direct::Direct;
pub use multigrid::{Multigrid, DEFAULT_COARSEST};
pub use recurrent::Recurrent;

use super::error::ModelError;
use super::freespace::FreeSpace;

/// Residual and iteration budget of a relaxation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RelaxOptions {
    /// Relative residual `‖I − Lσ‖₂ / ‖I‖₂` to reach.
    pub tolerance: f64,
    /// Iterations (sweeps for the recurrent dynamics) before giving up with
    /// [`ModelError::RelaxWork`].
    pub max_iterations: usize,
    /// Work of one solve, iterations × neurons (0 = no bound): an iterative solve that would
    /// go past it stops with [`ModelError::RelaxWork`].
    pub max_work: u64,
}

impl Default for RelaxOptions {
    fn default() -> Self {
        RelaxOptions {
            tolerance: 1e-8,
            max_iterations: 100_000,
            max_work: 0,
        }
    }
}

impl RelaxOptions {
    /// The iterations a solve on `n` neurons may take: `max_iterations`, and within
    /// `max_work` (at least one).
    pub fn iteration_cap(&self, n: usize) -> usize {
        if self.max_work == 0 {
            return self.max_iterations;
        }
        let by_work = (self.max_work / n.max(1) as u64).max(1);
        self.max_iterations
            .min(usize::try_from(by_work).unwrap_or(usize::MAX))
    }

    /// The error of an iterative solve on `n` neurons stopped at its cap
    /// ([`RelaxOptions::iteration_cap`]) after `iterations`: a budget used up
    /// ([`ModelError::RelaxWork`]), not a numerical failure.
    pub(crate) fn out_of_budget(
        &self,
        solver: &str,
        iterations: usize,
        residual: f64,
        n: usize,
    ) -> ModelError {
        ModelError::RelaxWork {
            solver: solver.into(),
            iterations,
            neurons: n,
            max_work: self.max_work,
            max_iterations: self.max_iterations,
            residual,
        }
    }

    /// The error of `solver` stopping at `residual` after `iterations`, short of the tolerance.
    pub(crate) fn not_converged(
        &self,
        solver: &str,
        iterations: usize,
        residual: f64,
    ) -> ModelError {
        ModelError::NotConverged {
            solver: solver.into(),
            iterations,
            residual,
            tolerance: self.tolerance,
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

impl SolveStats {
    /// What `solver` did: `iterations` spent, relative residual `residual` reached.
    pub fn new(solver: &'static str, iterations: usize, residual: f64) -> Self {
        SolveStats {
            solver,
            iterations,
            residual,
        }
    }
}

/// What a solver's set-up runs within: a question whether its result is still wanted (asked
/// between its steps: the levels of a hierarchy, the symbolic and the numeric factorization) and
/// a memory budget asked for the bytes of each large part before it is allocated (a factor's
/// values are asked for right after the symbolic analysis, which sizes them).
pub struct Setup<'a> {
    cancelled: &'a dyn Fn() -> bool,
    reserve: &'a dyn Fn(u64) -> Result<(), String>,
}

impl<'a> Setup<'a> {
    /// A set-up that stops when `cancelled()` says so and asks `reserve(bytes)` for its memory
    /// (an `Err` names what refused it).
    pub fn new(
        cancelled: &'a dyn Fn() -> bool,
        reserve: &'a dyn Fn(u64) -> Result<(), String>,
    ) -> Self {
        Setup { cancelled, reserve }
    }

    /// Stops with [`ModelError::Cancelled`] when the set-up is no longer wanted.
    pub fn check(&self) -> Result<(), ModelError> {
        if (self.cancelled)() {
            return Err(ModelError::Cancelled("solver set-up".into()));
        }
        Ok(())
    }

    /// Asks for `bytes` of `solver`'s set-up ([`ModelError::SetupMemory`] when refused), after
    /// checking that it is still wanted.
    pub fn reserve(&self, solver: &str, bytes: u64) -> Result<(), ModelError> {
        self.check()?;
        (self.reserve)(bytes).map_err(|why| ModelError::SetupMemory {
            solver: solver.into(),
            bytes,
            why,
        })
    }
}

/// A set-up with no budget that is always wanted.
pub fn unlimited<R>(f: impl FnOnce(&Setup<'_>) -> R) -> R {
    f(&Setup::new(&|| false, &|_| Ok(())))
}

/// Solves `(A + shift·I) x = b` exactly (a sparse Cholesky factor) for a small symmetric graph
/// Laplacian `A` given by its rows (`offsets`, `cols`, unit weights) and its diagonal `diag`,
/// which may exceed the row's degree (neighbours held fixed elsewhere). `A + shift·I` must be
/// positive definite: every component has a row whose diagonal exceeds its degree, or
/// `shift > 0`. The moving obstacles' window of a fleet ([`crate::model::fleet`]) is one such
/// system: entries come out to their own relative precision, as for the screened field.
pub(crate) fn solve_small(
    offsets: Vec<u32>,
    cols: Vec<u32>,
    diag: Vec<f64>,
    shift: f64,
    b: &[f64],
) -> Result<Vec<f64>, ModelError> {
    let weights = vec![1.0f32; cols.len()];
    let g = graph::WeightedGraph {
        offsets,
        cols,
        weights,
        diag,
    };
    // `within` grounds a node per component only without a shift: give it one, however small
    let factor = unlimited(|setup| {
        direct::GroundedCholesky::within(&g, shift.max(f64::MIN_POSITIVE), setup, "window")
    })?;
    let mut x = vec![0.0; b.len()];
    factor.solve(b, &mut x, &mut direct::CholScratch::default());
    Ok(x)
}

/// A way to relax spreading activation to its equilibrium.
///
/// A solver's per-layout work (a factor, a hierarchy) is immutable once made and shared:
/// [`share`](Self::share) gives another solver of the same kind and settings that holds the same
/// per-layout work (behind an `Arc`) and scratch of its own, so that every reader of one world
/// (the ticks, fields, learning runs, adaptation) solves with one prepared set-up.
pub trait Relaxation: Send {
    /// The solver's name (`recurrent`, `cg`, `direct`, `multigrid`, ...).
    fn name(&self) -> &'static str;

    /// Solves `L σ = rhs` on `space`. `rhs` must sum to zero on every component that it touches
    /// (see [`check_rhs`]); `sigma` holds a warm start on entry (zeros are fine) and the zero-mean
    /// equilibrium on exit. A zero right-hand side has the zero equilibrium; every other one goes
    /// to [`solve`](Self::solve) once [`prepare`](Self::prepare) has made the per-layout work.
    fn relax(
        &mut self,
        space: &FreeSpace,
        rhs: &[f64],
        sigma: &mut [f64],
        opts: &RelaxOptions,
    ) -> Result<SolveStats, ModelError> {
        self.relax_cancellable(space, rhs, sigma, opts, &|| false)
    }

    /// [`relax`](Self::relax) that stops with [`ModelError::Cancelled`] once `cancelled()` says
    /// so: iterative solvers ask it every few iterations, a set-up between its steps.
    fn relax_cancellable(
        &mut self,
        space: &FreeSpace,
        rhs: &[f64],
        sigma: &mut [f64],
        opts: &RelaxOptions,
        cancelled: &dyn Fn() -> bool,
    ) -> Result<SolveStats, ModelError> {
        let bnorm = check_rhs(space, rhs, sigma)?;
        if bnorm == 0.0 {
            sigma.fill(0.0);
            return Ok(SolveStats::new(self.name(), 0, 0.0));
        }
        self.prepare_within(space, &Setup::new(cancelled, &|_| Ok(())))?;
        self.solve(Solve {
            space,
            rhs,
            sigma,
            opts,
            bnorm,
            cancelled,
        })
    }

    /// Solves a checked system with a nonzero right-hand side, whose layout
    /// [`prepare`](Self::prepare) has just seen: only [`relax`](Self::relax) makes a [`Solve`].
    fn solve(&mut self, system: Solve<'_>) -> Result<SolveStats, ModelError>;

    /// Does the per-layout work (factorization, hierarchy) for `space` unless it is done for
    /// `space`'s generation. [`relax`](Self::relax) calls it before every solve; calling it ahead
    /// lets the set-up be timed apart. Solvers without such work do nothing.
    fn prepare(&mut self, space: &FreeSpace) -> Result<(), ModelError> {
        unlimited(|setup| self.prepare_within(space, setup))
    }

    /// [`prepare`](Self::prepare) within a memory budget and stopping when no longer wanted.
    fn prepare_within(&mut self, _space: &FreeSpace, _setup: &Setup<'_>) -> Result<(), ModelError> {
        Ok(())
    }

    /// True when the per-layout work for `space`'s generation is made (always, for a solver
    /// without any).
    fn is_prepared_for(&self, _space: &FreeSpace) -> bool {
        true
    }

    /// A solver of the same kind and settings holding the same per-layout work (shared, not
    /// copied) and scratch of its own.
    fn share(&self) -> Box<dyn Relaxation>;

    /// The identity of the per-layout work this solver holds (equal for solvers that share it;
    /// `None` before it is made, or for a solver without any).
    fn setup_id(&self) -> Option<usize> {
        None
    }

    /// A one-line description of the per-layout structure (factor size, levels), for reports.
    fn describe(&self) -> String {
        String::new()
    }

    /// Heap bytes the solver holds (factor, hierarchy, work vectors), for the memory figures.
    fn heap_bytes(&self) -> usize {
        0
    }
}

/// A checked system `L σ = rhs` for [`Relaxation::solve`], made only by
/// [`Relaxation::relax`] (the fields are private), so that a solver can rely on its checks and
/// on its layout being prepared.
pub struct Solve<'a> {
    /// The free space whose Laplacian L is.
    space: &'a FreeSpace,
    /// The right-hand side (sums to zero per component, not all zero).
    rhs: &'a [f64],
    /// Warm start on entry, the zero-mean equilibrium on exit.
    sigma: &'a mut [f64],
    /// Residual and budget.
    opts: &'a RelaxOptions,
    /// `‖rhs‖₂`.
    bnorm: f64,
    /// Whether the solve is still wanted.
    cancelled: &'a dyn Fn() -> bool,
}

impl std::fmt::Debug for Solve<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Solve")
            .field("neurons", &self.rhs.len())
            .field("bnorm", &self.bnorm)
            .finish_non_exhaustive()
    }
}

/// How often (in iterations) an iterative solver asks whether its solve is still wanted.
pub const CANCEL_EVERY: usize = 4;

impl<'a> Solve<'a> {
    /// The parts: space, right-hand side, solution, options and `‖rhs‖₂`.
    pub fn parts(
        self,
    ) -> (
        &'a FreeSpace,
        &'a [f64],
        &'a mut [f64],
        &'a RelaxOptions,
        f64,
    ) {
        (self.space, self.rhs, self.sigma, self.opts, self.bnorm)
    }

    /// The question whether the solve is still wanted (ask it every [`CANCEL_EVERY`]
    /// iterations; stop with [`ModelError::Cancelled`]).
    pub fn cancelled(&self) -> &'a dyn Fn() -> bool {
        self.cancelled
    }
}

/// [`ModelError::Cancelled`] for an iterative solve at `iteration` when it is no longer wanted.
pub(crate) fn stop_if_cancelled(
    cancelled: &dyn Fn() -> bool,
    solver: &str,
    iteration: usize,
) -> Result<(), ModelError> {
    if iteration % CANCEL_EVERY == 0 && cancelled() {
        return Err(ModelError::Cancelled(format!("{solver} relaxation")));
    }
    Ok(())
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
pub const SOLVER_NAMES: &[&str] = &["auto", "recurrent", "cg", "direct", "multigrid"];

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
        "direct" => Ok(Box::new(Direct::default())),
        "multigrid" => Ok(Box::new(Multigrid::default())),
        other => Err(ModelError::invalid(
            "solver",
            format!("unknown solver {other:?}; known: {SOLVER_NAMES:?}"),
        )),
    }
}

/// The name of the solver [`auto_solver`] picks for `active` free-space neurons in `dim`
/// dimensions.
///
/// The rule (measured on a 2-core machine, see docs/solvers.md): a sparse factorization
/// costs `O(n^{3/2})` to make and `O(n log n)` to apply on 2-D grids, `O(n²)` and `O(n^{4/3})` on
/// 3-D grids, and its fill explodes beyond; the per-tick solve with the factor beats multigrid
/// while the factor fits. So `direct` for 1-D and 2-D up to [`AUTO_DIRECT_2D`] active neurons,
/// 3-D up to [`AUTO_DIRECT_3D`], and any dimension up to [`AUTO_DIRECT_SMALL`]; `multigrid`
/// beyond.
pub fn auto_solver_name(active: usize, dim: usize) -> &'static str {
    let direct = match dim {
        0..=2 => active <= AUTO_DIRECT_2D,
        3 => active <= AUTO_DIRECT_3D,
        _ => active <= AUTO_DIRECT_SMALL,
    };
    if direct {
        "direct"
    } else {
        "multigrid"
    }
}

/// Largest 1-D/2-D free space `auto` factors (about 1500² cells).
pub const AUTO_DIRECT_2D: usize = 2_500_000;
/// Largest 3-D free space `auto` factors (about 40³ cells).
pub const AUTO_DIRECT_3D: usize = 64_000;
/// Largest free space of any dimension `auto` factors.
pub const AUTO_DIRECT_SMALL: usize = 4_000;

/// The fastest exact solver for this size and dimension (see [`auto_solver_name`]).
pub fn auto_solver(space: &FreeSpace, dim: usize) -> Box<dyn Relaxation> {
    match auto_solver_name(space.len(), dim) {
        "direct" => Box::new(Direct::default()),
        _ => Box::new(Multigrid::default()),
    }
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
                max_work: 0,
            };
            let mut a = vec![0.0; f.len()];
            let mut b = vec![0.0; f.len()];
            let sa = Recurrent::default().relax(&f, &rhs, &mut a, &opts).unwrap();
            let sb = ConjugateGradient::default()
                .relax(&f, &rhs, &mut b, &opts)
                .unwrap();
            assert!(sa.residual <= 1e-10 && sb.residual <= 1e-10);
            let (range, diff) = (range(&b), max_diff(&a, &b));
            assert!(diff < 1e-6 * range, "dim {dim}: diff {diff} range {range}");
            assert!(sa.iterations > 10 * sb.iterations);
        }
    }

    /// The largest entry of `v` minus its smallest.
    pub(crate) fn range(v: &[f64]) -> f64 {
        v.iter().cloned().fold(f64::MIN, f64::max) - v.iter().cloned().fold(f64::MAX, f64::min)
    }

    /// The largest difference between entries of `a` and `b`.
    pub(crate) fn max_diff(a: &[f64], b: &[f64]) -> f64 {
        a.iter()
            .zip(b)
            .map(|(x, y)| (x - y).abs())
            .fold(0.0, f64::max)
    }

    /// Property: on random obstacle maps in 1–6 dimensions every solver returns the same
    /// zero-mean equilibrium as the recurrent reference, at a 1e-10 residual.
    #[test]
    fn all_solvers_agree_in_1_to_6_dimensions() {
        let opts = RelaxOptions {
            tolerance: 1e-10,
            max_iterations: 3_000_000,
            max_work: 0,
        };
        let cases = [(1, 60), (2, 24), (3, 9), (4, 5), (5, 4), (6, 3)];
        for (dim, k) in cases {
            for seed in 0..2u64 {
                let (f, rhs) = random_problem(100 * dim as u64 + seed, dim, k);
                let mut reference = vec![0.0; f.len()];
                let st = Recurrent::default()
                    .relax(&f, &rhs, &mut reference, &opts)
                    .unwrap();
                assert!(st.residual <= 1e-10);
                let scale = range(&reference);
                let mut deep = Multigrid::default();
                deep.coarsest = 8;
                let mut solvers: Vec<Box<dyn Relaxation>> = vec![
                    Box::new(ConjugateGradient::default()),
                    Box::new(Direct::default()),
                    Box::new(Multigrid::default()),
                ];
                let check = |s: &mut dyn Relaxation| {
                    let mut x = vec![0.0; f.len()];
                    let st = s.relax(&f, &rhs, &mut x, &opts).unwrap();
                    assert!(st.residual <= 1e-10, "{} dim {dim}: {st:?}", s.name());
                    let true_res = relative_residual(&f, &rhs, &x);
                    assert!(
                        true_res <= 1e-10,
                        "{} dim {dim}: true residual {true_res}",
                        s.name()
                    );
                    let d = max_diff(&x, &reference);
                    assert!(
                        d < 1e-6 * scale,
                        "{} dim {dim} seed {seed}: diff {d} range {scale}",
                        s.name()
                    );
                    // zero mean per component
                    let mut sums = vec![0.0; f.component_count()];
                    for (a, v) in x.iter().enumerate() {
                        sums[f.component(a)] += v;
                    }
                    assert!(sums
                        .iter()
                        .all(|s| s.abs() < 1e-9 * scale.max(1e-300) * f.len() as f64));
                };
                for s in solvers.iter_mut() {
                    check(s.as_mut());
                }
                check(&mut deep);
                assert!(
                    deep.level_sizes(&f).len() > 2 || f.len() <= 8,
                    "dim {dim}: {:?}",
                    deep.level_sizes(&f)
                );
            }
        }
    }

    /// Property: a source and a sink in different components (no path) is refused by every solver.
    #[test]
    fn no_path_is_refused_by_every_solver() {
        for (seed, dim, k) in [
            (7, 1, 20),
            (8, 2, 12),
            (9, 3, 7),
            (10, 4, 5),
            (11, 5, 4),
            (12, 6, 4),
        ] {
            // random obstacles plus a wall across axis 0: the two sides are different components
            let l = Lattice::unit(dim, k).unwrap();
            let mut rng = Rng::new(seed);
            let mut c = vec![0usize; dim];
            let mask: Vec<bool> = (0..l.len())
                .map(|i| {
                    l.coords(i, &mut c);
                    c[0] != k / 2 && rng.uniform() > 0.1
                })
                .collect();
            let f = FreeSpace::new(&l, &mask).unwrap();
            let side = |a: usize| {
                let mut c = vec![0usize; dim];
                l.coords(f.neuron(a), &mut c);
                c[0] < k / 2
            };
            let a = (0..f.len()).find(|&a| side(a)).unwrap();
            let b = (0..f.len()).rev().find(|&b| !side(b)).unwrap();
            assert_ne!(f.component(a), f.component(b));
            let mut rhs = vec![0.0; f.len()];
            rhs[a] = 1.0;
            rhs[b] = -1.0;
            every_solver_refuses_across_components(&f, &rhs, dim);
        }
    }

    /// The per-layout work is redone only when the layout changes.
    #[test]
    fn factor_and_hierarchy_are_rebuilt_only_on_a_new_layout() {
        let (f, rhs) = random_problem(3, 2, 30);
        let (g, rhs2) = random_problem(4, 2, 30);
        let opts = RelaxOptions::default();
        let mut d = Direct::default();
        let mut m = Multigrid::default();
        let mut x = vec![0.0; f.len()];
        for _ in 0..3 {
            d.relax(&f, &rhs, &mut x, &opts).unwrap();
            m.relax(&f, &rhs, &mut x, &opts).unwrap();
        }
        assert_eq!((d.factorizations(), m.setups()), (1, 1));
        let mut y = vec![0.0; g.len()];
        d.relax(&g, &rhs2, &mut y, &opts).unwrap();
        m.relax(&g, &rhs2, &mut y, &opts).unwrap();
        assert_eq!((d.factorizations(), m.setups()), (2, 2));
        // a clone of a layout is the same layout
        let f2 = f.clone();
        d.relax(&f2, &rhs, &mut x, &opts).unwrap();
        assert_eq!(d.factorizations(), 3, "a different generation is rebuilt");
        assert!(d.heap_bytes() > 0 && m.heap_bytes() > 0);
    }

    /// The multigrid's finest-level variants (CSR graph, matrix-free stencil lexicographic, red-black
    /// on one and on two threads) return the same equilibrium, on a problem large enough for the
    /// kernels to be split over the threads.
    #[test]
    fn multigrid_fine_level_variants_agree() {
        let (f, rhs) = random_problem(21, 2, 420);
        assert!(f.len() > 2 * par::MIN_PARALLEL);
        let opts = RelaxOptions {
            tolerance: 1e-10,
            max_iterations: 500,
            max_work: 0,
        };
        let mut reference = vec![0.0; f.len()];
        Direct::default()
            .relax(&f, &rhs, &mut reference, &opts)
            .unwrap();
        let scale = range(&reference);
        for (matrix_free, red_black, threads) in [
            (false, false, 1),
            (true, false, 1),
            (true, true, 1),
            (true, true, 2),
        ] {
            let mut m = Multigrid::default();
            (m.matrix_free, m.red_black, m.threads) = (matrix_free, red_black, threads);
            let mut x = vec![0.0; f.len()];
            let st = m.relax(&f, &rhs, &mut x, &opts).unwrap();
            assert!(m.describe().contains("stencil") == matrix_free);
            let true_res = relative_residual(&f, &rhs, &x);
            assert!(true_res <= 1e-10, "{st:?} {true_res}");
            let d = max_diff(&x, &reference);
            assert!(
                d < 1e-6 * scale,
                "matrix_free {matrix_free} red_black {red_black} threads {threads}: {d} / {scale}"
            );
            // warm start from the solution: no iterations needed
            let st = m.relax(&f, &rhs, &mut x, &opts).unwrap();
            assert!(st.iterations <= 1, "{st:?}");
        }
    }

    /// A warm start from the previous tick's field saves multigrid iterations.
    #[test]
    fn multigrid_warm_start_helps() {
        let (f, rhs) = random_problem(11, 2, 40);
        let opts = RelaxOptions::default();
        let mut m = Multigrid::default();
        let mut x = vec![0.0; f.len()];
        let cold = m.relax(&f, &rhs, &mut x, &opts).unwrap();
        let mut rhs2 = rhs.clone();
        for v in rhs2.iter_mut() {
            *v *= 1.0 + 1e-4;
        }
        let warm = m.relax(&f, &rhs2, &mut x, &opts).unwrap();
        assert!(warm.iterations < cold.iterations, "{warm:?} vs {cold:?}");
    }

    #[test]
    fn unbalanced_rhs_is_refused() {
        let l = Lattice::unit(1, 6).unwrap();
        let mask = [true, true, false, true, true, true];
        let f = FreeSpace::new(&l, &mask).unwrap();
        every_solver_refuses_across_components(&f, &[1.0, 0.0, 0.0, -1.0, 0.0], 1);
    }

    /// Every solver refuses `rhs`, which does not sum to zero on some component of `f`.
    fn every_solver_refuses_across_components(f: &FreeSpace, rhs: &[f64], dim: usize) {
        for name in SOLVER_NAMES {
            let mut s = solver_by_name(name, f, dim).unwrap();
            let mut x = vec![0.0; f.len()];
            let e = s
                .relax(f, rhs, &mut x, &RelaxOptions::default())
                .unwrap_err();
            assert!(e.to_string().contains("component"), "{name}: {e}");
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
                    max_work: 0,
                },
            )
            .unwrap_err();
        assert!(
            matches!(e, ModelError::RelaxWork { iterations: 50, .. }),
            "{e:?}"
        );
    }

    #[test]
    fn the_work_bound_caps_the_iterations_by_the_neurons() {
        let (f, rhs) = random_problem(5, 2, 20);
        let n = f.len();
        let opts = RelaxOptions {
            tolerance: 1e-12,
            max_iterations: 1_000_000,
            max_work: 30 * n as u64,
        };
        assert_eq!(opts.iteration_cap(n), 30);
        let mut s = vec![0.0; n];
        let e = Recurrent::default()
            .relax(&f, &rhs, &mut s, &opts)
            .unwrap_err();
        assert!(
            matches!(e, ModelError::RelaxWork { iterations: 30, .. }),
            "{e:?}"
        );
        let mut s = vec![0.0; n];
        let e = ConjugateGradient::default()
            .relax(
                &f,
                &rhs,
                &mut s,
                &RelaxOptions {
                    max_work: 3 * n as u64,
                    ..opts
                },
            )
            .unwrap_err();
        assert!(
            matches!(e, ModelError::RelaxWork { iterations: 3, .. }),
            "{e:?}"
        );
    }
}
