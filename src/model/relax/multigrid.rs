//! `multigrid`: conjugate gradients preconditioned by an algebraic (aggregation) multigrid V-cycle,
//! built from the free space's CSR graph alone, so it serves any [`FreeSpace`] (lattice or not, any
//! dimension) where a factorization's fill would explode.
//!
//! **Hierarchy** (built once per layout, keyed on [`FreeSpace::generation`]): nodes are grouped into
//! aggregates by greedy aggregation (a root with all its still-free neighbours; left-over nodes
//! join the neighbouring aggregate they are most strongly tied to). Prolongation is piecewise
//! constant, so the Galerkin coarse operator `Pᵀ L P` is again a graph Laplacian: that of the
//! quotient graph, whose edge weights count the fine edges between two aggregates. Nothing but the
//! aggregate map and the (much smaller) coarse graphs is stored; the finest operator is the free
//! space itself with its unit weights. Coarsening stops at a few hundred nodes, which are solved
//! exactly by the grounded sparse Cholesky of the `direct` solver (one grounded node per
//! component, so the singular coarse system is handled as on the fine level).
//!
//! **Cycle**: forward Gauss–Seidel before, backward Gauss–Seidel after the coarse correction, so the
//! V-cycle is a symmetric positive (semi)definite preconditioner and conjugate gradients stay valid.
//! The coarse correction is scaled by [`Multigrid::over_correction`] (> 1 compensates the energy
//! that piecewise-constant prolongation loses, the usual remedy for unsmoothed aggregation).
//!
//! **Warm start**: the σ passed in (the previous tick's field) is the initial guess; CG then only
//! has to remove the change the moved source made. Iterations and the true final residual are
//! reported in [`SolveStats`].

use super::direct::GroundedCholesky;
use super::graph::{apply, residual, Laplacian, WeightedGraph};
use super::{check_rhs, RelaxOptions, Relaxation, SolveStats};
use crate::model::error::ModelError;
use crate::model::freespace::FreeSpace;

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
    b: Vec<f64>,
    x: Vec<f64>,
    r: Vec<f64>,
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
}

#[derive(Clone, Copy)]
struct Cycle {
    sweeps: usize,
    alpha: f64,
}

/// `r = U x`, the strictly upper (j > i) part of the off-diagonal weights: the residual
/// `b − A x` after one forward Gauss–Seidel sweep from zero, at half the cost of a matvec.
#[inline]
fn upper_apply<A: Laplacian>(a: &A, x: &[f64], r: &mut [f64]) {
    for (i, ri) in r.iter_mut().enumerate() {
        *ri = a.upper_dot(i, x);
    }
}

/// One V-cycle on `a` for `b` into `x` (x is overwritten), `r` scratch.
#[allow(clippy::too_many_arguments)]
fn vcycle<A: Laplacian>(
    a: &A,
    agg: &[u32],
    b: &[f64],
    x: &mut [f64],
    r: &mut [f64],
    coarse: &mut [CoarseLevel],
    bottom: &mut GroundedCholesky,
    cyc: Cycle,
) {
    x.fill(0.0);
    for _ in 0..cyc.sweeps {
        gs_forward(a, b, x);
    }
    if cyc.sweeps == 1 {
        upper_apply(a, x, r);
    } else {
        residual(a, b, x, r);
    }
    let (next, rest) = coarse.split_first_mut().expect("a coarse level");
    let CoarseLevel {
        a: ca,
        agg: cagg,
        b: cb,
        x: cx,
        r: cr,
    } = next;
    cb.fill(0.0);
    for (ri, &g) in r.iter().zip(agg) {
        cb[g as usize] += ri;
    }
    if rest.is_empty() {
        bottom.solve(cb, cx);
    } else {
        vcycle(&*ca, cagg, cb, cx, cr, rest, bottom, cyc);
    }
    for (xi, &g) in x.iter_mut().zip(agg) {
        *xi += cyc.alpha * cx[g as usize];
    }
    for _ in 0..cyc.sweeps {
        gs_backward(a, b, x);
    }
}

impl Hierarchy {
    fn build(space: &FreeSpace, coarsest: usize, theta: f64) -> Result<Self, ModelError> {
        if space.len() <= coarsest {
            return Ok(Hierarchy {
                generation: space.generation(),
                fine_agg: Vec::new(),
                coarse: Vec::new(),
                bottom: GroundedCholesky::new(space)?,
            });
        }
        let (fine_agg, nc) = aggregate(space, theta);
        let mut coarse = vec![CoarseLevel {
            a: coarsen(space, &fine_agg, nc),
            agg: Vec::new(),
            b: vec![0.0; nc],
            x: vec![0.0; nc],
            r: vec![0.0; nc],
        }];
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
            last.agg = agg;
            prev_n = n;
            coarse.push(CoarseLevel {
                a,
                agg: Vec::new(),
                b: vec![0.0; nc],
                x: vec![0.0; nc],
                r: vec![0.0; nc],
            });
        }
        let bottom = GroundedCholesky::new(&coarse.last().expect("one level").a)?;
        Ok(Hierarchy {
            generation: space.generation(),
            fine_agg,
            coarse,
            bottom,
        })
    }

    fn precondition(
        &mut self,
        space: &FreeSpace,
        r: &[f64],
        z: &mut [f64],
        t: &mut [f64],
        c: Cycle,
    ) {
        if self.coarse.is_empty() {
            self.bottom.solve(r, z);
        } else {
            vcycle(
                space,
                &self.fine_agg,
                r,
                z,
                t,
                &mut self.coarse,
                &mut self.bottom,
                c,
            );
        }
    }

    fn heap_bytes(&self) -> usize {
        4 * self.fine_agg.capacity()
            + self
                .coarse
                .iter()
                .map(|l| {
                    l.a.heap_bytes()
                        + 4 * l.agg.capacity()
                        + 8 * (l.b.capacity() + l.x.capacity() + l.r.capacity())
                })
                .sum::<usize>()
            + self.bottom.heap_bytes()
    }
}

/// Algebraic-multigrid-preconditioned conjugate gradients (see the module docs).
#[derive(Debug)]
pub struct Multigrid {
    hierarchy: Option<Hierarchy>,
    /// Gauss–Seidel sweeps before and after each coarse correction.
    pub sweeps: usize,
    /// Scale of the coarse-grid correction (in `[1, 2)`).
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
    setups: usize,
}

fn env_f64(name: &str, default: f64) -> f64 {
    std::env::var(name)
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

impl Default for Multigrid {
    fn default() -> Self {
        Multigrid {
            hierarchy: None,
            sweeps: env_f64("NEUROPILOT_MG_SWEEPS", 1.0) as usize,
            over_correction: env_f64("NEUROPILOT_MG_ALPHA", 1.5),
            coarsest: DEFAULT_COARSEST,
            strength: env_f64("NEUROPILOT_MG_STRENGTH", 0.25),
            r: Vec::new(),
            z: Vec::new(),
            p: Vec::new(),
            q: Vec::new(),
            setups: 0,
        }
    }
}

impl Multigrid {
    /// Builds the per-layout work for `space` unless it is already built for its generation.
    fn prepare_layout(&mut self, space: &FreeSpace) -> Result<(), ModelError> {
        if self
            .hierarchy
            .as_ref()
            .is_none_or(|h| h.generation != space.generation())
        {
            self.hierarchy = None;
            self.hierarchy = Some(Hierarchy::build(
                space,
                self.coarsest.max(1),
                self.strength,
            )?);
            self.setups += 1;
        }
        Ok(())
    }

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

impl Relaxation for Multigrid {
    fn name(&self) -> &'static str {
        "multigrid"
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
        let cyc = Cycle {
            sweeps: self.sweeps.max(1),
            alpha: self.over_correction,
        };
        let h = self.hierarchy.as_mut().expect("prepared");
        let n = space.len();
        for v in [&mut self.r, &mut self.z, &mut self.p, &mut self.q] {
            v.resize(n, 0.0);
        }
        let (r, z, p, q) = (&mut self.r, &mut self.z, &mut self.p, &mut self.q);
        let mut it = 0;
        let mut restarts = 0;
        'restart: loop {
            let rr = residual(space, rhs, sigma, r);
            space.zero_mean(r);
            let mut res = rr.sqrt() / bnorm;
            if res <= opts.tolerance {
                space.zero_mean(sigma);
                return Ok(SolveStats {
                    solver: "multigrid",
                    iterations: it,
                    residual: res,
                });
            }
            h.precondition(space, r, z, q, cyc);
            p.copy_from_slice(z);
            let mut rz: f64 = r.iter().zip(z.iter()).map(|(a, b)| a * b).sum();
            loop {
                if it >= opts.max_iterations || !(rz > 0.0) {
                    return Err(ModelError::NotConverged {
                        solver: "multigrid".into(),
                        iterations: it,
                        residual: res,
                        tolerance: opts.tolerance,
                    });
                }
                apply(space, p, q);
                let pq: f64 = p.iter().zip(q.iter()).map(|(a, b)| a * b).sum();
                if !(pq > 0.0) {
                    return Err(ModelError::NotConverged {
                        solver: "multigrid".into(),
                        iterations: it,
                        residual: res,
                        tolerance: opts.tolerance,
                    });
                }
                let alpha = rz / pq;
                let mut rr = 0.0;
                for a in 0..n {
                    sigma[a] += alpha * p[a];
                    let ra = r[a] - alpha * q[a];
                    r[a] = ra;
                    rr += ra * ra;
                }
                it += 1;
                res = rr.sqrt() / bnorm;
                if res <= opts.tolerance {
                    // confirm with the true residual (the recursive one drifts by rounding)
                    restarts += 1;
                    if restarts > 3 {
                        let true_res = residual(space, rhs, sigma, q).sqrt() / bnorm;
                        space.zero_mean(sigma);
                        if true_res <= opts.tolerance {
                            return Ok(SolveStats {
                                solver: "multigrid",
                                iterations: it,
                                residual: true_res,
                            });
                        }
                        return Err(ModelError::NotConverged {
                            solver: "multigrid".into(),
                            iterations: it,
                            residual: true_res,
                            tolerance: opts.tolerance,
                        });
                    }
                    continue 'restart;
                }
                h.precondition(space, r, z, q, cyc);
                let rz_new: f64 = r.iter().zip(z.iter()).map(|(a, b)| a * b).sum();
                let beta = rz_new / rz;
                rz = rz_new;
                for a in 0..n {
                    p[a] = z[a] + beta * p[a];
                }
            }
        }
    }

    fn prepare(&mut self, space: &FreeSpace) -> Result<(), ModelError> {
        self.prepare_layout(space)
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
        format!(
            "levels [fine, {}], bottom factor nnz {}, sweeps {}, over-correction {}",
            levels.join(", "),
            h.bottom.factor_nnz(),
            self.sweeps,
            self.over_correction
        )
    }

    fn heap_bytes(&self) -> usize {
        self.hierarchy.as_ref().map_or(0, |h| h.heap_bytes())
            + 8 * (self.r.capacity() + self.z.capacity() + self.p.capacity() + self.q.capacity())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    #[ignore = "timing probe: cargo test --release -- --ignored --nocapture"]
    fn kernel_timing_6d() {
        let p = crate::bench::Problem::random(&[10; 6], 0.2, 1).unwrap();
        let f = &p.space;
        let n = f.len();
        let x: Vec<f64> = (0..n).map(|i| (i % 7) as f64).collect();
        let mut y = vec![0.0; n];
        let b = y.clone();
        let t = std::time::Instant::now();
        for _ in 0..10 {
            apply(f, &x, &mut y);
        }
        eprintln!("apply {:?}", t.elapsed() / 10);
        let mut z = x.clone();
        let t = std::time::Instant::now();
        for _ in 0..10 {
            gs_forward(f, &b, &mut z);
        }
        eprintln!("gs {:?}", t.elapsed() / 10);
        let t = std::time::Instant::now();
        for _ in 0..10 {
            upper_apply(f, &x, &mut y);
        }
        eprintln!("upper {:?}", t.elapsed() / 10);
        let mut m = Multigrid::default();
        m.prepare_layout(f).unwrap();
        let h = m.hierarchy.as_mut().unwrap();
        let mut t2 = vec![0.0; n];
        let c = Cycle {
            sweeps: 1,
            alpha: 1.5,
        };
        let t = std::time::Instant::now();
        for _ in 0..10 {
            h.precondition(f, &x, &mut z, &mut t2, c);
        }
        eprintln!("vcycle {:?}", t.elapsed() / 10);
    }
}
