//! The paper's recurrent dynamics (Eq. 4), integrated with forward Euler: the reference solver.

use super::{Relaxation, Solve, SolveStats};
use crate::model::error::ModelError;

/// `σ_i ← σ_i + h (I_i + Σ_{k ∈ N_i ∩ F} (σ_k − σ_i))`, repeated until the residual is reached.
///
/// The step is `h = 0.9 / max_degree`: the Laplacian's largest eigenvalue is at most twice the
/// largest degree, so every mode decays (`|1 − hλ| ≤ 0.8` for the fastest), while the slowest decays
/// like `1 − hλ_min`: the number of sweeps grows with the grid, which is why the fast solvers exist.
#[derive(Debug, Clone, Default)]
pub struct Recurrent {
    scratch: Vec<f64>,
}

/// Sweeps between residual checks (a check costs about one sweep).
const CHECK_EVERY: usize = 32;

impl Relaxation for Recurrent {
    fn name(&self) -> &'static str {
        "recurrent"
    }

    fn share(&self) -> Box<dyn Relaxation> {
        Box::new(Recurrent::default())
    }

    fn solve(&mut self, system: Solve<'_>) -> Result<SolveStats, ModelError> {
        let cancelled = system.cancelled();
        let (space, rhs, sigma, opts, bnorm) = system.parts();
        let n = space.len();
        let h = 0.9 / space.max_degree().max(1) as f64;
        self.scratch.resize(n, 0.0);
        let offsets = space.offsets();
        let adj = space.adjacency();
        let cap = opts.iteration_cap(n);
        let mut sweeps = 0;
        loop {
            // residual r = rhs - Lσ, then σ += h r
            let mut rnorm2 = 0.0;
            for a in 0..n {
                let r = residual_at(offsets, adj, rhs, sigma, a);
                rnorm2 += r * r;
                self.scratch[a] = r;
            }
            let res = rnorm2.sqrt() / bnorm;
            if res <= opts.tolerance {
                space.zero_mean(sigma);
                return Ok(SolveStats::new(self.name(), sweeps, res));
            }
            if sweeps >= cap {
                return Err(opts.out_of_budget(self.name(), sweeps, res, n));
            }
            // asked once per block of sweeps (a multiple of the check interval)
            super::stop_if_cancelled(cancelled, self.name(), 0)?;
            for (s, r) in sigma.iter_mut().zip(&self.scratch) {
                *s += h * r;
            }
            sweeps += 1;
            // the remaining sweeps of this block skip the residual norm
            for _ in 1..CHECK_EVERY.min(cap - sweeps + 1) {
                for a in 0..n {
                    self.scratch[a] = residual_at(offsets, adj, rhs, sigma, a);
                }
                for (s, r) in sigma.iter_mut().zip(&self.scratch) {
                    *s += h * r;
                }
                sweeps += 1;
            }
        }
    }
}

/// `I_a − (Lσ)_a`: neuron `a`'s residual on the graph given by `offsets` and `adj`.
#[inline]
fn residual_at(offsets: &[u32], adj: &[u32], rhs: &[f64], sigma: &[f64], a: usize) -> f64 {
    let lo = offsets[a] as usize;
    let hi = offsets[a + 1] as usize;
    let mut lap = (hi - lo) as f64 * sigma[a];
    for &b in &adj[lo..hi] {
        lap -= sigma[b as usize];
    }
    rhs[a] - lap
}
