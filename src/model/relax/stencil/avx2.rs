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

use super::{Pass, Stencil, DEGREE, INV_DEGREE};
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

/// Over neurons `range`, four at a time while four remain: `(v, w) = f(c, d, x_c, sum)` for the
/// lanes of neurons at `c..c + 4` (`d` their degrees, `sum` their active neighbours' `x`), `v`
/// stored at `y[c − base..]`. Returns `Σ w · v` over those lanes and the first neuron left over
/// (for the scalar kernel).
#[inline(always)]
unsafe fn map_laplacian4<const K: usize>(
    s: &Stencil,
    range: std::ops::Range<usize>,
    x: &[f64],
    y: &mut [f64],
    base: usize,
    f: impl Fn(usize, __m256d, __m256d, __m256d) -> (__m256d, __m256d),
) -> (f64, usize) {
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
        let (v, w) = f(c, by_degree4(s, i, &DEGREE), xc, sum);
        _mm256_storeu_pd(yp.add(c - base), v);
        acc = _mm256_fmadd_pd(w, v, acc);
        i += 4;
    }
    (hsum(acc), i)
}

/// [`super::pass_k`] four neurons at a time (the last few scalar).
#[target_feature(enable = "avx2,fma")]
pub(super) unsafe fn pass<const K: usize>(
    s: &Stencil,
    pass: Pass<'_>,
    range: std::ops::Range<usize>,
    x: &[f64],
    y: &mut [f64],
    base: usize,
) -> f64 {
    let end = range.end;
    let (head, i) = match pass {
        Pass::Residual(b) => map_laplacian4::<K>(s, range, x, y, base, |c, d, xc, sum| {
            // b − (d x − sum) = (b + sum) − d x
            let bs = _mm256_add_pd(_mm256_loadu_pd(b.as_ptr().add(c)), sum);
            let r = _mm256_fnmadd_pd(d, xc, bs);
            (r, r)
        }),
        Pass::Apply => map_laplacian4::<K>(s, range, x, y, base, |_, d, xc, sum| {
            (_mm256_fmsub_pd(d, xc, sum), xc)
        }),
    };
    head + super::pass_k::<K>(s, pass, i..end, x, y, base)
}

/// `coarse[agg[i]] += (U x)_i` at every neuron (`coarse` zeroed by the caller).
#[target_feature(enable = "avx2,fma")]
pub(super) unsafe fn upper_restrict<const K: usize>(
    s: &Stencil,
    agg: &[u32],
    x: &[f64],
    coarse: &mut [f64],
) {
    let off = super::offsets::<K>(s);
    let p = s.pad;
    let n = s.masks.len();
    let xp = x.as_ptr();
    let first_up = s.offsets.len() / 2;
    let mut t = [0.0f64; 4];
    let mut i = 0;
    while i + 4 <= n {
        let sum = msum(&off, masks4(s, i), xp, p + i, first_up..K, usize::MAX);
        _mm256_storeu_pd(t.as_mut_ptr(), sum);
        for j in 0..4 {
            coarse[agg[i + j] as usize] += t[j];
        }
        i += 4;
    }
    for i in i..n {
        coarse[agg[i] as usize] += super::masked_sum(&off, s.masks[i], x, p + i, first_up..K);
    }
}

/// `[lo[4 − s..], hi[..4 − s]]`: four consecutive entries that straddle two blocks.
#[inline(always)]
unsafe fn straddle(lo: __m256d, hi: __m256d, s: usize) -> __m256d {
    let mid = _mm256_permute2f128_pd::<0x21>(lo, hi);
    match s {
        0 => hi,
        1 => _mm256_shuffle_pd::<0b0101>(mid, hi),
        2 => mid,
        _ => _mm256_shuffle_pd::<0b0101>(lo, mid),
    }
}

/// Where the neighbours at offset `d` (on the side a sweep has just written) are among the last
/// four blocks: `(q, s)` with `|d| = 4q + s`, or `None` when they are farther back (or `d` is the
/// unit-stride chain itself, or on the other side).
#[inline(always)]
fn window(d: isize, forward: bool) -> Option<(usize, usize)> {
    let a = d.unsigned_abs();
    let recent = if forward { d < 0 } else { d > 0 };
    (recent && (4..16).contains(&a)).then_some((a / 4, a % 4))
}

/// The four neighbours at offset `d` from the last blocks (`hist[0]` the one just written): the
/// sweep's recent stores are read back from registers, since a vector load that straddles
/// several of them cannot be forwarded from the store buffer and would stall until they reach
/// the cache (measured: that stall, not the arithmetic, bounded the sweep).
#[inline(always)]
unsafe fn from_window(hist: &[__m256d; 4], q: usize, s: usize, forward: bool) -> __m256d {
    if s == 0 {
        hist[q - 1]
    } else if forward {
        straddle(hist[q], hist[q - 1], s)
    } else {
        straddle(hist[q - 1], hist[q], 4 - s)
    }
}

/// The recurrence `x_j = a_j + c_j x_{j−1}` (forward; `x_{j+1}` backward) over four lanes,
/// composed: returns `(A, C)` with `x_j = A_j + C_j p` for the value `p` entering the block.
#[inline(always)]
unsafe fn scan<const FORWARD: bool>(a: __m256d, c: __m256d) -> (__m256d, __m256d) {
    let one = _mm256_set1_pd(1.0);
    // lanes moved one and two places along the chain, zero (ones for `c`) shifted in
    let by1 = |v: __m256d| {
        if FORWARD {
            let t = _mm256_permute2f128_pd::<0x08>(v, v);
            _mm256_shuffle_pd::<0b0101>(t, v)
        } else {
            let t = _mm256_permute2f128_pd::<0x81>(v, v);
            _mm256_shuffle_pd::<0b0101>(v, t)
        }
    };
    let by2 = |v: __m256d| {
        if FORWARD {
            _mm256_permute2f128_pd::<0x08>(v, v)
        } else {
            _mm256_permute2f128_pd::<0x81>(v, v)
        }
    };
    let fill1 = if FORWARD {
        _mm256_blend_pd::<0b0001>(by1(c), one)
    } else {
        _mm256_blend_pd::<0b1000>(by1(c), one)
    };
    let a1 = _mm256_fmadd_pd(c, by1(a), a);
    let c1 = _mm256_mul_pd(c, fill1);
    let c1s = if FORWARD {
        _mm256_blend_pd::<0b0011>(by2(c1), one)
    } else {
        _mm256_blend_pd::<0b1100>(by2(c1), one)
    };
    let a2 = _mm256_fmadd_pd(c1, by2(a1), a1);
    (a2, _mm256_mul_pd(c1, c1s))
}

/// One Gauss–Seidel sweep blocked by four, forward or backward (see the module docs); with
/// `FROM_ZERO` (forward only) the field is taken as zero on entry (the upper neighbours are not
/// read, every neuron is written). Returns `b · x` after a backward sweep. Needs a unit stride at
/// the middle offsets and every other offset at least 4 away.
#[inline(always)]
unsafe fn gs_blocked<const K: usize, const FORWARD: bool, const FROM_ZERO: bool>(
    s: &Stencil,
    b: &[f64],
    x: &mut [f64],
    mut restrict: Option<(&[u32], &mut [f64])>,
) -> f64 {
    let off = super::offsets::<K>(s);
    let p = s.pad;
    let n = s.masks.len();
    let near = if FORWARD { K / 2 - 1 } else { K / 2 };
    let ks = 0..if FROM_ZERO { near } else { K };
    // offsets read from memory, and those read back from the last blocks (usually one: ∓10 on
    // the benchmark); kept apart so that the loop over the former unrolls with its sums in
    // registers (a runtime choice inside it left the sums in memory, a chain through the stack)
    let mut mem_bits = 0i64;
    let mut wins = [(0usize, 0usize, 0usize); K];
    let mut nwin = 0;
    for k in ks.clone() {
        if k == near {
            continue;
        }
        match window(off[k], FORWARD) {
            Some((q, r)) => {
                wins[nwin] = (k, q, r);
                nwin += 1;
            }
            None => mem_bits |= 1 << k,
        }
    }
    // the offsets not read from memory load from a far one instead (cached, masked to zero), so
    // that the loop has no branch
    let far = if FORWARD { off[K - 1] } else { off[0] };
    let mem_off: [isize; K] =
        std::array::from_fn(|k| if mem_bits >> k & 1 == 1 { off[k] } else { far });
    let mem_bits = _mm256_set1_epi64x(mem_bits);
    let mut prev = 0.0f64;
    let mut bx = 0.0f64;
    // the scalar part: the last n % 4 neurons (forward after the blocks, backward before them)
    let top = n - n % 4;
    // the fused restriction's lag: the farthest upper neighbour, in whole blocks
    let lag = s.pad.div_ceil(4) * 4;
    let scalar = |i: usize, prev: f64, x: &mut [f64]| {
        let m = s.masks[i];
        let c = p + i;
        let sum = if FROM_ZERO {
            super::masked_sum(&off, m, x, c, 0..near)
        } else {
            super::masked_sum(&off, m & !(1 << near), x, c, 0..K)
        };
        let v = (b[c] + sum + super::select(m, near, prev)) * INV_DEGREE[m.count_ones() as usize];
        x[c] = v;
        v
    };
    if !FORWARD {
        for i in (top..n).rev() {
            prev = scalar(i, prev, x);
            bx += b[p + i] * prev;
        }
    }
    // the last four blocks written: at the start, what memory holds there (margins, the scalar
    // part; zero beyond the vector, where no used lane falls)
    let start = if FORWARD { p } else { p + top };
    let mut hist: [__m256d; 4] = std::array::from_fn(|j| {
        let at = if FORWARD {
            start as isize - 4 * (j as isize + 1)
        } else {
            start as isize + 4 * j as isize
        };
        let get = |l: isize| {
            usize::try_from(at + l)
                .ok()
                .and_then(|e| x.get(e).copied())
                .unwrap_or(0.0)
        };
        _mm256_set_pd(get(3), get(2), get(1), get(0))
    });
    let xp = x.as_mut_ptr();
    let mut acc = _mm256_setzero_pd();
    let mut prev = _mm256_set1_pd(prev);
    for blk in 0..top / 4 {
        let i = if FORWARD {
            4 * blk
        } else {
            top - 4 * (blk + 1)
        };
        let c = p + i;
        let m = masks4(s, i);
        let inv = by_degree4(s, i, &INV_DEGREE);
        let bv = _mm256_loadu_pd(b.as_ptr().add(c));
        let (mut s0, mut s1) = (bv, _mm256_setzero_pd());
        let mm = _mm256_and_si256(m, mem_bits);
        for k in ks.clone() {
            let v = _mm256_and_pd(
                _mm256_loadu_pd(xp.offset(c as isize + mem_off[k])),
                sel(mm, k),
            );
            if k & 1 == 0 {
                s0 = _mm256_add_pd(s0, v);
            } else {
                s1 = _mm256_add_pd(s1, v);
            }
        }
        for &(k, q, r) in &wins[..nwin] {
            s1 = _mm256_add_pd(
                s1,
                _mm256_and_pd(from_window(&hist, q, r, FORWARD), sel(m, k)),
            );
        }
        let t = _mm256_add_pd(s0, s1);
        // x_j = a_j + c_j x_{j∓1} over the block, as a prefix in two doubling steps (off the
        // critical path), so that the chain from block to block is one FMA and one broadcast
        let (a, cn) = scan::<FORWARD>(_mm256_mul_pd(t, inv), _mm256_and_pd(inv, sel(m, near)));
        let xv = _mm256_fmadd_pd(cn, prev, a);
        prev = if FORWARD {
            _mm256_permute4x64_pd::<0xFF>(xv)
        } else {
            _mm256_permute4x64_pd::<0x00>(xv)
        };
        _mm256_storeu_pd(xp.add(c), xv);
        if !FORWARD {
            acc = _mm256_fmadd_pd(bv, xv, acc);
        }
        hist = [xv, hist[0], hist[1], hist[2]];
        if let Some((agg, coarse)) = &mut restrict {
            // the block `lag` behind has all its upper neighbours swept by now
            if i >= lag {
                upper_restrict_block(s, &off, i - lag, xp, agg, coarse);
            }
        }
    }
    if FORWARD {
        let mut prev = _mm256_cvtsd_f64(prev);
        for i in top..n {
            prev = scalar(i, prev, x);
        }
    }
    if let Some((agg, coarse)) = restrict {
        let done = top.saturating_sub(lag);
        let mut i = done;
        while i + 4 <= top {
            upper_restrict_block(s, &off, i, x.as_ptr(), agg, coarse);
            i += 4;
        }
        for i in i..n {
            let u = super::masked_sum(&off, s.masks[i], x, p + i, K / 2..K);
            coarse[agg[i] as usize] += u;
        }
    }
    bx + hsum(acc)
}

/// `coarse[agg[j]] += (U x)_j` for the four neurons from `i`.
#[inline(always)]
unsafe fn upper_restrict_block<const K: usize>(
    s: &Stencil,
    off: &[isize; K],
    i: usize,
    x: *const f64,
    agg: &[u32],
    coarse: &mut [f64],
) {
    let sum = msum(off, masks4(s, i), x, s.pad + i, K / 2..K, usize::MAX);
    let mut t = [0.0f64; 4];
    _mm256_storeu_pd(t.as_mut_ptr(), sum);
    for j in 0..4 {
        *coarse.get_unchecked_mut(*agg.get_unchecked(i + j) as usize) += t[j];
    }
}

/// One forward Gauss–Seidel sweep ([`gs_blocked`]).
#[target_feature(enable = "avx2,fma")]
pub(super) unsafe fn gs_forward<const K: usize, const FROM_ZERO: bool>(
    s: &Stencil,
    b: &[f64],
    x: &mut [f64],
) {
    gs_blocked::<K, true, FROM_ZERO>(s, b, x, None);
}

/// One forward Gauss–Seidel sweep from zero ([`gs_blocked`]) and the restriction of the residual it
/// leaves, `coarse[agg[i]] += (U x)_i`, computed a lag behind the sweep, where the neighbours it
/// reads are still in cache (`coarse` zeroed, `agg` by neuron, checked by the caller).
#[target_feature(enable = "avx2,fma")]
pub(super) unsafe fn gs_forward_from_zero_restrict<const K: usize>(
    s: &Stencil,
    b: &[f64],
    x: &mut [f64],
    agg: &[u32],
    coarse: &mut [f64],
) {
    gs_blocked::<K, true, true>(s, b, x, Some((agg, coarse)));
}

/// One backward Gauss–Seidel sweep ([`gs_blocked`]), returning `b · x` after it (the
/// conjugate-gradient step needs `r · z` of the preconditioned residual, and both are streamed
/// here anyway).
#[target_feature(enable = "avx2,fma")]
pub(super) unsafe fn gs_backward<const K: usize>(s: &Stencil, b: &[f64], x: &mut [f64]) -> f64 {
    gs_blocked::<K, false, false>(s, b, x, None)
}
