//! Splitting the multigrid's memory-bound vector kernels over two threads (`std::thread::scope`,
//! no pool: a kernel call on a 6-D field lasts milliseconds, a spawn tens of microseconds).
//!
//! Every helper takes the number of threads; with 1, or below [`MIN_PARALLEL`] entries, it runs
//! on the calling thread. Only the split into halves is done (the target machine has two cores).

/// Vectors shorter than this are not split (a spawn would cost more than it saves).
pub(crate) const MIN_PARALLEL: usize = 1 << 16;

/// Whether to split `n` entries over `threads`.
#[inline]
pub(crate) fn split(threads: usize, n: usize) -> bool {
    threads > 1 && n >= MIN_PARALLEL
}

/// Runs `f(0..mid)` on a helper thread and `g(mid..n)` on this one, and returns both results.
pub(crate) fn join<A: Send, B>(f: impl FnOnce() -> A + Send, g: impl FnOnce() -> B) -> (A, B) {
    std::thread::scope(|s| {
        let h = s.spawn(f);
        let b = g();
        (h.join().expect("a solver thread panicked"), b)
    })
}

/// `Σ a_i b_i`.
pub(crate) fn dot(threads: usize, a: &[f64], b: &[f64]) -> f64 {
    let serial = |a: &[f64], b: &[f64]| {
        // four partial sums (see `cg_update`)
        let mut acc = [0.0f64; 4];
        let (ca, cb) = (a.chunks_exact(4), b.chunks_exact(4));
        let tail: f64 = ca
            .remainder()
            .iter()
            .zip(cb.remainder())
            .map(|(x, y)| x * y)
            .sum();
        for (x, y) in ca.zip(cb) {
            for l in 0..4 {
                acc[l] += x[l] * y[l];
            }
        }
        (acc[0] + acc[1]) + (acc[2] + acc[3]) + tail
    };
    if !split(threads, a.len()) {
        return serial(a, b);
    }
    let m = a.len() / 2;
    let (x, y) = join(|| serial(&a[..m], &b[..m]), || serial(&a[m..], &b[m..]));
    x + y
}

/// `σ += α p`, `r −= α q`; returns `‖r‖²`.
pub(crate) fn cg_update(
    threads: usize,
    alpha: f64,
    p: &[f64],
    q: &[f64],
    sigma: &mut [f64],
    r: &mut [f64],
) -> f64 {
    let serial = |p: &[f64], q: &[f64], sigma: &mut [f64], r: &mut [f64]| {
        // four partial sums over chunks of four: one sum would be a chain of dependent additions
        // (bound by their latency), and the compiler may not reorder floating-point sums itself
        let mut acc = [0.0f64; 4];
        let n4 = p.len() / 4 * 4;
        for (((s, r), p), q) in sigma[..n4]
            .chunks_exact_mut(4)
            .zip(r[..n4].chunks_exact_mut(4))
            .zip(p[..n4].chunks_exact(4))
            .zip(q[..n4].chunks_exact(4))
        {
            for l in 0..4 {
                s[l] += alpha * p[l];
                r[l] -= alpha * q[l];
                acc[l] += r[l] * r[l];
            }
        }
        let mut rr = (acc[0] + acc[1]) + (acc[2] + acc[3]);
        for i in n4..p.len() {
            sigma[i] += alpha * p[i];
            r[i] -= alpha * q[i];
            rr += r[i] * r[i];
        }
        rr
    };
    if !split(threads, p.len()) {
        return serial(p, q, sigma, r);
    }
    let m = p.len() / 2;
    let (s0, s1) = sigma.split_at_mut(m);
    let (r0, r1) = r.split_at_mut(m);
    let (a, b) = join(
        || serial(&p[..m], &q[..m], s0, r0),
        || serial(&p[m..], &q[m..], s1, r1),
    );
    a + b
}

/// `p = z + β p`.
pub(crate) fn xpby(threads: usize, z: &[f64], beta: f64, p: &mut [f64]) {
    let serial = |z: &[f64], p: &mut [f64]| {
        for (p, z) in p.iter_mut().zip(z) {
            *p = z + beta * *p;
        }
    };
    if !split(threads, p.len()) {
        return serial(z, p);
    }
    let m = p.len() / 2;
    let (p0, p1) = p.split_at_mut(m);
    join(|| serial(&z[..m], p0), || serial(&z[m..], p1));
}
