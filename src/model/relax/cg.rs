//! Conjugate gradients on the singular, consistent Neumann system: exact to the residual asked for,
//! with no set-up, in about `√cond(L)` iterations (a few dozen on the paper's grids).

use super::{Relaxation, Solve, SolveStats};
use crate::model::error::ModelError;

/// Plain conjugate gradients, warm-started from the given σ.
#[derive(Debug, Clone, Default)]
pub struct ConjugateGradient {
    r: Vec<f64>,
    p: Vec<f64>,
    q: Vec<f64>,
}

impl Relaxation for ConjugateGradient {
    fn name(&self) -> &'static str {
        "cg"
    }

    fn share(&self) -> Box<dyn Relaxation> {
        Box::new(ConjugateGradient::default())
    }

    fn solve(&mut self, system: Solve<'_>) -> Result<SolveStats, ModelError> {
        let cancelled = system.cancelled();
        let (space, rhs, sigma, opts, bnorm) = system.parts();
        let n = space.len();
        self.r.resize(n, 0.0);
        self.p.resize(n, 0.0);
        self.q.resize(n, 0.0);
        space.zero_mean(sigma);
        space.laplacian_apply(sigma, &mut self.q);
        for a in 0..n {
            self.r[a] = rhs[a] - self.q[a];
        }
        // r stays in the range of L (zero mean per component) in exact arithmetic; projecting once
        // removes the rounding that would otherwise accumulate in the null space.
        space.zero_mean(&mut self.r);
        self.p.copy_from_slice(&self.r);
        let mut rr: f64 = self.r.iter().map(|x| x * x).sum();
        let cap = opts.iteration_cap(n);
        let mut it = 0;
        loop {
            let res = rr.sqrt() / bnorm;
            if res <= opts.tolerance {
                space.zero_mean(sigma);
                // report the true residual, not the recursive one
                let true_res = super::relative_residual(space, rhs, sigma);
                return Ok(SolveStats::new(self.name(), it, true_res));
            }
            if it >= cap {
                return Err(opts.out_of_budget(self.name(), it, res, n));
            }
            super::stop_if_cancelled(cancelled, self.name(), it)?;
            space.laplacian_apply(&self.p, &mut self.q);
            let pq: f64 = self.p.iter().zip(&self.q).map(|(a, b)| a * b).sum();
            if pq <= 0.0 {
                return Err(opts.not_converged(self.name(), it, res));
            }
            let alpha = rr / pq;
            for a in 0..n {
                sigma[a] += alpha * self.p[a];
                self.r[a] -= alpha * self.q[a];
            }
            let rr_new: f64 = self.r.iter().map(|x| x * x).sum();
            let beta = rr_new / rr;
            rr = rr_new;
            for a in 0..n {
                self.p[a] = self.r[a] + beta * self.p[a];
            }
            it += 1;
            if it % 50 == 0 {
                space.zero_mean(&mut self.r);
            }
        }
    }
}
