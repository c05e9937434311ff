//! `multigrid`: conjugate gradients preconditioned by an algebraic (aggregation) multigrid V-cycle,
//! built from the free space's CSR graph alone, so it serves any [`FreeSpace`] (lattice or not, any
//! dimension) where a factorization's fill would explode.
//!
//! **Hierarchy** (built once per layout, keyed on [`FreeSpace::generation`]): nodes are grouped into
//! aggregates by greedy aggregation (a root with all its still-free neighbours; left-over nodes
//! join the neighbouring aggregate they are most strongly tied to). On a lattice of 4 or more
//! dimensions the first coarsening instead cuts the lattice into boxes two cells wide along the
//! longest axes (2⁴ cells in 6-D), split into connected pieces ([`Multigrid::box_aggregation`]):
//! a 6-D star leaves 11 of a leaf's 12 ties cut where a box keeps 4 of each neuron's 12 inside, so
//! the benchmark needs 14 iterations instead of 19, and the coarse graph is again a lattice (10
//! entries a row instead of 35). Prolongation is piecewise constant, so the Galerkin coarse
//! operator `Pᵀ L P` is again a graph Laplacian: that of the quotient graph, whose edge weights
//! count the fine edges between two aggregates. Nothing but the aggregate maps and the (much
//! smaller) coarse graphs is stored; the finest operator is the free space itself with its unit
//! weights. Coarsening stops at a few hundred nodes, which are solved exactly by the grounded
//! sparse Cholesky of the `direct` solver (one grounded node per component, so the singular
//! coarse system is handled as on the fine level).
//!
//! **Cycle**: forward Gauss–Seidel before, backward Gauss–Seidel after the coarse correction, so the
//! V-cycle is a symmetric positive (semi)definite preconditioner and conjugate gradients stay valid.
//! The coarse correction is scaled by [`Multigrid::over_correction`] (> 1 compensates the energy
//! that piecewise-constant prolongation loses, the usual remedy for unsmoothed aggregation). The
//! forward sweep starts from zero, so it reads only the lower neighbours, and the residual it
//! leaves (`U x`) is restricted as it is computed (on the stencil) or accumulated from the lower
//! triangle in the same pass (CSR levels); the backward sweep returns `r · z` for CG.
//!
//! **Finest level on a lattice** (the usual case): the free space is smoothed as a matrix-free
//! stencil (see `stencil.rs`: neighbour bit masks over the lattice's index offsets, vectors in
//! neuron order with zero margins), the same operator and Gauss–Seidel order as the CSR graph with
//! a fraction of its memory traffic, with AVX2 kernels (four neurons a vector, detected at run
//! time) where the CPU has them. Optional red-black ordering and two threads
//! ([`Multigrid::red_black`], [`Multigrid::threads`]).
//!
//! **6-D benchmark** (10⁶ neurons, 0.8 M active; `bench solve --cells 10,10,10,10,10,10
//! --obstacles 0.2 --seed 1 --ticks 5`, 2 shared vCPUs, 2026-12-15): warm tick 0.99–1.56 s before
//! these changes, 0.29–0.47 s after, side by side (box aggregates: 20 → 15 iterations and a level-1
//! graph a third as large; AVX2 kernels: stencil product 8.4 → 2.3 ms, sweep 7.5 → 3.4 ms; fused
//! passes; over-correction 1.7: 14 iterations; docs/solvers.md has the table). A fine-level iteration
//! costs (kernel probe, fastest of 10) ~12.6 ms in the V-cycle (backward sweep 3.4, forward sweep
//! from zero with the restriction ~3.8, coarse levels 2.0) and ~5 ms in CG (product 2.3, vector
//! updates 2.7). Measured dead ends: a K-cycle (two flexible-CG steps per coarse level) took 18
//! iterations instead of 20 with star aggregates and cost more per iteration; boxes of 2³ or 2⁵
//! cells (13 or 15 iterations, no cheaper); two sweeps (9 iterations, about the same time); two
//! threads (slower: a spawn per kernel call); the warm start barely helps (its relative residual is
//! 0.63: the moved source changes half the right-hand side).
//!
//! **Warm start**: the σ passed in (the previous tick's field) is the initial guess; CG then only
//! has to remove the change the moved source made. Iterations and the true final residual are
//! reported in [`SolveStats`].

use super::direct::{CholScratch, GroundedCholesky};
use super::graph::{apply, residual, Laplacian, WeightedGraph};
use super::par;
use super::stencil::Stencil;
use super::{RelaxOptions, Relaxation, Setup, Solve, SolveStats};
use crate::model::error::ModelError;
use crate::model::freespace::FreeSpace;
use std::sync::Arc;

const FREE: u32 = u32::MAX;

/// Coarsening stops at or below this many nodes by default; the coarsest level is factored.
pub const DEFAULT_COARSEST: usize = 400;
/// Coarsening also stops when a level shrinks by less than this factor.
const MIN_RATIO: f64 = 1.3;
/// Upper bound on the number of levels.
const MAX_LEVELS: usize = 25;

/// Greedy aggregation of `a`'s nodes over its strong connections (`w_ij ≥ θ · max_k w_ik`);
/// returns (aggregate of every node, number of aggregates).
fn aggregate<A: Laplacian>(a: &A, theta: f64) -> (Vec<u32>, usize) {
    let n = a.n();
    let mut agg = vec![FREE; n];
    let mut count = 0u32;
    let threshold = |i: usize| {
        let mut m = 0.0f64;
        a.for_each(i, |_, w| m = m.max(w));
        theta * m
    };
    // phase 1: a free node all of whose strong neighbours are free becomes a root, with them
    for i in 0..n {
        if agg[i] != FREE {
            continue;
        }
        let t = threshold(i);
        let mut all_free = true;
        a.for_each(i, |j, w| all_free &= w < t || agg[j] == FREE);
        if !all_free {
            continue;
        }
        agg[i] = count;
        a.for_each(i, |j, w| {
            if w >= t {
                agg[j] = count
            }
        });
        count += 1;
    }
    // phase 2: every other node joins the aggregate it is most strongly tied to (a node with no
    // aggregated neighbour at all is isolated, or weakly tied only: an aggregate of its own)
    for i in 0..n {
        if agg[i] != FREE {
            continue;
        }
        let mut best = (FREE, 0.0f64);
        a.for_each(i, |j, w| {
            if agg[j] != FREE && w > best.1 {
                best = (agg[j], w);
            }
        });
        if best.0 == FREE {
            agg[i] = count;
            count += 1;
        } else {
            agg[i] = best.0;
        }
    }
    (agg, count as usize)
}

/// The quotient graph of `a` under `agg`: the Galerkin operator `Pᵀ A P` for piecewise-constant P.
fn coarsen<A: Laplacian>(a: &A, agg: &[u32], nc: usize) -> WeightedGraph {
    let n = a.n();
    // members of each aggregate (counting sort)
    let mut start = vec![0u32; nc + 1];
    for &g in agg {
        start[g as usize + 1] += 1;
    }
    for c in 0..nc {
        start[c + 1] += start[c];
    }
    let mut fill = start.clone();
    let mut members = vec![0u32; n];
    for (i, &g) in agg.iter().enumerate() {
        members[fill[g as usize] as usize] = i as u32;
        fill[g as usize] += 1;
    }
    drop(fill);
    let mut g = WeightedGraph {
        offsets: Vec::with_capacity(nc + 1),
        cols: Vec::new(),
        weights: Vec::new(),
        diag: Vec::with_capacity(nc),
    };
    g.offsets.push(0);
    let mut marker = vec![usize::MAX; nc];
    for c in 0..nc {
        let row_start = g.cols.len();
        for &i in &members[start[c] as usize..start[c + 1] as usize] {
            a.for_each(i as usize, |j, w| {
                let cj = agg[j] as usize;
                if cj == c {
                    return;
                }
                let m = marker[cj];
                if m == usize::MAX || m < row_start {
                    marker[cj] = g.cols.len();
                    g.cols.push(cj as u32);
                    g.weights.push(w as f32);
                } else {
                    g.weights[m] += w as f32;
                }
            });
        }
        // sorted columns: the lower part of a row is then a prefix (`gs_forward_from_zero_residual`)
        let mut row: Vec<(u32, f32)> = g.cols[row_start..]
            .iter()
            .copied()
            .zip(g.weights[row_start..].iter().copied())
            .collect();
        row.sort_unstable_by_key(|e| e.0);
        for (k, (j, w)) in row.into_iter().enumerate() {
            g.cols[row_start + k] = j;
            g.weights[row_start + k] = w;
        }
        let d: f64 = g.weights[row_start..].iter().map(|&w| w as f64).sum();
        g.diag.push(d);
        g.offsets.push(g.cols.len() as u32);
    }
    g.cols.shrink_to_fit();
    g.weights.shrink_to_fit();
    g
}

#[inline]
fn gs_forward<A: Laplacian>(a: &A, b: &[f64], x: &mut [f64]) {
    for i in 0..a.n() {
        let d = a.diag(i);
        if d > 0.0 {
            x[i] = (b[i] + a.offdiag_dot(i, x)) / d;
        }
    }
}

#[inline]
fn gs_backward<A: Laplacian>(a: &A, b: &[f64], x: &mut [f64]) {
    for i in (0..a.n()).rev() {
        let d = a.diag(i);
        if d > 0.0 {
            x[i] = (b[i] + a.offdiag_dot(i, x)) / d;
        }
    }
}

#[derive(Debug)]
struct CoarseLevel {
    a: WeightedGraph,
    /// Map of this level's nodes to the next level's (empty on the coarsest).
    agg: Vec<u32>,
}

/// One coarse level's vectors in a V-cycle (a solver's own, beside the shared hierarchy).
#[derive(Debug, Default)]
struct LevelWork {
    b: Vec<f64>,
    x: Vec<f64>,
    r: Vec<f64>,
}

impl LevelWork {
    fn sized(n: usize) -> Self {
        LevelWork {
            b: vec![0.0; n],
            x: vec![0.0; n],
            r: vec![0.0; n],
        }
    }
}

/// The per-layout hierarchy.
#[derive(Debug)]
struct Hierarchy {
    generation: u64,
    /// Fine nodes to level-1 aggregates (empty when the fine level is factored directly).
    fine_agg: Vec<u32>,
    coarse: Vec<CoarseLevel>,
    /// Exact solve of the coarsest level (of the fine level when `coarse` is empty).
    bottom: GroundedCholesky,
    /// The fine level as a matrix-free stencil, when the free space is one (a lattice) and
    /// [`Multigrid::matrix_free`] is set.
    stencil: Option<Stencil>,
    /// `fine_agg` by neuron, for the stencil's kernels (empty without a stencil).
    stencil_agg: Vec<u32>,
}

#[derive(Clone, Copy)]
struct Cycle {
    sweeps: usize,
    alpha: f64,
    /// Red-black instead of lexicographic Gauss–Seidel on a stencil's finest level.
    red_black: bool,
    /// Threads for the finest level's kernels.
    threads: usize,
}

/// The levels below the one a V-cycle smooths: the coarse ones in order with their vectors, the
/// exact solve at the bottom with its scratch, and the cycle's settings.
struct Below<'a> {
    levels: &'a [CoarseLevel],
    work: &'a mut [LevelWork],
    bottom: &'a GroundedCholesky,
    scratch: &'a mut CholScratch,
    cyc: Cycle,
}

impl<'a> Below<'a> {
    /// The coarse-grid correction: `restrict` writes the restricted residual into the next
    /// level's right-hand side; that level is solved (exactly at the bottom, else by a V-cycle of
    /// its own) and its solution returned for the prolongation.
    fn correct(self, restrict: impl FnOnce(&mut [f64])) -> &'a [f64] {
        let (next, rest) = self.levels.split_first().expect("a coarse level");
        let (w, rest_work) = self.work.split_first_mut().expect("its vectors");
        let LevelWork { b, x, r } = w;
        restrict(b);
        if rest.is_empty() {
            self.bottom.solve(b, x, self.scratch);
        } else {
            let below = Below {
                levels: rest,
                work: rest_work,
                bottom: self.bottom,
                scratch: self.scratch,
                cyc: self.cyc,
            };
            vcycle(&next.a, &next.agg, b, x, r, below);
        }
        x
    }
}

/// One V-cycle on `a` for `b` into `x` (x is overwritten), `r` scratch.
fn vcycle<A: Laplacian>(a: &A, agg: &[u32], b: &[f64], x: &mut [f64], r: &mut [f64], below: Below) {
    let cyc = below.cyc;
    if cyc.sweeps == 1 {
        a.gs_forward_from_zero_residual(b, x, r);
    } else {
        x.fill(0.0);
        for _ in 0..cyc.sweeps {
            gs_forward(a, b, x);
        }
        residual(a, b, x, r);
    }
    let cx = below.correct(|cb| {
        cb.fill(0.0);
        for (ri, &g) in r.iter().zip(agg) {
            cb[g as usize] += ri;
        }
    });
    for (xi, &g) in x.iter_mut().zip(agg) {
        *xi += cyc.alpha * cx[g as usize];
    }
    for _ in 0..cyc.sweeps {
        gs_backward(a, b, x);
    }
}

/// The V-cycle of [`vcycle`] with the finest level smoothed on the stencil (`b`, `x`, `r` in the
/// stencil layout, `agg` the aggregates by neuron); the coarse levels are the same. Returns `b · x`
/// (the conjugate-gradient step's `r · z`, computed in the last sweep where both are streamed
/// anyway).
fn vcycle_stencil(
    st: &Stencil,
    agg: &[u32],
    b: &[f64],
    x: &mut [f64],
    r: &mut [f64],
    below: Below,
) -> f64 {
    let cyc = below.cyc;
    let red_black = cyc.red_black && st.has_colours();
    // both first sweeps write every active neuron from zero (no fill needed)
    let cx = below.correct(|cb| {
        for sweep in 0..cyc.sweeps {
            if red_black {
                st.red_black_forward(cyc.threads, b, x, sweep == 0);
            } else if sweep == 0 && cyc.sweeps == 1 {
                st.gs_forward_from_zero_restrict(b, x, agg, cb);
            } else if sweep == 0 {
                st.gs_forward_from_zero(b, x);
            } else {
                st.gs_forward(b, x);
            }
        }
        if red_black {
            st.residual_after_red_black(cyc.threads, b, x, r);
            st.restrict(agg, r, cb);
        } else if cyc.sweeps > 1 {
            st.residual(cyc.threads, b, x, r);
            st.restrict(agg, r, cb);
        } // else restricted in the sweep
    });
    st.prolong_add(agg, cyc.alpha, cx, x);
    if red_black {
        for _ in 0..cyc.sweeps {
            st.red_black_backward(cyc.threads, b, x);
        }
        par::dot(cyc.threads, b, x)
    } else {
        let mut bx = 0.0;
        for _ in 0..cyc.sweeps {
            bx = st.gs_backward(b, x);
        }
        bx
    }
}

impl Hierarchy {
    #[allow(clippy::too_many_arguments)]
    fn build(
        space: &FreeSpace,
        coarsest: usize,
        theta: f64,
        matrix_free: bool,
        red_black: bool,
        box_aggregation: bool,
        setup: &Setup<'_>,
    ) -> Result<Self, ModelError> {
        if space.len() <= coarsest {
            return Ok(Hierarchy {
                generation: space.generation(),
                fine_agg: Vec::new(),
                coarse: Vec::new(),
                bottom: GroundedCholesky::within(space, 0.0, setup, "multigrid")?,
                stencil: None,
                stencil_agg: Vec::new(),
            });
        }
        let stencil = if matrix_free {
            Stencil::detect(space, red_black)
        } else {
            None
        };
        let boxes = if box_aggregation {
            stencil.as_ref().and_then(|s| s.box_aggregates(space))
        } else {
            None
        };
        setup.reserve(
            "multigrid",
            stencil.as_ref().map_or(0, |s| s.heap_bytes() as u64) + 4 * space.len() as u64,
        )?;
        let (fine_agg, nc) = boxes.unwrap_or_else(|| aggregate(space, theta));
        let a = coarsen(space, &fine_agg, nc);
        setup.reserve("multigrid", a.heap_bytes() as u64 + 24 * nc as u64)?;
        let mut coarse = vec![CoarseLevel { a, agg: Vec::new() }];
        let mut prev_n = space.len();
        loop {
            let levels = coarse.len();
            let last = coarse.last_mut().expect("one level");
            let n = last.a.n();
            if n <= coarsest || (prev_n as f64) < MIN_RATIO * n as f64 || levels >= MAX_LEVELS {
                break;
            }
            let (agg, nc) = aggregate(&last.a, theta);
            if (n as f64) < MIN_RATIO * nc as f64 {
                break;
            }
            let a = coarsen(&last.a, &agg, nc);
            setup.reserve("multigrid", a.heap_bytes() as u64 + 24 * nc as u64)?;
            last.agg = agg;
            prev_n = n;
            coarse.push(CoarseLevel { a, agg: Vec::new() });
        }
        let bottom = GroundedCholesky::within(
            &coarse.last().expect("one level").a,
            0.0,
            setup,
            "multigrid",
        )?;
        let stencil_agg = stencil
            .as_ref()
            .map_or(Vec::new(), |st| st.aggregates_by_neuron(space, &fine_agg));
        Ok(Hierarchy {
            generation: space.generation(),
            fine_agg,
            coarse,
            bottom,
            stencil_agg,
            stencil,
        })
    }

    #[allow(clippy::too_many_arguments)]
    fn precondition(
        &self,
        space: &FreeSpace,
        r: &[f64],
        z: &mut [f64],
        t: &mut [f64],
        c: Cycle,
        work: &mut [LevelWork],
        scratch: &mut CholScratch,
    ) {
        if self.coarse.is_empty() {
            self.bottom.solve(r, z, scratch);
        } else {
            let below = Below {
                levels: &self.coarse,
                work,
                bottom: &self.bottom,
                scratch,
                cyc: c,
            };
            vcycle(space, &self.fine_agg, r, z, t, below);
        }
    }

    /// Fresh vectors for every coarse level.
    fn work(&self) -> Vec<LevelWork> {
        self.coarse
            .iter()
            .map(|l| LevelWork::sized(l.a.n()))
            .collect()
    }

    fn heap_bytes(&self) -> usize {
        4 * self.fine_agg.capacity()
            + self
                .coarse
                .iter()
                .map(|l| l.a.heap_bytes() + 4 * l.agg.capacity())
                .sum::<usize>()
            + self.bottom.heap_bytes()
            + self.stencil.as_ref().map_or(0, |s| s.heap_bytes())
            + 4 * self.stencil_agg.capacity()
    }
}

/// Algebraic-multigrid-preconditioned conjugate gradients (see the module docs).
#[derive(Debug)]
pub struct Multigrid {
    hierarchy: Option<Arc<Hierarchy>>,
    /// The coarse levels' vectors and the bottom solve's scratch, this solver's own.
    levels: Vec<LevelWork>,
    bottom_scratch: CholScratch,
    /// Gauss–Seidel sweeps before and after each coarse correction.
    pub sweeps: usize,
    /// Scale of the coarse-grid correction (in `[1, 2)`). 1.7 by default: warm ticks from
    /// 1.5 to 1.7 took 15 → 14 PCG iterations on the 6-D benchmark, 24 → 21 on 64³, 23 → 22 on
    /// 256² (1.8 gains one more on 64³ and 256², none in 6-D; kept below it, as too large a scale
    /// on the inexact coarse solves could make the preconditioner indefinite).
    pub over_correction: f64,
    /// Coarsening stops at or below this many nodes (the coarsest level is factored).
    pub coarsest: usize,
    /// Strength threshold θ of aggregation: j is a strong neighbour of i when
    /// `w_ij ≥ θ · max_k w_ik` (on the unit-weight free space every neighbour is strong).
    pub strength: f64,
    r: Vec<f64>,
    z: Vec<f64>,
    p: Vec<f64>,
    q: Vec<f64>,
    /// Right-hand side and field in the stencil layout.
    full_rhs: Vec<f64>,
    full_sigma: Vec<f64>,
    /// Layout the work vectors were last used on.
    work_generation: u64,
    setups: usize,
    /// Smooth the finest level on a matrix-free stencil when the free space is a lattice (same
    /// operator, same iterations, less memory traffic); `false` keeps the CSR graph. Read, like
    /// [`red_black`](Self::red_black), when the hierarchy of a layout is built.
    pub matrix_free: bool,
    /// On a matrix-free finest level, smooth with red-black Gauss–Seidel (independent updates
    /// within a colour, so no loop-carried chain and splittable over threads) instead of
    /// lexicographic. Off by default: on the 6-D benchmark it needs 16 iterations against 14, and
    /// its half-sweeps (scalar, through the colour lists) cost more than the vectorized
    /// lexicographic sweep.
    pub red_black: bool,
    /// Threads for the red-black half-sweeps, the stencil's matrix-vector products and the
    /// conjugate-gradient vector operations on a matrix-free finest level. 1 by default: on the
    /// shared 2-core benchmark machine two threads made the 6-D warm tick slower (0.32–0.43 s
    /// against 0.28–0.32 s; a thread is spawned per kernel call, which lasts milliseconds).
    pub threads: usize,
    /// On a matrix-free lattice of 4 or more dimensions, make the first coarse level of box
    /// aggregates (see `Stencil::box_aggregates`) instead of greedy ones. On the 6-D benchmark:
    /// 14 iterations instead of 19 (over-correction 1.7), and a level-1 graph of 0.64 M instead
    /// of 1.95 M entries.
    /// Read when the hierarchy of a layout is built.
    pub box_aggregation: bool,
}

impl Default for Multigrid {
    fn default() -> Self {
        Multigrid {
            hierarchy: None,
            levels: Vec::new(),
            bottom_scratch: CholScratch::default(),
            sweeps: 1,
            over_correction: 1.7,
            coarsest: DEFAULT_COARSEST,
            strength: 0.5,
            r: Vec::new(),
            z: Vec::new(),
            p: Vec::new(),
            q: Vec::new(),
            full_rhs: Vec::new(),
            full_sigma: Vec::new(),
            work_generation: 0,
            setups: 0,
            matrix_free: true,
            red_black: false,
            threads: 1,
            box_aggregation: true,
        }
    }
}

impl Multigrid {
    /// Hierarchies built so far (one per layout seen).
    pub fn setups(&self) -> usize {
        self.setups
    }

    /// Node counts per level, finest first (empty before the first solve).
    pub fn level_sizes(&self, space: &FreeSpace) -> Vec<usize> {
        let mut v = vec![space.len()];
        if let Some(h) = &self.hierarchy {
            v.extend(h.coarse.iter().map(|l| l.a.n()));
        }
        v
    }
}

/// The finest level's operations for [`pcg`], on whichever layout the vectors are in.
trait FineLevel {
    /// `y = b − L x`, returning `‖y‖²`.
    fn residual(&self, b: &[f64], x: &[f64], y: &mut [f64]) -> f64;
    /// `y = L x`, returning `x · y`.
    fn apply(&self, x: &[f64], y: &mut [f64]) -> f64;
    /// Threads the vector operations may use.
    fn threads(&self) -> usize {
        1
    }
    /// Subtracts the per-component mean.
    fn zero_mean(&self, x: &mut [f64]);
}

impl FineLevel for FreeSpace {
    fn residual(&self, b: &[f64], x: &[f64], y: &mut [f64]) -> f64 {
        residual(self, b, x, y)
    }
    fn apply(&self, x: &[f64], y: &mut [f64]) -> f64 {
        apply(self, x, y);
        x.iter().zip(y.iter()).map(|(a, b)| a * b).sum()
    }
    fn zero_mean(&self, x: &mut [f64]) {
        FreeSpace::zero_mean(self, x)
    }
}

/// A stencil with its free space (for the per-component means) and threads.
struct OnStencil<'a>(&'a Stencil, &'a FreeSpace, usize);

impl FineLevel for OnStencil<'_> {
    fn residual(&self, b: &[f64], x: &[f64], y: &mut [f64]) -> f64 {
        self.0.residual(self.2, b, x, y)
    }
    fn apply(&self, x: &[f64], y: &mut [f64]) -> f64 {
        self.0.apply(self.2, x, y)
    }
    fn threads(&self) -> usize {
        self.2
    }
    fn zero_mean(&self, x: &mut [f64]) {
        self.0.zero_mean(self.1, x)
    }
}

/// Work vectors of one conjugate-gradient solve.
struct Work<'a> {
    r: &'a mut [f64],
    z: &'a mut [f64],
    p: &'a mut [f64],
    q: &'a mut [f64],
}

/// Preconditioned conjugate gradients on `fine` from the warm start `sigma`, `precondition(r, z,
/// scratch)` applying the V-cycle and returning `r · z`. Returns (iterations, true relative
/// residual) or the failure.
#[allow(clippy::too_many_arguments)]
fn pcg<F: FineLevel>(
    fine: &F,
    rhs: &[f64],
    sigma: &mut [f64],
    bnorm: f64,
    opts: &RelaxOptions,
    w: Work<'_>,
    cancelled: &dyn Fn() -> bool,
    mut precondition: impl FnMut(&[f64], &mut [f64], &mut [f64]) -> f64,
) -> Result<SolveStats, ModelError> {
    let Work { r, z, p, q } = w;
    let threads = fine.threads();
    let n = sigma.len();
    let cap = opts.iteration_cap(n);
    let not_converged =
        |iterations, residual| opts.not_converged("multigrid", iterations, residual);
    let mut it = 0;
    let mut restarts = 0;
    'restart: loop {
        let rr = fine.residual(rhs, sigma, r);
        fine.zero_mean(r);
        let mut res = rr.sqrt() / bnorm;
        if res <= opts.tolerance {
            fine.zero_mean(sigma);
            return Ok(SolveStats::new("multigrid", it, res));
        }
        let mut rz = precondition(r, z, q);
        p.copy_from_slice(z);
        loop {
            // a breakdown (rz or pq not positive, or NaN) ends the solve with the residual reached
            if it >= cap {
                return Err(opts.out_of_budget("multigrid", it, res, n));
            }
            super::stop_if_cancelled(cancelled, "multigrid", it)?;
            if rz.partial_cmp(&0.0) != Some(std::cmp::Ordering::Greater) {
                return Err(not_converged(it, res));
            }
            let pq = fine.apply(p, q);
            if pq.partial_cmp(&0.0) != Some(std::cmp::Ordering::Greater) {
                return Err(not_converged(it, res));
            }
            let alpha = rz / pq;
            let rr = par::cg_update(threads, alpha, p, q, sigma, r);
            it += 1;
            res = rr.sqrt() / bnorm;
            if res <= opts.tolerance {
                // confirm with the true residual (the recursive one drifts by rounding)
                restarts += 1;
                if restarts > 3 {
                    let true_res = fine.residual(rhs, sigma, q).sqrt() / bnorm;
                    fine.zero_mean(sigma);
                    if true_res <= opts.tolerance {
                        return Ok(SolveStats::new("multigrid", it, true_res));
                    }
                    return Err(not_converged(it, true_res));
                }
                continue 'restart;
            }
            let rz_new = precondition(r, z, q);
            let beta = rz_new / rz;
            rz = rz_new;
            par::xpby(threads, z, beta, p);
        }
    }
}

impl Relaxation for Multigrid {
    fn name(&self) -> &'static str {
        "multigrid"
    }

    fn solve(&mut self, system: Solve<'_>) -> Result<SolveStats, ModelError> {
        let cyc = Cycle {
            sweeps: self.sweeps.max(1),
            alpha: self.over_correction,
            red_black: self.red_black,
            threads: self.threads.max(1),
        };
        let cancelled = system.cancelled();
        let (space, rhs, sigma, opts, bnorm) = system.parts();
        let h = self.hierarchy.as_deref().expect("prepared");
        if self.levels.len() != h.coarse.len()
            || self
                .levels
                .iter()
                .zip(&h.coarse)
                .any(|(w, l)| w.b.len() != l.a.n())
        {
            self.levels = h.work();
        }
        let (levels, bottom_scratch) = (&mut self.levels, &mut self.bottom_scratch);
        let stencil = h.stencil.as_ref().filter(|_| !h.coarse.is_empty());
        let n = stencil.map_or(space.len(), |s| s.vec_len());
        let new_layout = self.work_generation != space.generation();
        self.work_generation = space.generation();
        for v in [&mut self.r, &mut self.z, &mut self.p, &mut self.q] {
            if new_layout {
                // the stencil kernels rely on zeros at inactive neurons and in the margins
                v.clear();
            }
            v.resize(n, 0.0);
        }
        let w = Work {
            r: &mut self.r,
            z: &mut self.z,
            p: &mut self.p,
            q: &mut self.q,
        };
        let Some(st) = stencil else {
            return pcg(space, rhs, sigma, bnorm, opts, w, cancelled, |r, z, t| {
                h.precondition(space, r, z, t, cyc, levels, bottom_scratch);
                r.iter().zip(z.iter()).map(|(a, b)| a * b).sum()
            });
        };
        // the stencil layout: the right-hand side and the field are carried over and back
        for v in [&mut self.full_rhs, &mut self.full_sigma] {
            v.resize(n, 0.0);
        }
        st.scatter(space, rhs, &mut self.full_rhs);
        st.scatter(space, sigma, &mut self.full_sigma);
        let (agg, coarse, bottom) = (&h.stencil_agg, &h.coarse, &h.bottom);
        let out = pcg(
            &OnStencil(st, space, cyc.threads),
            &self.full_rhs,
            &mut self.full_sigma,
            bnorm,
            opts,
            w,
            cancelled,
            |r, z, t| {
                let below = Below {
                    levels: coarse,
                    work: &mut levels[..],
                    bottom,
                    scratch: &mut *bottom_scratch,
                    cyc,
                };
                vcycle_stencil(st, agg, r, z, t, below)
            },
        );
        st.gather(space, &self.full_sigma, sigma);
        out
    }

    fn prepare_within(&mut self, space: &FreeSpace, setup: &Setup<'_>) -> Result<(), ModelError> {
        if !self.is_prepared_for(space) {
            self.hierarchy = None;
            let h = Hierarchy::build(
                space,
                self.coarsest.max(1),
                self.strength,
                self.matrix_free,
                self.red_black,
                self.box_aggregation,
                setup,
            )?;
            self.levels = h.work();
            self.hierarchy = Some(Arc::new(h));
            self.setups += 1;
        }
        Ok(())
    }

    fn is_prepared_for(&self, space: &FreeSpace) -> bool {
        self.hierarchy
            .as_ref()
            .is_some_and(|h| h.generation == space.generation())
    }

    fn setup_id(&self) -> Option<usize> {
        self.hierarchy.as_ref().map(|h| Arc::as_ptr(h) as usize)
    }

    fn share(&self) -> Box<dyn Relaxation> {
        Box::new(Multigrid {
            hierarchy: self.hierarchy.clone(),
            levels: self.hierarchy.as_ref().map_or(Vec::new(), |h| h.work()),
            bottom_scratch: CholScratch::default(),
            sweeps: self.sweeps,
            over_correction: self.over_correction,
            coarsest: self.coarsest,
            strength: self.strength,
            r: Vec::new(),
            z: Vec::new(),
            p: Vec::new(),
            q: Vec::new(),
            full_rhs: Vec::new(),
            full_sigma: Vec::new(),
            work_generation: 0,
            setups: 0,
            matrix_free: self.matrix_free,
            red_black: self.red_black,
            threads: self.threads,
            box_aggregation: self.box_aggregation,
        })
    }

    fn describe(&self) -> String {
        let Some(h) = &self.hierarchy else {
            return String::new();
        };
        let levels: Vec<String> = h
            .coarse
            .iter()
            .map(|l| format!("{}n/{}nnz", l.a.n(), l.a.nnz()))
            .collect();
        let fine = h.stencil.as_ref().map_or("fine".to_string(), |s| {
            format!("fine stencil {}", s.width())
        });
        format!(
            "levels [{fine}, {}], bottom factor nnz {}, sweeps {}, over-correction {}",
            levels.join(", "),
            h.bottom.factor_nnz(),
            self.sweeps,
            self.over_correction
        )
    }

    fn heap_bytes(&self) -> usize {
        self.hierarchy.as_ref().map_or(0, |h| h.heap_bytes())
            + self
                .levels
                .iter()
                .map(|l| 8 * (l.b.capacity() + l.x.capacity() + l.r.capacity()))
                .sum::<usize>()
            + self.bottom_scratch.heap_bytes()
            + 8 * (self.r.capacity()
                + self.z.capacity()
                + self.p.capacity()
                + self.q.capacity()
                + self.full_rhs.capacity()
                + self.full_sigma.capacity())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    #[ignore = "timing probe: cargo test --release -- --ignored --nocapture"]
    fn kernel_timing_6d() {
        // the fastest of the runs: the machine is shared, and interference only adds
        fn min_of(runs: usize, mut f: impl FnMut()) -> std::time::Duration {
            (0..runs)
                .map(|_| {
                    let t = std::time::Instant::now();
                    f();
                    t.elapsed()
                })
                .min()
                .expect("runs > 0")
        }
        let p = crate::model::relax::problem::Problem::random(&[10; 6], 0.2, 1).unwrap();
        let f = &p.space;
        let n = f.len();
        let x: Vec<f64> = (0..n).map(|i| (i % 7) as f64).collect();
        let mut y = vec![0.0; n];
        let b = y.clone();
        let t = min_of(10, || {
            apply(f, &x, &mut y);
        });
        eprintln!("apply {t:?}");
        let mut z = x.clone();
        let t = min_of(10, || {
            gs_forward(f, &b, &mut z);
        });
        eprintln!("gs {t:?}");
        let t = min_of(10, || {
            f.gs_forward_from_zero_residual(&b, &mut z, &mut y);
        });
        eprintln!("gs from zero + residual {t:?}");
        let mut m = Multigrid::default();
        m.prepare(f).unwrap();
        let h = m.hierarchy.clone().unwrap();
        let (mut work, mut scratch) = (h.work(), CholScratch::default());
        let mut t2 = vec![0.0; n];
        let c = Cycle {
            sweeps: 1,
            alpha: 1.7,
            red_black: false,
            threads: 1,
        };
        let t = min_of(10, || {
            h.precondition(f, &x, &mut z, &mut t2, c, &mut work, &mut scratch);
        });
        eprintln!("vcycle {t:?}");
        let st = Stencil::detect(f, true).unwrap();
        let nf = st.vec_len();
        let mut xf = vec![0.0; nf];
        st.scatter(f, &x, &mut xf);
        let mut yf = vec![0.0; nf];
        let bf = vec![0.0; nf];
        let t = min_of(10, || {
            st.apply(1, &xf, &mut yf);
        });
        eprintln!("stencil apply {t:?}");
        let t = min_of(10, || {
            st.gs_forward(&bf, &mut xf);
        });
        eprintln!("stencil gs {t:?}");
        let t = min_of(10, || st.gs_forward_from_zero(&bf, &mut xf));
        eprintln!("stencil gs from zero {t:?}");
        let t = min_of(10, || {
            std::hint::black_box(st.gs_backward(&bf, &mut xf));
        });
        eprintln!("stencil gs backward {t:?}");
        let t = min_of(10, || {
            st.red_black_forward(1, &bf, &mut xf, false);
        });
        eprintln!("stencil red-black {t:?}");
        let mut v1 = vec![1.0; nf];
        let mut v2 = vec![2.0; nf];
        let t = min_of(10, || {
            std::hint::black_box(par::dot(1, &v1, &v2));
        });
        eprintln!("dot {t:?}");
        let t = min_of(10, || {
            par::cg_update(1, 1e-3, &xf, &yf, &mut v1, &mut v2);
        });
        eprintln!("cg_update {t:?}");
        let t = min_of(10, || {
            par::xpby(1, &xf, 0.5, &mut v1);
        });
        eprintln!("xpby {t:?}");
        let t = min_of(10, || {
            st.upper_restrict(&h.stencil_agg, &xf, &mut work[0].b);
        });
        eprintln!("stencil upper + restrict {t:?}");
        let t = min_of(10, || {
            st.gs_forward_from_zero_restrict(&bf, &mut xf, &h.stencil_agg, &mut work[0].b);
        });
        eprintln!("stencil gs from zero + upper + restrict {t:?}");
        let t = min_of(10, || {
            st.prolong_add(&h.stencil_agg, 1.7, &work[0].x, &mut yf);
        });
        eprintln!("stencil prolong {t:?}");
        let mut zf = vec![0.0; nf];
        let mut tf = vec![0.0; nf];
        fn below<'a>(
            h: &'a Hierarchy,
            work: &'a mut [LevelWork],
            scratch: &'a mut CholScratch,
            from: usize,
            cyc: Cycle,
        ) -> Below<'a> {
            Below {
                levels: &h.coarse[from..],
                work,
                bottom: &h.bottom,
                scratch,
                cyc,
            }
        }
        let t = min_of(10, || {
            let b = below(&h, &mut work, &mut scratch, 0, c);
            vcycle_stencil(&st, &h.stencil_agg, &xf, &mut zf, &mut tf, b);
        });
        eprintln!("stencil vcycle {t:?}");
        let l1 = &h.coarse[0];
        let (w1, rest) = work.split_first_mut().unwrap();
        let t = min_of(10, || {
            let b = below(&h, rest, &mut scratch, 1, c);
            vcycle(&l1.a, &l1.agg, &w1.b, &mut w1.x, &mut w1.r, b);
        });
        eprintln!("coarse vcycle {t:?}");
        let t = min_of(10, || {
            gs_forward(&l1.a, &w1.b, &mut w1.x);
        });
        eprintln!("level-1 gs {t:?}");
        let t = min_of(10, || {
            l1.a.gs_forward_from_zero_residual(&w1.b, &mut w1.x, &mut w1.r);
        });
        eprintln!("level-1 gs from zero + residual {t:?}");
        let l2 = &h.coarse[1];
        let (w2, rest2) = rest.split_first_mut().unwrap();
        let t = min_of(10, || {
            let b = below(&h, rest2, &mut scratch, 2, c);
            vcycle(&l2.a, &l2.agg, &w2.b, &mut w2.x, &mut w2.r, b);
        });
        eprintln!("level-2 vcycle {t:?}");
    }

    #[test]
    #[ignore = "tuning probe: cargo test --release -- --ignored --nocapture"]
    #[allow(clippy::field_reassign_with_default)]
    fn tuning_probe_6d() {
        use crate::model::coding::CoarseCoder;
        use crate::model::field::ExternalFlow;
        // MG_CELLS="64,64,64" probes another lattice
        let cells: Vec<usize> = std::env::var("MG_CELLS").map_or(vec![10; 6], |v| {
            v.split(',').map(|c| c.parse().unwrap()).collect()
        });
        let p = crate::model::relax::problem::Problem::random(&cells, 0.2, 1).unwrap();
        let coder = CoarseCoder::default();
        let mut flows = [ExternalFlow::default(), ExternalFlow::default()];
        p.flow_at(&coder, 0, &mut flows[0], true).unwrap();
        p.flow_at(&coder, 1, &mut flows[1], true).unwrap();
        let opts = RelaxOptions::default();
        // MG_CONFIGS="fine,sweeps,alpha,strength,threads;...", fine 0 = CSR, 1 = stencil,
        // 2 = stencil red-black
        let configs: Vec<(u8, usize, f64, f64, usize)> = match std::env::var("MG_CONFIGS") {
            Ok(v) => v
                .split(';')
                .map(|c| {
                    let f: Vec<&str> = c.split(',').collect();
                    (
                        f[0].parse().unwrap(),
                        f[1].parse().unwrap(),
                        f[2].parse().unwrap(),
                        f[3].parse().unwrap(),
                        f[4].parse().unwrap(),
                    )
                })
                .collect(),
            Err(_) => vec![
                (0, 1, 1.7, 0.5, 1),
                (1, 1, 1.7, 0.5, 1),
                (2, 1, 1.7, 0.5, 1),
                (2, 1, 1.7, 0.5, 2),
            ],
        };
        for (fine, sweeps, alpha, strength, threads) in configs {
            let mut m = Multigrid::default();
            m.matrix_free = fine > 0;
            m.red_black = fine > 1;
            m.sweeps = sweeps;
            m.over_correction = alpha;
            m.strength = strength;
            m.threads = threads;
            m.box_aggregation = std::env::var("MG_BOXES").map_or(true, |v| v != "0");
            let mut x = vec![0.0; p.space.len()];
            m.relax(&p.space, &flows[0].rhs, &mut x, &opts).unwrap();
            let warm_res = crate::model::relax::relative_residual(&p.space, &flows[1].rhs, &x);
            let w0 = std::time::Instant::now();
            let c0 = crate::model::relax::problem::process_cpu_seconds().unwrap();
            let st = m.relax(&p.space, &flows[1].rhs, &mut x, &opts).unwrap();
            let st2 = m.relax(&p.space, &flows[0].rhs, &mut x, &opts).unwrap();
            let c1 = crate::model::relax::problem::process_cpu_seconds().unwrap();
            let wall = w0.elapsed().as_secs_f64() / 2.0;
            eprintln!(
                "fine {fine} sweeps {sweeps} alpha {alpha} strength {strength} threads {threads}: \
                 warm start residual {warm_res:.2e}, warm its {} {}, res {:.1e}, \
                 cpu per tick {:.3}, wall {wall:.3}, {}",
                st.iterations,
                st2.iterations,
                st.residual.max(st2.residual),
                (c1 - c0) / 2.0,
                m.describe()
            );
        }
    }
}
