//! AVX2 + FMA versions of the stencil's hot kernels, four consecutive neurons per vector.
//!
//! The scalar kernels spend most of their time turning mask bits into selectors, one neighbour
//! at a time; here one compare selects a neighbour for four neurons, and the four neighbours at
//! one offset are one unaligned load. Gauss–Seidel keeps its lexicographic order: within a block
//! of four only the unit-stride neighbour just updated is a dependency (every other offset is at
//! least 4 away, checked by the caller), so the rest of the sum is vectorized and the chain
//! `x_i = a_i + c_i x_{i∓1}` is one fused multiply-add per neuron. Results equal the scalar
//! kernels' up to the order of the floating-point sums.
//!
//! Every function here is `unsafe`: it must only be called when the CPU has AVX2 and FMA
//! ([`available`]), with vectors of [`Stencil::vec_len`] entries (asserted by the callers).

use super::{Stencil, DEGREE, INV_DEGREE};
use std::arch::x86_64::*;

/// Whether the CPU has AVX2 and FMA (the detection is cached by the standard library).
#[inline]
pub(super) fn available() -> bool {
    is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma")
}

/// The masks of neurons `i..i + 4`, one per 64-bit lane.
#[inline(always)]
unsafe fn masks4(s: &Stencil, i: usize) -> __m256i {
    _mm256_cvtepu16_epi64(_mm_loadl_epi64(s.masks.as_ptr().add(i) as *const __m128i))
}

/// All-ones in the lanes whose mask has bit `k`.
#[inline(always)]
unsafe fn sel(m: __m256i, k: usize) -> __m256d {
    let bit = _mm256_set1_epi64x(1 << k);
    _mm256_castsi256_pd(_mm256_cmpeq_epi64(_mm256_and_si256(m, bit), bit))
}

/// `table[popcount(mask)]` for neurons `i..i + 4`.
#[inline(always)]
unsafe fn by_degree4(s: &Stencil, i: usize, table: &[f64; 15]) -> __m256d {
    let d = |j: usize| table[s.masks.get_unchecked(i + j).count_ones() as usize];
    _mm256_set_pd(d(3), d(2), d(1), d(0))
}

/// `Σ_{k ∈ ks, k ≠ skip} [bit k] x[c + off[k] + lane]` (two accumulators).
#[inline(always)]
unsafe fn msum<const K: usize>(
    off: &[isize; K],
    m: __m256i,
    x: *const f64,
    c: usize,
    ks: std::ops::Range<usize>,
    skip: usize,
) -> __m256d {
    let mut a = [_mm256_setzero_pd(); 2];
    for k in ks {
        if k == skip {
            continue;
        }
        let v = _mm256_loadu_pd(x.offset(c as isize + off[k]));
        a[k & 1] = _mm256_add_pd(a[k & 1], _mm256_and_pd(v, sel(m, k)));
    }
    _mm256_add_pd(a[0], a[1])
}

#[inline(always)]
unsafe fn hsum(v: __m256d) -> f64 {
    let mut t = [0.0f64; 4];
    _mm256_storeu_pd(t.as_mut_ptr(), v);
    (t[0] + t[1]) + (t[2] + t[3])
}

/// `y[c − base] = L x` over neurons `range`, returning `x · L x`.
#[target_feature(enable = "avx2,fma")]
pub(super) unsafe fn apply<const K: usize>(
    s: &Stencil,
    range: std::ops::Range<usize>,
    x: &[f64],
    y: &mut [f64],
    base: usize,
) -> f64 {
    let off = super::offsets::<K>(s);
    let p = s.pad;
    let (xp, yp) = (x.as_ptr(), y.as_mut_ptr());
    let mut acc = _mm256_setzero_pd();
    let mut i = range.start;
    while i + 4 <= range.end {
        let c = p + i;
        let m = masks4(s, i);
        let xc = _mm256_loadu_pd(xp.add(c));
        let sum = msum(&off, m, xp, c, 0..K, usize::MAX);
        let v = _mm256_fmsub_pd(by_degree4(s, i, &DEGREE), xc, sum);
        _mm256_storeu_pd(yp.add(c - base), v);
        acc = _mm256_fmadd_pd(xc, v, acc);
        i += 4;
    }
    hsum(acc) + super::apply_k::<K>(s, i..range.end, x, y, base)
}

/// `y[c − base] = b − L x` over neurons `range`, returning `‖y‖²`.
#[target_feature(enable = "avx2,fma")]
pub(super) unsafe fn residual<const K: usize>(
    s: &Stencil,
    range: std::ops::Range<usize>,
    b: &[f64],
    x: &[f64],
    y: &mut [f64],
    base: usize,
) -> f64 {
    let off = super::offsets::<K>(s);
    let p = s.pad;
    let (xp, yp) = (x.as_ptr(), y.as_mut_ptr());
    let mut acc = _mm256_setzero_pd();
    let mut i = range.start;
    while i + 4 <= range.end {
        let c = p + i;
        let m = masks4(s, i);
        let xc = _mm256_loadu_pd(xp.add(c));
        let sum = msum(&off, m, xp, c, 0..K, usize::MAX);
        // b − (d x − sum) = (b + sum) − d x
        let bs = _mm256_add_pd(_mm256_loadu_pd(b.as_ptr().add(c)), sum);
        let r = _mm256_fnmadd_pd(by_degree4(s, i, &DEGREE), xc, bs);
        _mm256_storeu_pd(yp.add(c - base), r);
        acc = _mm256_fmadd_pd(r, r, acc);
        i += 4;
    }
    hsum(acc) + super::residual_k::<K>(s, i..range.end, b, x, y, base)
}

/// `r = U x` (the neighbours at positive offsets) at every neuron.
#[target_feature(enable = "avx2,fma")]
pub(super) unsafe fn upper_apply<const K: usize>(s: &Stencil, x: &[f64], r: &mut [f64]) {
    let off = super::offsets::<K>(s);
    let p = s.pad;
    let n = s.masks.len();
    let (xp, rp) = (x.as_ptr(), r.as_mut_ptr());
    let first_up = s.offsets.len() / 2;
    let mut i = 0;
    while i + 4 <= n {
        let c = p + i;
        let sum = msum(&off, masks4(s, i), xp, c, first_up..K, usize::MAX);
        _mm256_storeu_pd(rp.add(c), sum);
        i += 4;
    }
    for i in i..n {
        let c = p + i;
        r[c] = super::masked_sum(&off, s.masks[i], x, c, first_up);
    }
}

/// One forward Gauss–Seidel sweep; with `FROM_ZERO` the field is taken as zero on entry (the
/// upper neighbours are not read, every neuron is written). Needs a unit stride at the middle
/// offsets and every other offset at least 4 away.
#[target_feature(enable = "avx2,fma")]
pub(super) unsafe fn gs_forward<const K: usize, const FROM_ZERO: bool>(
    s: &Stencil,
    b: &[f64],
    x: &mut [f64],
) {
    let off = super::offsets::<K>(s);
    let p = s.pad;
    let n = s.masks.len();
    let near = K / 2 - 1;
    let ks = 0..if FROM_ZERO { near } else { K };
    let xp = x.as_mut_ptr();
    let mut prev = 0.0f64;
    let mut i = 0;
    let (mut a, mut cn) = ([0.0f64; 4], [0.0f64; 4]);
    while i + 4 <= n {
        let c = p + i;
        let m = masks4(s, i);
        let inv = by_degree4(s, i, &INV_DEGREE);
        let t = _mm256_add_pd(
            _mm256_loadu_pd(b.as_ptr().add(c)),
            msum(&off, m, xp, c, ks.clone(), near),
        );
        _mm256_storeu_pd(a.as_mut_ptr(), _mm256_mul_pd(t, inv));
        _mm256_storeu_pd(cn.as_mut_ptr(), _mm256_and_pd(inv, sel(m, near)));
        for j in 0..4 {
            prev = cn[j].mul_add(prev, a[j]);
            *xp.add(c + j) = prev;
        }
        i += 4;
    }
    for i in i..n {
        let m = s.masks[i];
        let c = p + i;
        let sum = if FROM_ZERO {
            super::masked_sum_in(&off, m, x, c, 0..near)
        } else {
            super::masked_sum_but(&off, m, x, c, near)
        };
        prev = (b[c] + sum + super::select(m, near, prev)) * INV_DEGREE[m.count_ones() as usize];
        x[c] = prev;
    }
}

/// One backward Gauss–Seidel sweep, returning `b · x` after it (the conjugate-gradient step needs
/// `r · z` of the preconditioned residual, and both are streamed here anyway). Same conditions
/// as [`gs_forward`].
#[target_feature(enable = "avx2,fma")]
pub(super) unsafe fn gs_backward<const K: usize>(s: &Stencil, b: &[f64], x: &mut [f64]) -> f64 {
    let off = super::offsets::<K>(s);
    let p = s.pad;
    let n = s.masks.len();
    let near = K / 2;
    let mut prev = 0.0f64;
    let mut bx = 0.0f64;
    let top = n - n % 4;
    for i in (top..n).rev() {
        let m = s.masks[i];
        let c = p + i;
        let sum = super::masked_sum_but(&off, m, x, c, near);
        prev = (b[c] + sum + super::select(m, near, prev)) * INV_DEGREE[m.count_ones() as usize];
        x[c] = prev;
        bx += b[c] * prev;
    }
    let xp = x.as_mut_ptr();
    let (mut a, mut cn) = ([0.0f64; 4], [0.0f64; 4]);
    let mut acc = _mm256_setzero_pd();
    let mut i = top;
    while i >= 4 {
        i -= 4;
        let c = p + i;
        let m = masks4(s, i);
        let inv = by_degree4(s, i, &INV_DEGREE);
        let bv = _mm256_loadu_pd(b.as_ptr().add(c));
        let t = _mm256_add_pd(bv, msum(&off, m, xp, c, 0..K, near));
        _mm256_storeu_pd(a.as_mut_ptr(), _mm256_mul_pd(t, inv));
        _mm256_storeu_pd(cn.as_mut_ptr(), _mm256_and_pd(inv, sel(m, near)));
        for j in (0..4).rev() {
            prev = cn[j].mul_add(prev, a[j]);
            *xp.add(c + j) = prev;
        }
        acc = _mm256_fmadd_pd(bv, _mm256_loadu_pd(xp.add(c)), acc);
    }
    bx + hsum(acc)
}
