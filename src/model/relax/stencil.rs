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
//! mask is empty, their degree zero) but the prolongation, which streams all neurons and may leave
//! a finite value at an inactive one until the backward sweep that follows rewrites it to zero
//! (no kernel reads it: its bit is clear in every mask); [`Stencil::scatter`] and
//! [`Stencil::gather`] convert from and to the compact slot order of [`FreeSpace`].
//!
//! **Vector kernels.** Where the CPU has AVX2 and FMA (detected at run time), the product, the
//! residual, the sweeps and the fused restriction run four neurons a vector (`avx2.rs`); the
//! scalar kernels here are the fallback and the tests' reference.

use super::par::{join, split};
use crate::model::freespace::FreeSpace;

#[cfg(target_arch = "x86_64")]
mod avx2;

/// Most distinct offsets a stencil may have (6-D axis-aligned lattices have 12, 7-D ones 14; the
/// bit masks are `u16`).
pub(crate) const MAX_OFFSETS: usize = 14;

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

/// The number of neighbours as a float, indexed by itself (for the vector kernels' lookups).
const DEGREE: [f64; MAX_OFFSETS + 1] = {
    let mut t = [0.0; MAX_OFFSETS + 1];
    let mut k = 1;
    while k <= MAX_OFFSETS {
        t[k] = k as f64;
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
    /// A two-colouring of the active neurons (red, black: every connection joins the two
    /// colours), when the graph is bipartite as every axis-aligned lattice is. Then a half-sweep
    /// of Gauss–Seidel over one colour has no dependencies (see [`Stencil::red_black_forward`]).
    colours: Option<[Vec<u32>; 2]>,
    /// The CPU has the vector kernels' instructions (`avx2.rs`).
    simd: bool,
    /// The lexicographic Gauss–Seidel sweep can be blocked by four: a unit stride at the middle
    /// offsets, every other offset at least 4 away.
    blockable: bool,
}

impl Stencil {
    /// The stencil of `space`, or `None` when its connections use more than [`MAX_OFFSETS`]
    /// distinct index offsets (e.g. a diagonal lattice in many dimensions, or a general graph).
    /// With `colour`, also a two-colouring for the red-black smoother (when there is one).
    pub fn detect(space: &FreeSpace, colour: bool) -> Option<Stencil> {
        // one pass: offsets numbered in order of discovery, bits set by that number, renumbered in
        // ascending order at the end; a neighbour list's t-th entry usually has the offset the
        // previous list's t-th had (lattices list neighbours in a fixed order), so that is tried
        // first
        let mut found: Vec<isize> = Vec::new();
        let mut guess = [0usize; MAX_OFFSETS];
        let mut masks = vec![0u16; space.neurons()];
        for a in 0..space.len() {
            let i = space.neuron(a);
            let mut m = 0u16;
            for (t, &b) in space.neighbours(a).iter().enumerate() {
                let d = space.neuron(b as usize) as isize - i as isize;
                let g = guess.get(t).copied().unwrap_or(0);
                let k = if found.get(g) == Some(&d) {
                    g
                } else if let Some(k) = found.iter().position(|&e| e == d) {
                    k
                } else if found.len() < MAX_OFFSETS {
                    found.push(d);
                    found.len() - 1
                } else {
                    return None;
                };
                if t < MAX_OFFSETS {
                    guess[t] = k;
                }
                m |= 1 << k;
            }
            masks[i] = m;
        }
        let mut offsets = found.clone();
        offsets.sort_unstable();
        // bit k of discovery order → bit rank[k] of ascending order
        let rank: Vec<usize> = found
            .iter()
            .map(|d| offsets.binary_search(d).expect("same set"))
            .collect();
        if rank.iter().enumerate().any(|(k, &r)| k != r) {
            for m in masks.iter_mut().filter(|m| **m != 0) {
                let mut out = 0u16;
                for (k, &r) in rank.iter().enumerate() {
                    out |= ((*m >> k) & 1) << r;
                }
                *m = out;
            }
        }
        let pad = offsets.iter().map(|d| d.unsigned_abs()).max().unwrap_or(0);
        let colours = if colour { two_colouring(space) } else { None };
        let w = offsets.len();
        let blockable = w >= 2
            && offsets[w / 2 - 1] == -1
            && offsets[w / 2] == 1
            && offsets
                .iter()
                .all(|d| d.unsigned_abs() == 1 || d.unsigned_abs() >= 4);
        #[cfg(target_arch = "x86_64")]
        let simd = avx2::available();
        #[cfg(not(target_arch = "x86_64"))]
        let simd = false;
        Some(Stencil {
            offsets,
            pad,
            masks,
            colours,
            simd,
            blockable,
        })
    }

    /// Whether the red-black smoother is available (the graph is bipartite).
    pub fn has_colours(&self) -> bool {
        self.colours.is_some()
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
        2 * self.masks.capacity()
            + 8 * self.offsets.capacity()
            + self
                .colours
                .as_ref()
                .map_or(0, |[r, b]| 4 * (r.capacity() + b.capacity()))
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

    /// The aggregate of every neuron (the stencil layout's order, without the margins) from the
    /// aggregate of every slot of `space`; inactive neurons get aggregate 0, which the kernels
    /// below may touch harmlessly (see there).
    pub fn aggregates_by_neuron(&self, space: &FreeSpace, agg: &[u32]) -> Vec<u32> {
        let mut out = vec![0u32; self.masks.len()];
        for (a, &g) in agg.iter().enumerate() {
            out[space.neuron(a)] = g;
        }
        out
    }

    /// Adds `alpha · coarse[agg[i]]` to every neuron (piecewise-constant prolongation, streamed
    /// in neuron order). Inactive neurons get a finite value too; the backward sweep that
    /// follows every prolongation rewrites them to zero (their degree is zero), and no kernel
    /// reads them meanwhile (their bits are clear in every mask).
    pub fn prolong_add(&self, agg: &[u32], alpha: f64, coarse: &[f64], x: &mut [f64]) {
        assert_eq!(agg.len(), self.masks.len());
        for (xi, &g) in x[self.pad..self.pad + agg.len()].iter_mut().zip(agg) {
            *xi += alpha * coarse[g as usize];
        }
    }

    /// `coarse[agg[i]] = Σ r` over the neurons of each aggregate (restriction, `Pᵀ r`; `r` is
    /// zero at inactive neurons).
    pub fn restrict(&self, agg: &[u32], r: &[f64], coarse: &mut [f64]) {
        assert_eq!(agg.len(), self.masks.len());
        coarse.fill(0.0);
        for (ri, &g) in r[self.pad..self.pad + agg.len()].iter().zip(agg) {
            coarse[g as usize] += ri;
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

/// Lattice extents behind a stencil's offsets: `(strides, extents)` when the positive offsets are
/// the strides of an axis-aligned lattice of `neurons` (each a multiple of the previous, the
/// first 1), else `None`.
fn lattice_shape(offsets: &[isize], neurons: usize) -> Option<(Vec<usize>, Vec<usize>)> {
    let strides: Vec<usize> = offsets
        .iter()
        .filter(|&&d| d > 0)
        .map(|&d| d as usize)
        .collect();
    if strides.first() != Some(&1) {
        return None;
    }
    let mut extents = Vec::with_capacity(strides.len());
    for (d, &st) in strides.iter().enumerate() {
        let next = strides.get(d + 1).copied().unwrap_or(neurons);
        if next % st != 0 || next / st < 2 {
            return None;
        }
        extents.push(next / st);
    }
    Some((strides, extents))
}

impl Stencil {
    /// Box aggregates for the first coarsening of a lattice of 4 or more dimensions: the lattice
    /// cut into boxes two cells wide along the `h` longest axes (one cell along the others), `2^h`
    /// ≥ 2·dim + 1, each box's active neurons split into their connected pieces; returns (aggregate
    /// of every slot of `space`, number of aggregates), or `None` when the stencil is not an
    /// axis-aligned lattice of 4+ dimensions. In 6-D a box of 2⁴ cells keeps each neuron tied to
    /// 4 others inside it, where greedy aggregation's stars (a root and its 12 neighbours) leave
    /// 11 of a leaf's 12 ties cut; the coarse graph is again a lattice (12 neighbours, not ~35).
    pub fn box_aggregates(&self, space: &FreeSpace) -> Option<(Vec<u32>, usize)> {
        let (strides, extents) = lattice_shape(&self.offsets, space.neurons())?;
        let dim = extents.len();
        if dim < 4 || self.offsets.len() != 2 * dim {
            return None;
        }
        let mut h = 0;
        while (1usize << h) < 2 * dim + 1 {
            h += 1;
        }
        let mut order: Vec<usize> = (0..dim).collect();
        order.sort_by_key(|&d| std::cmp::Reverse(extents[d]));
        let mut halve = vec![false; dim];
        for &d in order.iter().take(h) {
            halve[d] = true;
        }
        let box_of = |i: usize| {
            let mut key = 0usize;
            let mut scale = 1usize;
            for d in 0..dim {
                let x = (i / strides[d]) % extents[d];
                let (x, e) = if halve[d] {
                    (x / 2, extents[d].div_ceil(2))
                } else {
                    (x, extents[d])
                };
                key += x * scale;
                scale *= e;
            }
            key
        };
        let boxes: Vec<usize> = (0..space.len()).map(|a| box_of(space.neuron(a))).collect();
        // connected pieces of each box, numbered in slot order (a depth-first walk inside the box)
        let mut agg = vec![u32::MAX; space.len()];
        let mut count = 0u32;
        let mut stack = Vec::new();
        for a in 0..space.len() {
            if agg[a] != u32::MAX {
                continue;
            }
            let key = boxes[a];
            agg[a] = count;
            stack.push(a as u32);
            while let Some(v) = stack.pop() {
                for &w in space.neighbours(v as usize) {
                    if agg[w as usize] == u32::MAX && boxes[w as usize] == key {
                        agg[w as usize] = count;
                        stack.push(w);
                    }
                }
            }
            count += 1;
        }
        Some((agg, count as usize))
    }
}

/// The neurons of each colour of a two-colouring of `space` (ascending), or `None` when the graph
/// has an odd cycle.
fn two_colouring(space: &FreeSpace) -> Option<[Vec<u32>; 2]> {
    let n = space.len();
    let mut colour = vec![u8::MAX; n];
    let mut stack = Vec::new();
    for s in 0..n {
        if colour[s] != u8::MAX {
            continue;
        }
        colour[s] = 0;
        stack.push(s as u32);
        while let Some(v) = stack.pop() {
            let cv = colour[v as usize];
            for &w in space.neighbours(v as usize) {
                let cw = &mut colour[w as usize];
                if *cw == u8::MAX {
                    *cw = 1 - cv;
                    stack.push(w);
                } else if *cw == cv {
                    return None;
                }
            }
        }
    }
    let mut lists = [Vec::new(), Vec::new()];
    for (a, &c) in colour.iter().enumerate() {
        lists[c as usize].push(space.neuron(a) as u32);
    }
    Some(lists)
}

/// Calls the const-generic kernel `$f::<K>` for the stencil's width (unrolled neighbour loops).
macro_rules! by_width {
    ($s:expr, $f:ident ( $($arg:expr),* )) => {
        match $s.offsets.len() {
            2 => $f::<2>($s, $($arg),*),
            12 => $f::<12>($s, $($arg),*),
            4 => $f::<4>($s, $($arg),*),
            6 => $f::<6>($s, $($arg),*),
            8 => $f::<8>($s, $($arg),*),
            10 => $f::<10>($s, $($arg),*),
            _ => $f::<14>($s, $($arg),*),
        }
    };
}

/// `v` when bit `k` of `m` is set, else zero, by masking the bits: an `if` here compiles to a
/// branch that obstacles make unpredictable (measured: the Gauss–Seidel sweep ran 2–3× slower).
#[inline(always)]
fn select(m: u16, k: usize, v: f64) -> f64 {
    f64::from_bits(v.to_bits() & 0u64.wrapping_sub(((m >> k) & 1) as u64))
}

/// `Σ_k [bit k of m] x[c + off[k]]` over the offsets `ks` (four partial sums, no branches: a
/// cleared bit selects zero, so clearing bits leaves offsets out).
#[inline(always)]
fn masked_sum<const K: usize>(
    off: &[isize; K],
    m: u16,
    x: &[f64],
    c: usize,
    ks: std::ops::Range<usize>,
) -> f64 {
    let mut s = [0.0f64; 4];
    for k in ks {
        s[k & 3] += select(m, k, x[(c as isize + off[k]) as usize]);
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

/// One Gauss–Seidel sweep, forward or backward; returns `b · x` after a backward one (zero after
/// a forward one). The neighbour just updated (offset −1 forward, +1 backward; the middle of the
/// sorted offsets) is carried in a register and added last: the other neighbours' sum does not
/// wait on it, so the loop-carried chain is one add and one multiply instead of a store, a reload
/// and the whole sum. With `FROM_ZERO` (forward only) the field is taken as zero on entry: the
/// upper neighbours are not read, and every neuron is written.
#[inline(always)]
fn gs_sweep_k<const K: usize, const FORWARD: bool, const FROM_ZERO: bool>(
    s: &Stencil,
    b: &[f64],
    x: &mut [f64],
) -> f64 {
    let off = offsets::<K>(s);
    let p = s.pad;
    let w = s.offsets.len();
    let (near, step) = if FORWARD { (w / 2 - 1, -1) } else { (w / 2, 1) };
    let mut bx = 0.0;
    if K != w || off[near] != step {
        // not an axis-aligned lattice with a unit stride: the plain sweep
        let mut sweep = |i: usize| {
            let m = s.masks[i];
            let c = p + i;
            let sum = if FROM_ZERO {
                masked_sum(&off, m, x, c, 0..w / 2)
            } else {
                masked_sum(&off, m, x, c, 0..K)
            };
            x[c] = (b[c] + sum) * INV_DEGREE[m.count_ones() as usize];
            if !FORWARD {
                bx += b[c] * x[c];
            }
        };
        if FORWARD {
            (0..s.masks.len()).for_each(&mut sweep);
        } else {
            (0..s.masks.len()).rev().for_each(&mut sweep);
        }
        return bx;
    }
    let mut step_one = |i: usize, prev: f64| {
        let m = s.masks[i];
        let c = p + i;
        let sum = if FROM_ZERO {
            masked_sum(&off, m, x, c, 0..near)
        } else {
            masked_sum(&off, m & !(1 << near), x, c, 0..K)
        };
        let v = (b[c] + sum + select(m, near, prev)) * INV_DEGREE[m.count_ones() as usize];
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
            bx += b[p + i] * prev;
        }
    }
    bx
}

/// Whether the vector kernels of `avx2.rs` may run (and, for Gauss–Seidel, be blocked by four) on
/// `s` with the width `K` it is dispatched at.
#[inline(always)]
fn vector_gs<const K: usize>(s: &Stencil) -> bool {
    s.simd && s.blockable && K == s.offsets.len()
}

fn gs_forward_k<const K: usize>(s: &Stencil, b: &[f64], x: &mut [f64]) {
    #[cfg(target_arch = "x86_64")]
    if vector_gs::<K>(s) {
        // SAFETY: the CPU has the features (`simd`), the lengths are checked by the caller
        return unsafe { avx2::gs_forward::<K, false>(s, b, x) };
    }
    gs_sweep_k::<K, true, false>(s, b, x);
}

fn gs_forward_from_zero_k<const K: usize>(s: &Stencil, b: &[f64], x: &mut [f64]) {
    #[cfg(target_arch = "x86_64")]
    if vector_gs::<K>(s) {
        // SAFETY: as in `gs_forward_k`
        return unsafe { avx2::gs_forward::<K, true>(s, b, x) };
    }
    gs_sweep_k::<K, true, true>(s, b, x);
}

fn gs_forward_from_zero_restrict_k<const K: usize>(
    s: &Stencil,
    b: &[f64],
    x: &mut [f64],
    agg: &[u32],
    coarse: &mut [f64],
) {
    #[cfg(target_arch = "x86_64")]
    if vector_gs::<K>(s) {
        // SAFETY: as in `gs_forward_k`; `agg` has one entry per neuron and its values index
        // `coarse` (checked by the caller)
        return unsafe { avx2::gs_forward_from_zero_restrict::<K>(s, b, x, agg, coarse) };
    }
    gs_sweep_k::<K, true, true>(s, b, x);
    upper_restrict_k::<K>(s, agg, x, coarse);
}

fn gs_backward_k<const K: usize>(s: &Stencil, b: &[f64], x: &mut [f64]) -> f64 {
    #[cfg(target_arch = "x86_64")]
    if vector_gs::<K>(s) {
        // SAFETY: as in `gs_forward_k`
        return unsafe { avx2::gs_backward::<K>(s, b, x) };
    }
    gs_sweep_k::<K, false, false>(s, b, x)
}

fn upper_restrict_k<const K: usize>(s: &Stencil, agg: &[u32], x: &[f64], coarse: &mut [f64]) {
    #[cfg(target_arch = "x86_64")]
    if s.simd {
        // SAFETY: as in `gs_forward_k`
        return unsafe { avx2::upper_restrict::<K>(s, agg, x, coarse) };
    }
    let off = offsets::<K>(s);
    let first_up = s.offsets.len() / 2;
    for (i, (&m, &g)) in s.masks.iter().zip(agg).enumerate() {
        coarse[g as usize] += masked_sum(&off, m, x, s.pad + i, first_up..K);
    }
}

/// What one pass over the Laplacian writes at each neuron `c`: the residual `b − L x` (summing
/// its squares) or the product `L x` (summing `x_c (L x)_c`).
#[derive(Clone, Copy)]
pub(super) enum Pass<'a> {
    /// `b − L x`, returning `‖b − L x‖²`.
    Residual(&'a [f64]),
    /// `L x`, returning `x · L x`.
    Apply,
}

/// The pass over neurons `range` (`y[c − base]` written), vectorized when the CPU allows.
fn pass_k<const K: usize>(
    s: &Stencil,
    pass: Pass<'_>,
    range: std::ops::Range<usize>,
    x: &[f64],
    y: &mut [f64],
    base: usize,
) -> f64 {
    // the vector pass leaves fewer than four neurons to this one, which then runs scalar
    #[cfg(target_arch = "x86_64")]
    if s.simd && range.len() >= 4 {
        // SAFETY: as in `gs_forward_k`; `y` covers `range` shifted by `base` (the callers split)
        return unsafe { avx2::pass::<K>(s, pass, range, x, y, base) };
    }
    match pass {
        Pass::Residual(b) => map_laplacian_k::<K>(s, range, x, y, base, |c, lx| {
            let r = b[c] - lx;
            (r, r * r)
        }),
        Pass::Apply => map_laplacian_k::<K>(s, range, x, y, base, |c, lx| (lx, x[c] * lx)),
    }
}

/// Over neurons `range`: `(y[c − base], term) = f(c, (L x)_c)`, returning the sum of the terms.
#[inline(always)]
fn map_laplacian_k<const K: usize>(
    s: &Stencil,
    range: impl Iterator<Item = usize>,
    x: &[f64],
    y: &mut [f64],
    base: usize,
    f: impl Fn(usize, f64) -> (f64, f64),
) -> f64 {
    let off = offsets::<K>(s);
    let p = s.pad;
    let mut total = 0.0;
    for i in range {
        let m = s.masks[i];
        let c = p + i;
        let sum = masked_sum(&off, m, x, c, 0..K);
        let (v, term) = f(c, m.count_ones() as f64 * x[c] - sum);
        y[c - base] = v;
        total += term;
    }
    total
}

/// The field shared by the two threads of a red-black half-sweep: each writes only its own
/// neurons of the colour being relaxed and reads only neighbours of the other colour, which
/// nobody writes during the half-sweep, so the accesses never conflict; raw pointers because safe
/// Rust cannot express "disjoint writes, reads of the rest" on one slice.
#[derive(Clone, Copy)]
struct Field {
    ptr: *mut f64,
}

// SAFETY: see the type's docs: concurrent users write disjoint neurons of one colour and read only
// the other colour's.
unsafe impl Send for Field {}
unsafe impl Sync for Field {}

/// One Gauss–Seidel half-sweep over the neurons `list` of one colour (their neighbours all have
/// the other colour, so the updates are independent of each other).
///
/// # Safety
/// `x` must point to a vector of [`Stencil::vec_len`] entries, and no other thread may write the
/// neighbours of `list` or read `list`'s neurons meanwhile.
unsafe fn half_sweep_k<const K: usize, const FROM_ZERO: bool>(
    s: &Stencil,
    list: &[u32],
    b: &[f64],
    x: Field,
) {
    let off = offsets::<K>(s);
    let p = s.pad;
    for &i in list {
        let m = s.masks[i as usize];
        let c = p + i as usize;
        let mut acc = [0.0f64; 4];
        // from a zero field the neighbours contribute nothing (and need not be read)
        for k in 0..if FROM_ZERO { 0 } else { K } {
            // in bounds: p ≤ c < p + neurons and |off[k]| ≤ p
            let v = unsafe { *x.ptr.offset(c as isize + off[k]) };
            acc[k & 3] += select(m, k, v);
        }
        let sum = (acc[0] + acc[1]) + (acc[2] + acc[3]);
        unsafe { *x.ptr.add(c) = (b[c] + sum) * INV_DEGREE[m.count_ones() as usize] };
    }
}

/// [`half_sweep_k`] for [`by_width`]'s calling convention.
fn run_half<const K: usize>(s: &Stencil, list: &[u32], b: &[f64], x: Field) {
    // SAFETY: only called from `Stencil::half_sweep`, which checks the length and splits one
    // colour's list
    unsafe { half_sweep_k::<K, false>(s, list, b, x) }
}

/// [`run_half`] when the field is zero before the half-sweep.
fn run_half_from_zero<const K: usize>(s: &Stencil, list: &[u32], b: &[f64], x: Field) {
    // SAFETY: as for `run_half`
    unsafe { half_sweep_k::<K, true>(s, list, b, x) }
}

/// `y[c − base] = b − L x` at the neurons `list` (c their stencil-layout slots).
fn residual_on_k<const K: usize>(
    s: &Stencil,
    list: &[u32],
    b: &[f64],
    x: &[f64],
    y: &mut [f64],
    base: usize,
) {
    let neurons = list.iter().map(|&i| i as usize);
    map_laplacian_k::<K>(s, neurons, x, y, base, |c, lx| (b[c] - lx, 0.0));
}

impl Stencil {
    /// A half-sweep over `list`, split over `threads`.
    fn half_sweep(&self, threads: usize, list: &[u32], b: &[f64], x: &mut [f64], from_zero: bool) {
        assert!(x.len() >= self.vec_len() && b.len() >= self.vec_len());
        let field = Field {
            ptr: x.as_mut_ptr(),
        };
        let run = |l: &[u32]| {
            // x has vec_len entries (asserted); the halves of one colour's list write disjoint
            // neurons and read only the other colour (see `Field`)
            if from_zero {
                by_width!(self, run_half_from_zero(l, b, field))
            } else {
                by_width!(self, run_half(l, b, field))
            }
        };
        if split(threads, list.len()) {
            let (l0, l1) = list.split_at(list.len() / 2);
            join(|| run(l0), || run(l1));
        } else {
            run(list);
        }
    }

    /// One red-black Gauss–Seidel sweep (red, then black); needs [`has_colours`](Self::has_colours).
    /// With `from_zero` the field is taken as zero on entry whatever `x` holds at the active
    /// neurons (every active neuron is written; inactive ones and the margins must hold zero).
    pub fn red_black_forward(&self, threads: usize, b: &[f64], x: &mut [f64], from_zero: bool) {
        let [red, black] = self.colours.as_ref().expect("a two-colouring");
        self.half_sweep(threads, red, b, x, from_zero);
        self.half_sweep(threads, black, b, x, false);
    }

    /// The adjoint sweep (black, then red), so that a V-cycle with [`red_black_forward`] before
    /// and this after the coarse correction is symmetric.
    ///
    /// [`red_black_forward`]: Self::red_black_forward
    pub fn red_black_backward(&self, threads: usize, b: &[f64], x: &mut [f64]) {
        let [red, black] = self.colours.as_ref().expect("a two-colouring");
        self.half_sweep(threads, black, b, x, false);
        self.half_sweep(threads, red, b, x, false);
    }

    /// `r = b − L x` right after a [`red_black_forward`](Self::red_black_forward) sweep: the black
    /// neurons were just relaxed, so their residual is zero (to rounding) and only the red ones
    /// are computed.
    pub fn residual_after_red_black(&self, threads: usize, b: &[f64], x: &[f64], r: &mut [f64]) {
        let [red, black] = self.colours.as_ref().expect("a two-colouring");
        for &i in black {
            r[self.pad + i as usize] = 0.0;
        }
        if split(threads, red.len()) {
            let (l0, l1) = red.split_at(red.len() / 2);
            let base = self.pad + l1[0] as usize;
            let (r0, r1) = r.split_at_mut(base);
            join(
                || by_width!(self, residual_on_k(l0, b, x, r0, 0)),
                || by_width!(self, residual_on_k(l1, b, x, r1, base)),
            );
        } else {
            by_width!(self, residual_on_k(red, b, x, r, 0));
        }
    }

    /// Asserts the lengths the kernels (the vector ones without bounds checks) rely on.
    fn check(&self, a: &[f64], b: &[f64]) {
        assert!(a.len() == self.vec_len() && b.len() == self.vec_len());
    }

    /// One forward (increasing neuron index) Gauss–Seidel sweep on `L x = b`: the same order as
    /// the CSR smoother's, since slots are numbered in neuron order.
    pub fn gs_forward(&self, b: &[f64], x: &mut [f64]) {
        self.check(b, x);
        by_width!(self, gs_forward_k(b, x))
    }

    /// [`gs_forward`](Self::gs_forward) from a zero field, whatever `x` holds at the active
    /// neurons (all are written; only the lower neighbours are read, at half the cost).
    pub fn gs_forward_from_zero(&self, b: &[f64], x: &mut [f64]) {
        self.check(b, x);
        by_width!(self, gs_forward_from_zero_k(b, x))
    }

    /// [`gs_forward_from_zero`](Self::gs_forward_from_zero) followed by
    /// [`upper_restrict`](Self::upper_restrict), in one pass where the CPU allows.
    pub fn gs_forward_from_zero_restrict(
        &self,
        b: &[f64],
        x: &mut [f64],
        agg: &[u32],
        coarse: &mut [f64],
    ) {
        self.check(b, x);
        assert_eq!(agg.len(), self.masks.len());
        assert!(agg.iter().all(|&g| (g as usize) < coarse.len()));
        coarse.fill(0.0);
        by_width!(self, gs_forward_from_zero_restrict_k(b, x, agg, coarse))
    }

    /// One backward Gauss–Seidel sweep; returns `b · x` after it.
    pub fn gs_backward(&self, b: &[f64], x: &mut [f64]) -> f64 {
        self.check(b, x);
        by_width!(self, gs_backward_k(b, x))
    }

    /// [`restrict`](Self::restrict) of `U x`, the residual after one forward sweep from zero,
    /// without storing it (`U`: the neighbours at positive offsets).
    /// (The V-cycle uses it fused into the sweep; kept for the tests and the kernel probe.)
    #[cfg(test)]
    pub fn upper_restrict(&self, agg: &[u32], x: &[f64], coarse: &mut [f64]) {
        assert!(agg.len() == self.masks.len() && x.len() == self.vec_len());
        coarse.fill(0.0);
        by_width!(self, upper_restrict_k(agg, x, coarse))
    }

    /// `y = b − L x`, returning `‖y‖²`, split over `threads`.
    pub fn residual(&self, threads: usize, b: &[f64], x: &[f64], y: &mut [f64]) -> f64 {
        self.check(b, x);
        self.pass(threads, Pass::Residual(b), x, y)
    }

    /// `y = L x`, split over `threads`; returns `x · y` (the conjugate-gradient step needs it).
    pub fn apply(&self, threads: usize, x: &[f64], y: &mut [f64]) -> f64 {
        self.pass(threads, Pass::Apply, x, y)
    }

    fn pass(&self, threads: usize, pass: Pass<'_>, x: &[f64], y: &mut [f64]) -> f64 {
        self.check(x, y);
        let n = self.masks.len();
        if split(threads, n) {
            let m = n / 2;
            let (y0, y1) = y.split_at_mut(self.pad + m);
            let base = self.pad + m;
            let (a, c) = join(
                || by_width!(self, pass_k(pass, 0..m, x, y0, 0)),
                || by_width!(self, pass_k(pass, m..n, x, y1, base)),
            );
            a + c
        } else {
            by_width!(self, pass_k(pass, 0..n, x, y, 0))
        }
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
            let s = Stencil::detect(&f, true).expect("a lattice is a stencil");
            assert!(s.has_colours());
            assert_eq!(s.width(), 2 * dim);
            let x: Vec<f64> = (0..f.len()).map(|a| ((a * 37) % 11) as f64 - 5.0).collect();
            let mut y = vec![0.0; f.len()];
            f.laplacian_apply(&x, &mut y);
            let mut xf = vec![0.0; s.vec_len()];
            let mut yf = vec![0.0; s.vec_len()];
            s.scatter(&f, &x, &mut xf);
            s.apply(1, &xf, &mut yf);
            let mut y2 = vec![0.0; f.len()];
            s.gather(&f, &yf, &mut y2);
            assert_eq!(y, y2, "dim {dim}");
            // inactive neurons and margins stay zero
            let nz = yf.iter().filter(|v| **v != 0.0).count();
            assert!(nz <= f.len());
        }
    }

    /// The vector kernels (when the CPU has them) agree with the scalar ones to rounding, in 1–6
    /// D, blockable lattices (every offset but ±1 at least 4) and not, and on fewer neurons than one
    /// vector holds (the scalar tail alone).
    #[test]
    fn vector_kernels_match_scalar() {
        for (dim, k) in [
            (1, 3),
            (1, 37),
            (2, 13),
            (3, 7),
            (4, 5),
            (5, 4),
            (6, 4),
            (6, 3),
        ] {
            let (f, _) = random_problem(60 + dim as u64, dim, k);
            let v = Stencil::detect(&f, false).unwrap();
            let mut s = v.clone();
            s.simd = false;
            let n = v.vec_len();
            let fill = |seed: usize| {
                let mut x = vec![0.0; n];
                let c: Vec<f64> = (0..f.len())
                    .map(|a| ((a * seed) % 13) as f64 * 0.37 - 2.0)
                    .collect();
                v.scatter(&f, &c, &mut x);
                x
            };
            let (b, x0) = (fill(31), fill(17));
            let close = |a: &[f64], c: &[f64]| {
                let scale = c.iter().fold(1.0f64, |m, e| m.max(e.abs()));
                a.iter().zip(c).all(|(p, q)| (p - q).abs() <= 1e-12 * scale)
            };
            let (mut y1, mut y2) = (vec![0.0; n], vec![0.0; n]);
            let (d1, d2) = (v.apply(1, &x0, &mut y1), s.apply(1, &x0, &mut y2));
            assert!(
                close(&y1, &y2) && (d1 - d2).abs() <= 1e-9 * d2.abs().max(1.0),
                "apply {dim}"
            );
            let (r1, r2) = (
                v.residual(1, &b, &x0, &mut y1),
                s.residual(1, &b, &x0, &mut y2),
            );
            assert!(
                close(&y1, &y2) && (r1 - r2).abs() <= 1e-9 * r2.max(1.0),
                "residual {dim}"
            );
            let agg: Vec<u32> = (0..v.masks.len()).map(|i| (i % 7) as u32).collect();
            let (mut c1, mut c2) = (vec![0.0; 7], vec![0.0; 7]);
            v.upper_restrict(&agg, &x0, &mut c1);
            s.upper_restrict(&agg, &x0, &mut c2);
            assert!(close(&c1, &c2), "upper {dim}");
            let (mut x1, mut x2) = (x0.clone(), x0.clone());
            v.gs_forward(&b, &mut x1);
            s.gs_forward(&b, &mut x2);
            assert!(close(&x1, &x2), "forward {dim}");
            let (e1, e2) = (v.gs_backward(&b, &mut x1), s.gs_backward(&b, &mut x2));
            assert!(
                close(&x1, &x2) && (e1 - e2).abs() <= 1e-9 * e2.abs().max(1.0),
                "backward {dim}"
            );
            let direct: f64 = b.iter().zip(&x2).map(|(p, q)| p * q).sum();
            assert!(
                (e2 - direct).abs() <= 1e-9 * direct.abs().max(1.0),
                "b·x {dim}"
            );
            let (mut q1, mut q2) = (x0.clone(), x0.clone());
            let (mut c3, mut c4) = (vec![0.0; 7], vec![0.0; 7]);
            v.gs_forward_from_zero_restrict(&b, &mut q1, &agg, &mut c3);
            s.gs_forward_from_zero(&b, &mut q2);
            s.upper_restrict(&agg, &q2, &mut c4);
            assert!(
                close(&q1, &q2) && close(&c3, &c4),
                "from zero + restrict {dim}"
            );
            // from zero: whatever the field held before
            let mut z = vec![0.0; n];
            s.gs_forward(&b, &mut z);
            let (mut z1, mut z2) = (x0.clone(), x0.clone());
            v.gs_forward_from_zero(&b, &mut z1);
            s.gs_forward_from_zero(&b, &mut z2);
            assert!(close(&z1, &z) && close(&z2, &z), "from zero {dim}");
        }
    }

    /// Box aggregates cover every slot with connected aggregates of at most `2^h` neurons, only
    /// from 4 dimensions on.
    #[test]
    fn box_aggregates_are_connected_pieces() {
        for (dim, k) in [(2, 12), (3, 6), (4, 5), (5, 4), (6, 4)] {
            let (f, _) = random_problem(80 + dim as u64, dim, k);
            let s = Stencil::detect(&f, false).unwrap();
            let Some((agg, count)) = s.box_aggregates(&f) else {
                assert!(dim < 4, "dim {dim}");
                continue;
            };
            assert!(dim >= 4);
            let mut size = vec![0usize; count];
            for &g in &agg {
                size[g as usize] += 1;
            }
            assert!(size.iter().all(|&n| (1..=16).contains(&n)), "dim {dim}");
            // each aggregate is reached from its first member without leaving it
            let mut seen = vec![false; f.len()];
            let mut reached = vec![0usize; count];
            for a in 0..f.len() {
                if seen[a] || reached[agg[a] as usize] > 0 {
                    continue;
                }
                let mut stack = vec![a];
                seen[a] = true;
                while let Some(v) = stack.pop() {
                    reached[agg[v] as usize] += 1;
                    for &w in f.neighbours(v) {
                        let w = w as usize;
                        if !seen[w] && agg[w] == agg[v] {
                            seen[w] = true;
                            stack.push(w);
                        }
                    }
                }
            }
            assert_eq!(reached, size, "dim {dim}");
        }
    }
}
