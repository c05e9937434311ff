//! Graph Laplacians the fast solvers work on: the free space itself (unit weights, nothing stored
//! beyond its CSR adjacency) and the weighted quotient graphs of the multigrid hierarchy.
//!
//! A graph Laplacian is `L = D − W` with `W` the symmetric non-negative edge weights and
//! `D = diag(Σ_j w_ij)`; it is singular with one constant null vector per connected component.

use crate::model::freespace::FreeSpace;

/// A symmetric graph Laplacian `D − W` in CSR form (internal to the solvers).
pub(crate) trait Laplacian {
    /// Number of nodes.
    fn n(&self) -> usize;
    /// `d_i = Σ_j w_ij`.
    fn diag(&self, i: usize) -> f64;
    /// `Σ_j w_ij x_j`.
    fn offdiag_dot(&self, i: usize, x: &[f64]) -> f64;
    /// Calls `f(j, w_ij)` for every neighbour j of i.
    fn for_each(&self, i: usize, f: impl FnMut(usize, f64));
    /// Number of stored off-diagonal entries.
    fn nnz(&self) -> usize;
    /// One forward Gauss–Seidel sweep on `A x = b` from `x = 0`, and the residual it leaves,
    /// `r = b − A x = U x`, in one pass over the lower triangle: `x_i` reads only its lower
    /// neighbours, and once known it is added to their residuals (`r_j += w_ij x_i`, j < i), so
    /// the upper triangle is never read. `x` and `r` are overwritten.
    fn gs_forward_from_zero_residual(&self, b: &[f64], x: &mut [f64], r: &mut [f64]) {
        r.fill(0.0);
        for i in 0..self.n() {
            let mut s = 0.0;
            self.for_each(i, |j, w| {
                if j < i {
                    s += w * x[j];
                }
            });
            let d = self.diag(i);
            let xi = if d > 0.0 { (b[i] + s) / d } else { 0.0 };
            x[i] = xi;
            self.for_each(i, |j, w| {
                if j < i {
                    r[j] += w * xi;
                }
            });
        }
    }
}

impl Laplacian for FreeSpace {
    #[inline]
    fn n(&self) -> usize {
        self.len()
    }
    #[inline]
    fn diag(&self, i: usize) -> f64 {
        self.degree(i) as f64
    }
    #[inline]
    fn offdiag_dot(&self, i: usize, x: &[f64]) -> f64 {
        gather_sum(self.neighbours(i), x)
    }
    #[inline]
    fn for_each(&self, i: usize, mut f: impl FnMut(usize, f64)) {
        for &j in self.neighbours(i) {
            f(j as usize, 1.0);
        }
    }
    fn nnz(&self) -> usize {
        self.connections()
    }
}

/// `Σ_k x[idx[k]]` with four independent partial sums (the additions of one long chain would
/// otherwise wait on each other).
#[inline]
fn gather_sum(idx: &[u32], x: &[f64]) -> f64 {
    let (mut s0, mut s1, mut s2, mut s3) = (0.0, 0.0, 0.0, 0.0);
    let mut chunks = idx.chunks_exact(4);
    for c in &mut chunks {
        s0 += x[c[0] as usize];
        s1 += x[c[1] as usize];
        s2 += x[c[2] as usize];
        s3 += x[c[3] as usize];
    }
    for &j in chunks.remainder() {
        s0 += x[j as usize];
    }
    (s0 + s1) + (s2 + s3)
}

/// A weighted graph Laplacian (weights stored as `f32`: the multigrid's quotient graphs have
/// integer edge counts as weights, exact in `f32` up to 2^24). Each row's columns are ascending.
#[derive(Debug, Clone, Default)]
pub(crate) struct WeightedGraph {
    pub offsets: Vec<u32>,
    pub cols: Vec<u32>,
    pub weights: Vec<f32>,
    pub diag: Vec<f64>,
}

impl WeightedGraph {
    /// Bytes held.
    pub fn heap_bytes(&self) -> usize {
        4 * (self.offsets.capacity() + self.cols.capacity() + self.weights.capacity())
            + 8 * self.diag.capacity()
    }
}

impl Laplacian for WeightedGraph {
    #[inline]
    fn n(&self) -> usize {
        self.diag.len()
    }
    #[inline]
    fn diag(&self, i: usize) -> f64 {
        self.diag[i]
    }
    #[inline]
    fn offdiag_dot(&self, i: usize, x: &[f64]) -> f64 {
        let lo = self.offsets[i] as usize;
        let hi = self.offsets[i + 1] as usize;
        let (cols, ws) = (&self.cols[lo..hi], &self.weights[lo..hi]);
        let (mut s0, mut s1) = (0.0, 0.0);
        let mut k = 0;
        while k + 1 < cols.len() {
            s0 += ws[k] as f64 * x[cols[k] as usize];
            s1 += ws[k + 1] as f64 * x[cols[k + 1] as usize];
            k += 2;
        }
        if k < cols.len() {
            s0 += ws[k] as f64 * x[cols[k] as usize];
        }
        s0 + s1
    }
    #[inline]
    fn for_each(&self, i: usize, mut f: impl FnMut(usize, f64)) {
        let lo = self.offsets[i] as usize;
        let hi = self.offsets[i + 1] as usize;
        for (&j, &w) in self.cols[lo..hi].iter().zip(&self.weights[lo..hi]) {
            f(j as usize, w as f64);
        }
    }
    fn nnz(&self) -> usize {
        self.cols.len()
    }
    fn gs_forward_from_zero_residual(&self, b: &[f64], x: &mut [f64], r: &mut [f64]) {
        // columns are sorted: the lower part of a row is a prefix
        r.fill(0.0);
        for i in 0..self.n() {
            let lo = self.offsets[i] as usize;
            let hi = self.offsets[i + 1] as usize;
            let mut k = lo;
            let (mut s0, mut s1) = (0.0, 0.0);
            while k + 1 < hi && (self.cols[k + 1] as usize) < i {
                s0 += self.weights[k] as f64 * x[self.cols[k] as usize];
                s1 += self.weights[k + 1] as f64 * x[self.cols[k + 1] as usize];
                k += 2;
            }
            if k < hi && (self.cols[k] as usize) < i {
                s0 += self.weights[k] as f64 * x[self.cols[k] as usize];
                k += 1;
            }
            let d = self.diag[i];
            let xi = if d > 0.0 { (b[i] + s0 + s1) / d } else { 0.0 };
            x[i] = xi;
            for (&j, &w) in self.cols[lo..k].iter().zip(&self.weights[lo..k]) {
                r[j as usize] += w as f64 * xi;
            }
        }
    }
}

/// Connected components of a Laplacian's graph: (label per node, number of components).
pub(crate) fn components<A: Laplacian>(a: &A) -> (Vec<u32>, usize) {
    let n = a.n();
    let mut comp = vec![u32::MAX; n];
    let mut stack = Vec::new();
    let mut count = 0u32;
    for s in 0..n {
        if comp[s] != u32::MAX {
            continue;
        }
        comp[s] = count;
        stack.push(s);
        while let Some(v) = stack.pop() {
            a.for_each(v, |w, _| {
                if comp[w] == u32::MAX {
                    comp[w] = count;
                    stack.push(w);
                }
            });
        }
        count += 1;
    }
    (comp, count as usize)
}

/// `y = b − A x`, returning `‖y‖₂²`.
#[inline]
pub(crate) fn residual<A: Laplacian>(a: &A, b: &[f64], x: &[f64], y: &mut [f64]) -> f64 {
    let mut s = 0.0;
    for i in 0..a.n() {
        let r = b[i] - (a.diag(i) * x[i] - a.offdiag_dot(i, x));
        y[i] = r;
        s += r * r;
    }
    s
}

/// `y = A x`.
#[inline]
pub(crate) fn apply<A: Laplacian>(a: &A, x: &[f64], y: &mut [f64]) {
    for (i, yi) in y.iter_mut().enumerate() {
        *yi = a.diag(i) * x[i] - a.offdiag_dot(i, x);
    }
}
