//! `direct`: a sparse Cholesky factorization of the free-space Laplacian, made once per layout
//! ([`FreeSpace::generation`]) and reused at every tick; only the right-hand side moves with the
//! plant.
//!
//! **The singular Neumann system.** `L` has one constant null vector per connected component, so
//! it has no Cholesky factor. One node per component is *grounded* (its value fixed at 0, its row
//! and column removed); what is left is symmetric positive definite (each remaining block is an
//! irreducibly diagonally dominant M-matrix) and is factored as `P Lᵣ Pᵀ = C Cᵀ` by faer's sparse
//! Cholesky (supernodal or simplicial, as faer judges) with its approximate-minimum-degree
//! fill-reducing ordering `P`. Because a valid right-hand side sums to zero on each component,
//! the grounded node's own equation is implied by the others, so the reduced solution padded with
//! zeros solves the full system; a shift to zero mean per component then gives the representative
//! every solver returns. The residual is measured, and one or two steps of iterative refinement
//! are taken if rounding ever leaves it above the tolerance.

use super::graph::{components, residual, Laplacian};
use super::{Relaxation, Setup, Solve, SolveStats};
use crate::model::error::ModelError;
use crate::model::freespace::FreeSpace;
use faer::dyn_stack::{MemBuffer, MemStack};
use faer::linalg::cholesky::llt::factor::LltParams;
use faer::sparse::linalg::cholesky::{
    factorize_symbolic_cholesky, LltRef, SymbolicCholesky, SymmetricOrdering,
};
use faer::sparse::{SparseColMatRef, SymbolicSparseColMatRef};
use faer::{Conj, MatMut, Par, Side, Spec};
use std::sync::Arc;

const GROUNDED: u32 = u32::MAX;

/// A grounded sparse Cholesky factorization of a graph Laplacian (any [`Laplacian`]): solves
/// `A x = b` for `b` summing to zero per component, `x` zero at the grounded nodes.
pub(crate) struct GroundedCholesky {
    n: usize,
    /// Reduced index of each node, or `GROUNDED`.
    reduced: Vec<u32>,
    /// Node at each position of the factor's (fill-reducing) order.
    order: Vec<u32>,
    m: usize,
    symbolic: SymbolicCholesky<u32>,
    values: Vec<f64>,
}

/// The scratch of solves with a [`GroundedCholesky`] (one per solver that shares the factor).
#[derive(Default)]
pub(crate) struct CholScratch {
    x: Vec<f64>,
    buf: Option<MemBuffer>,
}

impl std::fmt::Debug for CholScratch {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("CholScratch")
            .field("x", &self.x.len())
            .finish_non_exhaustive()
    }
}

impl CholScratch {
    /// Bytes held.
    pub fn heap_bytes(&self) -> usize {
        8 * self.x.capacity() + self.buf.as_ref().map_or(0, |_| 4096)
    }
}

impl std::fmt::Debug for GroundedCholesky {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("GroundedCholesky")
            .field("n", &self.n)
            .field("m", &self.m)
            .field("factor_nnz", &self.values.len())
            .finish()
    }
}

impl GroundedCholesky {
    /// Factors `a + shift·I` (with a positive shift the matrix is positive definite and no node
    /// is grounded; with none, the first node of each component is) within `setup`: the factor's values, indices and scratch are asked
    /// for (as `solver`'s) right after the symbolic analysis sizes them, before the numeric
    /// factorization allocates or computes anything, and the set-up is asked whether it is still
    /// wanted between the steps.
    pub fn within<A: Laplacian>(
        a: &A,
        shift: f64,
        setup: &Setup<'_>,
        solver: &str,
    ) -> Result<Self, ModelError> {
        setup.check()?;
        let n = a.n();
        let (comp, count) = components(a);
        // a positive shift: every node is in the reduced system
        let mut seen = vec![shift > 0.0; count];
        let mut reduced = vec![GROUNDED; n];
        let mut m = 0u32;
        for i in 0..n {
            let c = comp[i] as usize;
            if seen[c] {
                reduced[i] = m;
                m += 1;
            } else {
                seen[c] = true;
            }
        }
        let m = m as usize;
        // lower triangle, column by column (rows sorted ascending, diagonal first)
        let mut col_ptr = Vec::with_capacity(m + 1);
        let mut row_idx: Vec<u32> = Vec::with_capacity(m + a.nnz() / 2);
        let mut vals: Vec<f64> = Vec::with_capacity(m + a.nnz() / 2);
        col_ptr.push(0u32);
        let mut col: Vec<(u32, f64)> = Vec::new();
        for i in 0..n {
            let ri = reduced[i];
            if ri == GROUNDED {
                continue;
            }
            col.clear();
            a.for_each(i, |j, w| {
                let rj = reduced[j];
                if rj != GROUNDED && rj > ri {
                    col.push((rj, -w));
                }
            });
            col.sort_unstable_by_key(|e| e.0);
            row_idx.push(ri);
            vals.push(a.diag(i) + shift);
            for &(r, v) in &col {
                row_idx.push(r);
                vals.push(v);
            }
            if row_idx.len() > u32::MAX as usize / 2 {
                return Err(ModelError::invalid("direct solver", "matrix too large"));
            }
            col_ptr.push(row_idx.len() as u32);
        }
        let too_big = |e: faer::sparse::FaerError| {
            ModelError::invalid("direct solver", format!("factorization failed: {e:?}"))
        };
        let sym = SymbolicSparseColMatRef::new_checked(m, m, &col_ptr, None, &row_idx);
        let symbolic = factorize_symbolic_cholesky(
            sym,
            Side::Lower,
            SymmetricOrdering::Amd,
            Default::default(),
        )
        .map_err(too_big)?;
        let par = Par::Seq;
        let params: Spec<LltParams, f64> = Default::default();
        let numeric_scratch = symbolic
            .factorize_numeric_llt_scratch::<f64>(par, params)
            .size_bytes();
        let symbolic_bytes = 4 * (col_ptr.len() + row_idx.len()) as u64 + 8 * vals.len() as u64;
        setup.reserve(
            solver,
            8 * symbolic.len_val() as u64 + numeric_scratch as u64 + symbolic_bytes + 12 * n as u64,
        )?;
        let mut values = Vec::new();
        values
            .try_reserve_exact(symbolic.len_val())
            .map_err(|_| ModelError::invalid("direct solver", "out of memory for the factor"))?;
        values.resize(symbolic.len_val(), 0.0);
        let mat = SparseColMatRef::new(sym, &vals);
        let mut fbuf =
            MemBuffer::try_new(symbolic.factorize_numeric_llt_scratch::<f64>(par, params))
                .map_err(|_| {
                    ModelError::invalid("direct solver", "out of memory for the scratch")
                })?;
        symbolic
            .factorize_numeric_llt(
                &mut values,
                mat,
                Side::Lower,
                Default::default(),
                par,
                MemStack::new(&mut fbuf),
                params,
            )
            .map_err(|e| {
                ModelError::invalid(
                    "direct solver",
                    format!("the grounded Laplacian is not positive definite: {e:?}"),
                )
            })?;
        drop(fbuf);
        let mut node_of_reduced = vec![0u32; m];
        for (i, &r) in reduced.iter().enumerate() {
            if r != GROUNDED {
                node_of_reduced[r as usize] = i as u32;
            }
        }
        let order = match symbolic.perm() {
            Some(p) => p
                .arrays()
                .0
                .iter()
                .map(|&f| node_of_reduced[f as usize])
                .collect(),
            None => node_of_reduced,
        };
        Ok(GroundedCholesky {
            n,
            reduced,
            order,
            m,
            symbolic,
            values,
        })
    }

    /// True when faer chose a supernodal factor (then [`solve`](Self::solve) uses its own loops).
    pub fn is_supernodal(&self) -> bool {
        matches!(
            self.symbolic.raw(),
            faer::sparse::linalg::cholesky::SymbolicCholeskyRaw::Supernodal(_)
        )
    }

    /// Nonzeros of the Cholesky factor.
    pub fn factor_nnz(&self) -> usize {
        self.values.len()
    }

    /// `x = A⁺ b` up to a constant per component (zero at the grounded nodes).
    ///
    /// With a supernodal factor the two triangular solves are done here, supernode by supernode,
    /// in plain loops (faster than a general dense kernel on the many small supernodes of a grid
    /// Laplacian), and the forward solve skips every supernode whose part of the right-hand side
    /// is still zero: the external flow is two small blobs, so most of the elimination tree
    /// below the separators is never touched on the way down.
    pub fn solve(&self, b: &[f64], x: &mut [f64], scratch: &mut CholScratch) {
        debug_assert_eq!(b.len(), self.n);
        scratch.x.resize(self.m, 0.0);
        let faer::sparse::linalg::cholesky::SymbolicCholeskyRaw::Supernodal(sym) =
            self.symbolic.raw()
        else {
            return self.solve_faer(b, x, scratch);
        };
        let xp = &mut scratch.x;
        for (v, &i) in xp.iter_mut().zip(&self.order) {
            *v = b[i as usize];
        }
        let llt = faer::sparse::linalg::cholesky::supernodal::SupernodalLltRef::<u32, f64>::new(
            sym,
            &self.values,
        );
        let ns = sym.n_supernodes();
        // forward: C y = b
        for s in 0..ns {
            let sn = llt.supernode(s);
            let start = sn.start();
            let pattern = sn.pattern();
            let val = sn.val();
            let nc = val.ncols();
            if xp[start..start + nc].iter().all(|&v| v == 0.0) {
                continue;
            }
            for j in 0..nc {
                let col = val
                    .col(j)
                    .try_as_col_major()
                    .expect("column-major")
                    .as_slice();
                let xj = xp[start + j] / col[j];
                xp[start + j] = xj;
                if xj == 0.0 {
                    continue;
                }
                for i in j + 1..nc {
                    xp[start + i] -= col[i] * xj;
                }
                for (&p, &l) in pattern.iter().zip(&col[nc..]) {
                    xp[p as usize] -= l * xj;
                }
            }
        }
        // backward: Cᵀ x = y
        for s in (0..ns).rev() {
            let sn = llt.supernode(s);
            let start = sn.start();
            let pattern = sn.pattern();
            let val = sn.val();
            let nc = val.ncols();
            for j in (0..nc).rev() {
                let col = val
                    .col(j)
                    .try_as_col_major()
                    .expect("column-major")
                    .as_slice();
                let mut acc = xp[start + j];
                for i in j + 1..nc {
                    acc -= col[i] * xp[start + i];
                }
                let (mut a0, mut a1) = (0.0, 0.0);
                let below = &col[nc..];
                let mut k = 0;
                while k + 1 < pattern.len() {
                    a0 += below[k] * xp[pattern[k] as usize];
                    a1 += below[k + 1] * xp[pattern[k + 1] as usize];
                    k += 2;
                }
                if k < pattern.len() {
                    a0 += below[k] * xp[pattern[k] as usize];
                }
                xp[start + j] = (acc - (a0 + a1)) / col[j];
            }
        }
        for (i, &r) in self.reduced.iter().enumerate() {
            if r == GROUNDED {
                x[i] = 0.0;
            }
        }
        for (v, &i) in xp.iter().zip(&self.order) {
            x[i as usize] = *v;
        }
    }

    /// The same solve through faer's own kernels (simplicial factors: small systems).
    fn solve_faer(&self, b: &[f64], x: &mut [f64], scratch: &mut CholScratch) {
        for (i, &r) in self.reduced.iter().enumerate() {
            if r != GROUNDED {
                scratch.x[r as usize] = b[i];
            }
        }
        if self.m > 0 {
            let buf = scratch.buf.get_or_insert_with(|| {
                // small: a simplicial factor's solve needs a vector or two
                MemBuffer::new(self.symbolic.solve_in_place_scratch::<f64>(1, Par::Seq))
            });
            let rhs = MatMut::from_column_major_slice_mut(&mut scratch.x, self.m, 1);
            LltRef::<u32, f64>::new(&self.symbolic, &self.values).solve_in_place_with_conj(
                Conj::No,
                rhs,
                Par::Seq,
                MemStack::new(buf),
            );
        }
        for (i, &r) in self.reduced.iter().enumerate() {
            x[i] = if r == GROUNDED {
                0.0
            } else {
                scratch.x[r as usize]
            };
        }
    }

    /// Bytes held (factor values and indices, maps; the scratch is its solvers').
    pub fn heap_bytes(&self) -> usize {
        let idx = match self.symbolic.raw() {
            faer::sparse::linalg::cholesky::SymbolicCholeskyRaw::Simplicial(s) => {
                4 * (s.col_ptr().len() + s.row_idx().len())
            }
            faer::sparse::linalg::cholesky::SymbolicCholeskyRaw::Supernodal(s) => {
                4 * (s.col_ptr_for_row_idx().len()
                    + s.col_ptr_for_val().len()
                    + s.row_idx().len()
                    + 2 * s.n_supernodes())
            }
        };
        8 * self.values.capacity()
            + idx
            + 8 * self.m // permutation
            + 4 * (self.reduced.capacity() + self.order.capacity())
    }
}

/// The sparse direct solver, caching its factorization per layout (shared with the solvers
/// [`Relaxation::share`] makes).
#[derive(Debug, Default)]
pub struct Direct {
    generation: u64,
    factor: Option<Arc<GroundedCholesky>>,
    scratch: CholScratch,
    r: Vec<f64>,
    d: Vec<f64>,
    factorizations: usize,
}

/// Refinement steps allowed before reporting [`ModelError::NotConverged`].
const MAX_REFINEMENTS: usize = 3;

impl Direct {
    /// How many factorizations this solver has made (one per layout it has seen; a shared
    /// factor counts for the solver that made it).
    pub fn factorizations(&self) -> usize {
        self.factorizations
    }

    /// True when the current factor is supernodal.
    pub fn is_supernodal(&self) -> bool {
        self.factor.as_ref().is_some_and(|f| f.is_supernodal())
    }

    /// Nonzeros of the current Cholesky factor (0 before the first solve).
    pub fn factor_nnz(&self) -> usize {
        self.factor.as_ref().map_or(0, |f| f.factor_nnz())
    }
}

impl Relaxation for Direct {
    fn name(&self) -> &'static str {
        "direct"
    }

    fn solve(&mut self, system: Solve<'_>) -> Result<SolveStats, ModelError> {
        let (space, rhs, sigma, opts, bnorm) = system.parts();
        let factor = self.factor.as_ref().expect("prepared");
        let n = space.len();
        self.r.resize(n, 0.0);
        self.d.resize(n, 0.0);
        factor.solve(rhs, sigma, &mut self.scratch);
        let mut it = 1;
        loop {
            let res = residual(space, rhs, sigma, &mut self.r).sqrt() / bnorm;
            if res <= opts.tolerance {
                space.zero_mean(sigma);
                return Ok(SolveStats::new("direct", it, res));
            }
            if it > MAX_REFINEMENTS || it >= opts.max_iterations.max(1) {
                return Err(opts.not_converged("direct", it, res));
            }
            // iterative refinement: the residual is consistent up to rounding; project it
            space.zero_mean(&mut self.r);
            factor.solve(&self.r, &mut self.d, &mut self.scratch);
            for (s, d) in sigma.iter_mut().zip(&self.d) {
                *s += d;
            }
            it += 1;
        }
    }

    fn prepare_within(&mut self, space: &FreeSpace, setup: &Setup<'_>) -> Result<(), ModelError> {
        if !self.is_prepared_for(space) {
            self.factor = None; // free the old factor before making the new one
            self.factor = Some(Arc::new(GroundedCholesky::within(
                space, 0.0, setup, "direct",
            )?));
            self.generation = space.generation();
            self.factorizations += 1;
        }
        Ok(())
    }

    fn is_prepared_for(&self, space: &FreeSpace) -> bool {
        self.factor.is_some() && self.generation == space.generation()
    }

    fn setup_id(&self) -> Option<usize> {
        self.factor.as_ref().map(|f| Arc::as_ptr(f) as usize)
    }

    fn share(&self) -> Box<dyn Relaxation> {
        Box::new(Direct {
            generation: self.generation,
            factor: self.factor.clone(),
            ..Default::default()
        })
    }

    fn describe(&self) -> String {
        format!("Cholesky factor nnz {}", self.factor_nnz())
    }

    fn heap_bytes(&self) -> usize {
        self.factor.as_ref().map_or(0, |f| f.heap_bytes())
            + self.scratch.heap_bytes()
            + 8 * (self.r.capacity() + self.d.capacity())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::relax::tests::{max_diff, random_problem, range};
    use crate::model::relax::{ConjugateGradient, RelaxOptions};

    /// Grids large enough for a supernodal factor: the hand-written triangular solves agree with
    /// conjugate gradients, and a second solve with the same factor does too.
    #[test]
    fn supernodal_solves_agree_with_cg() {
        let opts = RelaxOptions {
            tolerance: 1e-11,
            max_iterations: 100_000,
            max_work: 0,
        };
        let mut supernodal = 0;
        for (seed, dim, k) in [(21, 2, 90), (22, 3, 16), (23, 4, 9)] {
            let (f, rhs) = random_problem(seed, dim, k);
            let mut d = Direct::default();
            let mut a = vec![0.0; f.len()];
            let mut b = vec![0.0; f.len()];
            d.relax(&f, &rhs, &mut a, &opts).unwrap();
            supernodal += d.is_supernodal() as usize;
            ConjugateGradient::default()
                .relax(&f, &rhs, &mut b, &opts)
                .unwrap();
            let (range, diff) = (range(&b), max_diff(&a, &b));
            assert!(diff < 1e-8 * range, "dim {dim}: {diff} vs {range}");
            let st = d.relax(&f, &rhs, &mut a, &opts).unwrap();
            assert_eq!(st.iterations, 1);
        }
        assert!(supernodal > 0, "no case took the supernodal path");
    }
}
