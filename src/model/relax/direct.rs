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
use super::{check_rhs, RelaxOptions, Relaxation, SolveStats};
use crate::model::error::ModelError;
use crate::model::freespace::FreeSpace;
use faer::dyn_stack::{MemBuffer, MemStack};
use faer::linalg::cholesky::llt::factor::LltParams;
use faer::sparse::linalg::cholesky::{
    factorize_symbolic_cholesky, LltRef, SymbolicCholesky, SymmetricOrdering,
};
use faer::sparse::{SparseColMatRef, SymbolicSparseColMatRef};
use faer::{Conj, MatMut, Par, Side, Spec};

const GROUNDED: u32 = u32::MAX;

/// A grounded sparse Cholesky factorization of a graph Laplacian (any [`Laplacian`]): solves
/// `A x = b` for `b` summing to zero per component, `x` zero at the grounded nodes.
pub(crate) struct GroundedCholesky {
    n: usize,
    /// Reduced index of each node, or `GROUNDED`.
    reduced: Vec<u32>,
    m: usize,
    symbolic: SymbolicCholesky<u32>,
    values: Vec<f64>,
    buf: MemBuffer,
    x: Vec<f64>,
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
    /// Factors `a`, grounding the first node of each component.
    pub fn new<A: Laplacian>(a: &A) -> Result<Self, ModelError> {
        let n = a.n();
        let (comp, count) = components(a);
        let mut seen = vec![false; count];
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
            vals.push(a.diag(i));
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
        let mut values = Vec::new();
        values
            .try_reserve_exact(symbolic.len_val())
            .map_err(|_| ModelError::invalid("direct solver", "out of memory for the factor"))?;
        values.resize(symbolic.len_val(), 0.0);
        let mat = SparseColMatRef::new(sym, &vals);
        let par = Par::Seq;
        let params: Spec<LltParams, f64> = Default::default();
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
        let buf = MemBuffer::try_new(symbolic.solve_in_place_scratch::<f64>(1, par))
            .map_err(|_| ModelError::invalid("direct solver", "out of memory for the scratch"))?;
        Ok(GroundedCholesky {
            n,
            reduced,
            m,
            symbolic,
            values,
            buf,
            x: vec![0.0; m],
        })
    }

    /// Nonzeros of the Cholesky factor.
    pub fn factor_nnz(&self) -> usize {
        self.values.len()
    }

    /// `x = A⁺ b` up to a constant per component (zero at the grounded nodes).
    pub fn solve(&mut self, b: &[f64], x: &mut [f64]) {
        debug_assert_eq!(b.len(), self.n);
        for (i, &r) in self.reduced.iter().enumerate() {
            if r != GROUNDED {
                self.x[r as usize] = b[i];
            }
        }
        if self.m > 0 {
            let rhs = MatMut::from_column_major_slice_mut(&mut self.x, self.m, 1);
            LltRef::<u32, f64>::new(&self.symbolic, &self.values).solve_in_place_with_conj(
                Conj::No,
                rhs,
                Par::Seq,
                MemStack::new(&mut self.buf),
            );
        }
        for (i, &r) in self.reduced.iter().enumerate() {
            x[i] = if r == GROUNDED {
                0.0
            } else {
                self.x[r as usize]
            };
        }
    }

    /// Bytes held (factor values and indices, maps, scratch).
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
            + 4 * self.reduced.capacity()
            + 8 * self.x.capacity()
            + self.symbolic.solve_in_place_scratch::<f64>(1, Par::Seq).size_bytes()
    }
}

/// The sparse direct solver, caching its factorization per layout.
#[derive(Debug, Default)]
pub struct Direct {
    generation: u64,
    factor: Option<GroundedCholesky>,
    r: Vec<f64>,
    d: Vec<f64>,
    factorizations: usize,
}

/// Refinement steps allowed before reporting [`ModelError::NotConverged`].
const MAX_REFINEMENTS: usize = 3;

impl Direct {
    /// Builds the per-layout work for `space` unless it is already built for its generation.
    fn prepare_layout(&mut self, space: &FreeSpace) -> Result<(), ModelError> {
        if self.factor.is_none() || self.generation != space.generation() {
            self.factor = None; // free the old factor before making the new one
            self.factor = Some(GroundedCholesky::new(space)?);
            self.generation = space.generation();
            self.factorizations += 1;
        }
        Ok(())
    }

    /// How many factorizations this solver has made (one per layout it has seen).
    pub fn factorizations(&self) -> usize {
        self.factorizations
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

    fn relax(
        &mut self,
        space: &FreeSpace,
        rhs: &[f64],
        sigma: &mut [f64],
        opts: &RelaxOptions,
    ) -> Result<SolveStats, ModelError> {
        let bnorm = check_rhs(space, rhs, sigma)?;
        if bnorm == 0.0 {
            sigma.fill(0.0);
            return Ok(SolveStats {
                solver: self.name(),
                iterations: 0,
                residual: 0.0,
            });
        }
        self.prepare_layout(space)?;
        let factor = self.factor.as_mut().expect("prepared");
        let n = space.len();
        self.r.resize(n, 0.0);
        self.d.resize(n, 0.0);
        factor.solve(rhs, sigma);
        let mut it = 1;
        loop {
            let res = residual(space, rhs, sigma, &mut self.r).sqrt() / bnorm;
            if res <= opts.tolerance {
                space.zero_mean(sigma);
                return Ok(SolveStats {
                    solver: "direct",
                    iterations: it,
                    residual: res,
                });
            }
            if it > MAX_REFINEMENTS || it >= opts.max_iterations.max(1) {
                return Err(ModelError::NotConverged {
                    solver: "direct".into(),
                    iterations: it,
                    residual: res,
                    tolerance: opts.tolerance,
                });
            }
            // iterative refinement: the residual is consistent up to rounding; project it
            space.zero_mean(&mut self.r);
            factor.solve(&self.r, &mut self.d);
            for (s, d) in sigma.iter_mut().zip(&self.d) {
                *s += d;
            }
            it += 1;
        }
    }

    fn prepare(&mut self, space: &FreeSpace) -> Result<(), ModelError> {
        self.prepare_layout(space)
    }

    fn describe(&self) -> String {
        format!("Cholesky factor nnz {}", self.factor_nnz())
    }

    fn heap_bytes(&self) -> usize {
        self.factor.as_ref().map_or(0, |f| f.heap_bytes())
            + 8 * (self.r.capacity() + self.d.capacity())
    }
}
