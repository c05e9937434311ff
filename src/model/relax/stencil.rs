//! The free space as a matrix-free stencil, for the multigrid's finest level.
//!
//! On a lattice every connection joins neuron `i` to `i + d` for one of a few fixed index offsets
//! `d` (±1, ±k₀, ±k₀k₁, ... on an axis-aligned lattice). When the free space has at most
//! [`MAX_OFFSETS`] distinct offsets, its Laplacian is stored as one bit mask per neuron (bit `k`
//! set when `i + offsets[k]` is an active neighbour of `i`): 2 bytes per neuron instead of the CSR
//! row (4 bytes per connection, 48 in 6-D), and the neighbours are read as a dozen sequential
//! streams the prefetcher follows instead of gathered through an index array. The masks
//! reproduce the CSR graph exactly (bits only where the CSR has the connection), so it is the same
//! operator; only the memory traffic of the finest level, which dominates a V-cycle, shrinks.
//!
//! **Layout.** Vectors are indexed by neuron (active or not), shifted by a zero margin of
//! [`Stencil::pad`] entries at both ends so that every `i + d` is in bounds: slot `pad + i` holds
//! neuron `i`. Inactive neurons and the margins hold zero and stay zero under every kernel (their
//! mask is empty, their degree zero); [`Stencil::scatter`] and [`Stencil::gather`] convert from and
//! to the compact slot order of [`FreeSpace`].

use crate::model::freespace::FreeSpace;

/// Most distinct offsets a stencil may have (6-D axis-aligned lattices have 12; the bit masks are
/// `u16`).
pub(crate) const MAX_OFFSETS: usize = 16;

/// `1 / degree`, indexed by the number of neighbours (zero for an isolated or inactive neuron, so
/// that the smoothers leave it at zero without a branch).
const INV_DEGREE: [f64; MAX_OFFSETS + 1] = {
    let mut t = [0.0; MAX_OFFSETS + 1];
    let mut k = 1;
    while k <= MAX_OFFSETS {
        t[k] = 1.0 / k as f64;
        k += 1;
    }
    t
};

/// A free space as neighbour bit masks over fixed neuron-index offsets (see the module docs).
#[derive(Debug, Clone)]
pub(crate) struct Stencil {
    /// Distinct neighbour offsets, ascending (negative first; the set is symmetric).
    offsets: Vec<isize>,
    /// Zero margin at each end of a vector: the largest `|offset|`.
    pad: usize,
    /// Neighbour bits per neuron (active or not).
    masks: Vec<u16>,
}

impl Stencil {
    /// The stencil of `space`, or `None` when its connections use more than [`MAX_OFFSETS`]
    /// distinct index offsets (e.g. a diagonal lattice in many dimensions, or a general graph).
    pub fn detect(space: &FreeSpace) -> Option<Stencil> {
        let mut offsets: Vec<isize> = Vec::new();
        for a in 0..space.len() {
            let i = space.neuron(a) as isize;
            for &b in space.neighbours(a) {
                let d = space.neuron(b as usize) as isize - i;
                if !offsets.contains(&d) {
                    if offsets.len() == MAX_OFFSETS {
                        return None;
                    }
                    offsets.push(d);
                }
            }
        }
        offsets.sort_unstable();
        let pad = offsets.iter().map(|d| d.unsigned_abs()).max().unwrap_or(0);
        let mut masks = vec![0u16; space.neurons()];
        for a in 0..space.len() {
            let i = space.neuron(a);
            let mut m = 0u16;
            for &b in space.neighbours(a) {
                let d = space.neuron(b as usize) as isize - i as isize;
                let k = offsets.binary_search(&d).expect("collected above");
                m |= 1 << k;
            }
            masks[i] = m;
        }
        Some(Stencil {
            offsets,
            pad,
            masks,
        })
    }

    /// Length of a vector in the stencil layout (neurons plus both margins).
    pub fn vec_len(&self) -> usize {
        self.masks.len() + 2 * self.pad
    }

    /// Number of distinct offsets.
    pub fn width(&self) -> usize {
        self.offsets.len()
    }

    /// Bytes held.
    pub fn heap_bytes(&self) -> usize {
        2 * self.masks.capacity() + 8 * self.offsets.capacity()
    }

    /// Writes compact `x` (slot order of `space`) into `full` (zero elsewhere).
    pub fn scatter(&self, space: &FreeSpace, x: &[f64], full: &mut [f64]) {
        full.fill(0.0);
        for (a, &v) in x.iter().enumerate() {
            full[self.pad + space.neuron(a)] = v;
        }
    }

    /// Reads `full` back into compact `x`.
    pub fn gather(&self, space: &FreeSpace, full: &[f64], x: &mut [f64]) {
        for (a, v) in x.iter_mut().enumerate() {
            *v = full[self.pad + space.neuron(a)];
        }
    }

    /// Adds `alpha · coarse[agg[a]]` to every active neuron (piecewise-constant prolongation).
    pub fn prolong_add(
        &self,
        space: &FreeSpace,
        agg: &[u32],
        alpha: f64,
        coarse: &[f64],
        x: &mut [f64],
    ) {
        for (a, &g) in agg.iter().enumerate() {
            x[self.pad + space.neuron(a)] += alpha * coarse[g as usize];
        }
    }

    /// `coarse[agg[a]] = Σ r` over the members of each aggregate (restriction, `Pᵀ r`).
    pub fn restrict(&self, space: &FreeSpace, agg: &[u32], r: &[f64], coarse: &mut [f64]) {
        coarse.fill(0.0);
        for (a, &g) in agg.iter().enumerate() {
            coarse[g as usize] += r[self.pad + space.neuron(a)];
        }
    }

    /// Subtracts the per-component mean over the active neurons.
    pub fn zero_mean(&self, space: &FreeSpace, x: &mut [f64]) {
        let mut sums = vec![0.0; space.component_count()];
        for a in 0..space.len() {
            sums[space.component(a)] += x[self.pad + space.neuron(a)];
        }
        for (s, n) in sums.iter_mut().zip(space.component_sizes()) {
            *s /= *n as f64;
        }
        for a in 0..space.len() {
            x[self.pad + space.neuron(a)] -= sums[space.component(a)];
        }
    }
}

/// Calls the const-generic kernel `$f::<K>` for the stencil's width (unrolled neighbour loops).
macro_rules! by_width {
    ($s:expr, $f:ident ( $($arg:expr),* )) => {
        match $s.offsets.len() {
            2 => $f::<2>($s, $($arg),*),
            4 => $f::<4>($s, $($arg),*),
            6 => $f::<6>($s, $($arg),*),
            8 => $f::<8>($s, $($arg),*),
            10 => $f::<10>($s, $($arg),*),
            12 => $f::<12>($s, $($arg),*),
            14 => $f::<14>($s, $($arg),*),
            _ => $f::<16>($s, $($arg),*),
        }
    };
}

/// `Σ_k [bit k of m] x[c + off[k]]` over the offsets `lo..hi` (four partial sums, no branches: a
/// cleared bit selects zero).
#[inline(always)]
fn masked_sum<const K: usize>(off: &[isize; K], m: u16, x: &[f64], c: usize, k0: usize) -> f64 {
    let mut s = [0.0f64; 4];
    for k in k0..K {
        let v = x[(c as isize + off[k]) as usize];
        s[k & 3] += if m & (1 << k) != 0 { v } else { 0.0 };
    }
    (s[0] + s[1]) + (s[2] + s[3])
}

/// The offsets as a fixed-size array (zero-filled beyond the stencil's width, whose bits are
/// never set).
#[inline(always)]
fn offsets<const K: usize>(s: &Stencil) -> [isize; K] {
    let mut o = [0isize; K];
    o[..s.offsets.len().min(K)].copy_from_slice(&s.offsets[..s.offsets.len().min(K)]);
    o
}

/// `Σ_k [bit k of m] x[c + off[k]]` over all offsets but `skip`.
#[inline(always)]
fn masked_sum_but<const K: usize>(
    off: &[isize; K],
    m: u16,
    x: &[f64],
    c: usize,
    skip: usize,
) -> f64 {
    let mut s = [0.0f64; 4];
    for k in 0..K {
        if k == skip {
            continue;
        }
        let v = x[(c as isize + off[k]) as usize];
        s[k & 3] += if m & (1 << k) != 0 { v } else { 0.0 };
    }
    (s[0] + s[1]) + (s[2] + s[3])
}

/// One Gauss–Seidel sweep, forward or backward. The neighbour just updated (offset −1 forward,
/// +1 backward; the middle of the sorted offsets) is carried in a register and added last: the
/// other neighbours' sum does not wait on it, so the loop-carried chain is one add and one multiply
/// instead of a store, a reload and the whole sum.
#[inline(always)]
fn gs_sweep_k<const K: usize, const FORWARD: bool>(s: &Stencil, b: &[f64], x: &mut [f64]) {
    let off = offsets::<K>(s);
    let p = s.pad;
    let w = s.offsets.len();
    let (near, step) = if FORWARD { (w / 2 - 1, -1) } else { (w / 2, 1) };
    if K != w || off[near] != step {
        // not an axis-aligned lattice with a unit stride: the plain sweep
        let mut sweep = |i: usize| {
            let m = s.masks[i];
            let c = p + i;
            let sum = masked_sum(&off, m, x, c, 0);
            x[c] = (b[c] + sum) * INV_DEGREE[m.count_ones() as usize];
        };
        if FORWARD {
            (0..s.masks.len()).for_each(&mut sweep);
        } else {
            (0..s.masks.len()).rev().for_each(&mut sweep);
        }
        return;
    }
    let bit = 1u16 << near;
    let mut step_one = |i: usize, prev: f64| {
        let m = s.masks[i];
        let c = p + i;
        let sum = masked_sum_but(&off, m, x, c, near);
        let v = (b[c] + sum + if m & bit != 0 { prev } else { 0.0 })
            * INV_DEGREE[m.count_ones() as usize];
        x[c] = v;
        v
    };
    let mut prev = 0.0;
    if FORWARD {
        for i in 0..s.masks.len() {
            prev = step_one(i, prev);
        }
    } else {
        for i in (0..s.masks.len()).rev() {
            prev = step_one(i, prev);
        }
    }
}

fn gs_forward_k<const K: usize>(s: &Stencil, b: &[f64], x: &mut [f64]) {
    gs_sweep_k::<K, true>(s, b, x)
}

fn gs_backward_k<const K: usize>(s: &Stencil, b: &[f64], x: &mut [f64]) {
    gs_sweep_k::<K, false>(s, b, x)
}

fn upper_apply_k<const K: usize>(s: &Stencil, x: &[f64], r: &mut [f64]) {
    let off = offsets::<K>(s);
    let p = s.pad;
    let first_up = s.offsets.len() / 2;
    for (i, &m) in s.masks.iter().enumerate() {
        let c = p + i;
        r[c] = masked_sum(&off, m, x, c, first_up);
    }
}

fn residual_k<const K: usize>(s: &Stencil, b: &[f64], x: &[f64], y: &mut [f64]) -> f64 {
    let off = offsets::<K>(s);
    let p = s.pad;
    let mut rr = 0.0;
    for (i, &m) in s.masks.iter().enumerate() {
        let c = p + i;
        let sum = masked_sum(&off, m, x, c, 0);
        let r = b[c] - (m.count_ones() as f64 * x[c] - sum);
        y[c] = r;
        rr += r * r;
    }
    rr
}

fn apply_k<const K: usize>(s: &Stencil, x: &[f64], y: &mut [f64]) {
    let off = offsets::<K>(s);
    let p = s.pad;
    for (i, &m) in s.masks.iter().enumerate() {
        let c = p + i;
        let sum = masked_sum(&off, m, x, c, 0);
        y[c] = m.count_ones() as f64 * x[c] - sum;
    }
}

impl Stencil {
    /// One forward (increasing neuron index) Gauss–Seidel sweep on `L x = b`: the same order as
    /// the CSR smoother's, since slots are numbered in neuron order.
    pub fn gs_forward(&self, b: &[f64], x: &mut [f64]) {
        by_width!(self, gs_forward_k(b, x))
    }

    /// One backward Gauss–Seidel sweep.
    pub fn gs_backward(&self, b: &[f64], x: &mut [f64]) {
        by_width!(self, gs_backward_k(b, x))
    }

    /// `r = U x` (the neighbours at positive offsets), the residual after one forward sweep from
    /// zero.
    pub fn upper_apply(&self, x: &[f64], r: &mut [f64]) {
        by_width!(self, upper_apply_k(x, r))
    }

    /// `y = b − L x`, returning `‖y‖²`.
    pub fn residual(&self, b: &[f64], x: &[f64], y: &mut [f64]) -> f64 {
        by_width!(self, residual_k(b, x, y))
    }

    /// `y = L x`.
    pub fn apply(&self, x: &[f64], y: &mut [f64]) {
        by_width!(self, apply_k(x, y))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::relax::tests::random_problem;

    /// The stencil is the CSR operator: same `L x` on random problems in 1–6 D.
    #[test]
    fn stencil_matches_csr() {
        for (dim, k) in [(1, 30), (2, 12), (3, 7), (4, 5), (5, 4), (6, 3)] {
            let (f, _) = random_problem(40 + dim as u64, dim, k);
            let s = Stencil::detect(&f).expect("a lattice is a stencil");
            assert_eq!(s.width(), 2 * dim);
            let x: Vec<f64> = (0..f.len()).map(|a| ((a * 37) % 11) as f64 - 5.0).collect();
            let mut y = vec![0.0; f.len()];
            f.laplacian_apply(&x, &mut y);
            let mut xf = vec![0.0; s.vec_len()];
            let mut yf = vec![0.0; s.vec_len()];
            s.scatter(&f, &x, &mut xf);
            s.apply(&xf, &mut yf);
            let mut y2 = vec![0.0; f.len()];
            s.gather(&f, &yf, &mut y2);
            assert_eq!(y, y2, "dim {dim}");
            // inactive neurons and margins stay zero
            let nz = yf.iter().filter(|v| **v != 0.0).count();
            assert!(nz <= f.len());
        }
    }
}
