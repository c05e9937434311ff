//! Solver measurements (`neuropilot bench solve`) and the export of the free-space system
//! (`neuropilot export laplacian`), so that other tools can solve exactly the same equations.
//!
//! A benchmark problem is a lattice with random obstacles (each cell an obstacle with a given
//! probability, seeded), a target and a start in the largest component of free space, and the
//! shortest lattice path from the start to the target. Tick `k` codes the plant at the `k`-th
//! neuron of that path (it moves one lattice step per tick, bouncing back at the ends, as a moving
//! plant does), keeps the target's coding (it does not move) and relaxes the field, warm-started
//! from the previous tick's. Pure numerics: no async runtime here.

use crate::model::coding::CoarseCoder;
use crate::model::error::ModelError;
use crate::model::field::ExternalFlow;
use crate::model::relax::problem::{process_cpu_seconds, Problem};
use crate::model::relax::{solver_by_name, RelaxOptions, Relaxation};
use serde::Serialize;
use std::io::Write;
use std::path::Path;
use std::time::Instant;

/// What to measure.
#[derive(Debug, Clone)]
pub struct SolveBench {
    /// Cells (neurons) per axis.
    pub cells: Vec<usize>,
    /// Probability that a cell is an obstacle.
    pub obstacles: f64,
    /// Seed of the obstacles and of the start and target.
    pub seed: u64,
    /// Solver name (see [`crate::model::relax::SOLVER_NAMES`]).
    pub solver: String,
    /// Ticks after the cold solve.
    pub ticks: usize,
    /// Relative residual.
    pub tolerance: f64,
    /// Iteration budget per solve.
    pub max_iterations: usize,
}

/// The JSON `neuropilot bench solve` prints.
#[derive(Debug, Clone, Serialize)]
pub struct SolveReport {
    /// Solver actually used (`auto` resolved).
    pub solver: String,
    /// Cells per axis.
    pub cells: Vec<usize>,
    /// Neurons in the lattice.
    pub neurons: usize,
    /// Active (free-space) neurons.
    pub active: usize,
    /// Directed connections among active neurons.
    pub connections: usize,
    /// Obstacle probability.
    pub obstacles: f64,
    /// Seed.
    pub seed: u64,
    /// Relative residual asked for.
    pub tolerance: f64,
    /// Per-layout set-up (factorization / hierarchy), seconds.
    pub setup_s: f64,
    /// First solve after the set-up, from a zero field, seconds.
    pub cold_solve_s: f64,
    /// Iterations of the cold solve.
    pub cold_iterations: usize,
    /// Ticks measured after the cold solve.
    pub ticks: usize,
    /// CPU time of the set-up, seconds (the whole process, all threads; `None` off Linux).
    pub setup_cpu_s: Option<f64>,
    /// CPU time of the cold solve, seconds (all threads).
    pub cold_solve_cpu_s: Option<f64>,
    /// Median solve time per tick (source moved one lattice step, warm start), seconds.
    pub per_tick_s: f64,
    /// Mean CPU time per tick's solve, seconds, summed over the solver's threads: the cost on idle
    /// cores (the wall time also counts the time other processes held them). A mean, not a
    /// median, so that it stays comparable with earlier figures.
    pub per_tick_cpu_s: Option<f64>,
    /// 90th percentile of the per-tick solve time, seconds.
    pub p90_tick_s: f64,
    /// CPU time over wall time during the ticks (below 1 when other processes took the core; only
    /// when the ticks lasted long enough to measure).
    pub cpu_share: Option<f64>,
    /// Median of the per-tick coarse-coding time (state only; the target's code is kept), seconds.
    pub code_per_tick_s: f64,
    /// Median iterations per tick.
    pub iterations: usize,
    /// Largest iterations of a tick.
    pub max_iterations: usize,
    /// Largest relative residual reached over all solves.
    pub residual: f64,
    /// Steady-state heap per neuron: free space + solver + field vectors, bytes.
    pub bytes_per_neuron: f64,
    /// Peak resident memory of the process per neuron (Linux `VmHWM`), bytes.
    pub peak_rss_bytes_per_neuron: Option<f64>,
    /// Plant path length in lattice steps.
    pub path_steps: usize,
    /// The solver's own description of its per-layout structure.
    pub solver_info: String,
}

fn median(v: &mut [f64]) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

fn quantile(v: &mut [f64], q: f64) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(|a, b| a.total_cmp(b));
    v[((v.len() - 1) as f64 * q).round() as usize]
}

/// Peak resident set size of this process in bytes (Linux only).
pub fn peak_rss_bytes() -> Option<usize> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = s.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kb: usize = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb * 1024)
}

/// CPU time (user + system) of this process so far in seconds (Linux only; 10 ms resolution).
pub fn cpu_seconds() -> Option<f64> {
    let s = std::fs::read_to_string("/proc/self/stat").ok()?;
    let rest = &s[s.rfind(')')? + 2..];
    let f: Vec<&str> = rest.split_whitespace().collect();
    let ticks: f64 = f.get(11)?.parse::<f64>().ok()? + f.get(12)?.parse::<f64>().ok()?;
    Some(ticks / 100.0)
}

/// CPU time this thread has run, in seconds (Linux `/proc/thread-self/schedstat`, nanosecond
/// resolution). On a shared machine this, not the wall clock, is the cost of a solve.
pub fn thread_cpu_seconds() -> Option<f64> {
    let s = std::fs::read_to_string("/proc/thread-self/schedstat").ok()?;
    let ns: f64 = s.split_whitespace().next()?.parse().ok()?;
    Some(ns * 1e-9)
}

fn cpu_since(t0: Option<f64>) -> Option<f64> {
    t0.zip(process_cpu_seconds()).map(|(a, b)| b - a)
}

/// Runs the benchmark.
pub fn run_solve(cfg: &SolveBench) -> Result<SolveReport, ModelError> {
    let problem = Problem::random(&cfg.cells, cfg.obstacles, cfg.seed)?;
    let space = &problem.space;
    let dim = cfg.cells.len();
    let mut solver: Box<dyn Relaxation> = solver_by_name(&cfg.solver, space, dim)?;
    let opts = RelaxOptions {
        tolerance: cfg.tolerance,
        max_iterations: cfg.max_iterations,
        max_work: 0,
    };
    let coder = CoarseCoder::default();
    let mut flow = ExternalFlow::default();
    let t = Instant::now();
    let c = process_cpu_seconds();
    solver.prepare(space)?;
    let setup_s = t.elapsed().as_secs_f64();
    let setup_cpu_s = cpu_since(c);
    problem.flow_at(&coder, 0, &mut flow, true)?;
    let mut sigma = vec![0.0; space.len()];
    let t = Instant::now();
    let c = process_cpu_seconds();
    let cold = solver.relax(space, &flow.rhs, &mut sigma, &opts)?;
    let cold_solve_s = t.elapsed().as_secs_f64();
    let cold_solve_cpu_s = cpu_since(c);
    let mut cpu_times = Vec::with_capacity(cfg.ticks);
    let mut times = Vec::with_capacity(cfg.ticks);
    let mut codes = Vec::with_capacity(cfg.ticks);
    let mut iters = Vec::with_capacity(cfg.ticks);
    let mut residual = cold.residual;
    let cpu0 = cpu_seconds();
    let wall0 = Instant::now();
    for k in 1..=cfg.ticks {
        let t = Instant::now();
        problem.flow_at(&coder, k, &mut flow, false)?;
        codes.push(t.elapsed().as_secs_f64());
        let t = Instant::now();
        let c = process_cpu_seconds();
        let st = solver.relax(space, &flow.rhs, &mut sigma, &opts)?;
        times.push(t.elapsed().as_secs_f64());
        if let Some(dc) = cpu_since(c) {
            cpu_times.push(dc);
        }
        iters.push(st.iterations as f64);
        residual = residual.max(st.residual);
    }
    let wall = wall0.elapsed().as_secs_f64();
    let cpu_share = cpu0
        .zip(cpu_seconds())
        .map(|(a, b)| (b - a) / wall.max(1e-9))
        .filter(|_| wall > 0.5);
    let vectors = 8 * (sigma.capacity() + flow.rhs.capacity())
        + 12 * (flow.start.slots.capacity() + flow.target.slots.capacity());
    let bytes = space.heap_bytes() + solver.heap_bytes() + vectors;
    let neurons = space.neurons();
    Ok(SolveReport {
        solver: solver.name().to_string(),
        cells: cfg.cells.clone(),
        neurons,
        active: space.len(),
        connections: space.connections(),
        obstacles: cfg.obstacles,
        seed: cfg.seed,
        tolerance: cfg.tolerance,
        setup_s,
        cold_solve_s,
        cold_iterations: cold.iterations,
        ticks: cfg.ticks,
        setup_cpu_s,
        cold_solve_cpu_s,
        per_tick_s: median(&mut times.clone()),
        per_tick_cpu_s: (!cpu_times.is_empty())
            .then(|| cpu_times.iter().sum::<f64>() / cpu_times.len() as f64),
        p90_tick_s: quantile(&mut times, 0.9),
        cpu_share,
        code_per_tick_s: median(&mut codes),
        iterations: median(&mut iters.clone()) as usize,
        max_iterations: iters.iter().cloned().fold(0.0, f64::max) as usize,
        residual,
        bytes_per_neuron: bytes as f64 / neurons as f64,
        peak_rss_bytes_per_neuron: peak_rss_bytes().map(|b| b as f64 / neurons as f64),
        path_steps: problem.path.len() - 1,
        solver_info: solver.describe(),
    })
}

fn io_err(path: &Path, e: std::io::Error) -> ModelError {
    ModelError::Io {
        path: path.display().to_string(),
        why: e.to_string(),
    }
}

/// The right-hand-side file written beside `out` (`FILE.mtx` → `FILE.rhs.mtx`).
pub fn rhs_path(out: &Path) -> std::path::PathBuf {
    let stem = out.with_extension("");
    let mut s = stem.into_os_string();
    s.push(".rhs.mtx");
    s.into()
}

/// Writes a MatrixMarket file of the given `kind` to `path`: the header, a comment, the size line,
/// then what `body` writes.
fn write_matrix_market(
    path: &Path,
    kind: &str,
    comment: &str,
    size: &str,
    body: impl FnOnce(&mut dyn Write) -> std::io::Result<()>,
) -> Result<(), ModelError> {
    let f = std::fs::File::create(path).map_err(|e| io_err(path, e))?;
    let mut w = std::io::BufWriter::new(f);
    (|| -> std::io::Result<()> {
        writeln!(w, "%%MatrixMarket matrix {kind}")?;
        writeln!(w, "% neuropilot {comment}")?;
        writeln!(w, "{size}")?;
        body(&mut w)?;
        w.flush()
    })()
    .map_err(|e| io_err(path, e))
}

/// Writes the free-space Laplacian of `problem` to `out` (MatrixMarket coordinate real symmetric,
/// lower triangle, 1-based, active slots in order) and the right-hand sides of ticks `0..ticks`
/// to [`rhs_path`]`(out)` (MatrixMarket array real general, `active × ticks`, column-major).
/// Returns (active neurons, stored nonzeros).
pub fn export_laplacian(
    problem: &Problem,
    ticks: usize,
    out: &Path,
) -> Result<(usize, usize), ModelError> {
    let space = &problem.space;
    let n = space.len();
    let nnz = n + space.connections() / 2;
    let cells = problem.lattice.cells();
    write_matrix_market(
        out,
        "coordinate real symmetric",
        &format!("free-space graph Laplacian: cells {cells:?}, unit weights; rows = active slots"),
        &format!("{n} {n} {nnz}"),
        |w| {
            for a in 0..n {
                writeln!(w, "{} {} {}", a + 1, a + 1, space.degree(a))?;
                for &b in space.neighbours(a) {
                    if (b as usize) < a {
                        writeln!(w, "{} {} -1", a + 1, b + 1)?;
                    }
                }
            }
            Ok(())
        },
    )?;
    let coder = CoarseCoder::default();
    let mut flow = ExternalFlow::default();
    let ticks = ticks.max(1);
    let mut cols = Vec::with_capacity(ticks);
    for k in 0..ticks {
        problem.flow_at(&coder, k, &mut flow, k == 0)?;
        cols.push(flow.rhs.clone());
    }
    write_matrix_market(
        &rhs_path(out),
        "array real general",
        "external flow I = s/|s| - t/|t|, one column per tick (plant moved one step)",
        &format!("{n} {ticks}"),
        |w| {
            for v in cols.iter().flatten() {
                writeln!(w, "{v:e}")?;
            }
            Ok(())
        },
    )?;
    Ok((n, nnz))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bench_runs_and_reports() {
        for solver in ["direct", "multigrid", "auto"] {
            let r = run_solve(&SolveBench {
                cells: vec![24, 24],
                obstacles: 0.2,
                seed: 1,
                solver: solver.into(),
                ticks: 5,
                tolerance: 1e-8,
                max_iterations: 10_000,
            })
            .unwrap();
            assert!(r.residual <= 1e-8, "{r:?}");
            assert!(r.active > 300 && r.bytes_per_neuron > 0.0);
        }
    }

    #[test]
    fn plant_walks_the_path_one_step_per_tick() {
        let p = Problem::random(&[16, 16], 0.2, 3).unwrap();
        assert_eq!(p.path.last(), Some(&p.target));
        let mut c0 = [0usize; 2];
        let mut c1 = [0usize; 2];
        for k in 0..3 * p.path.len() {
            p.lattice.coords(p.plant_at(k), &mut c0);
            p.lattice.coords(p.plant_at(k + 1), &mut c1);
            let steps: usize = (0..2).map(|a| c0[a].abs_diff(c1[a])).sum();
            assert!(steps <= 1);
            assert_ne!(p.plant_at(k), p.target);
        }
    }

    #[test]
    fn export_writes_matrix_market() {
        let p = Problem::random(&[6, 5], 0.1, 2).unwrap();
        let dir = std::env::temp_dir().join(format!("np-export-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let out = dir.join("lap.mtx");
        let (n, nnz) = export_laplacian(&p, 3, &out).unwrap();
        let text = std::fs::read_to_string(&out).unwrap();
        assert!(text.starts_with("%%MatrixMarket matrix coordinate real symmetric"));
        assert_eq!(text.lines().count(), 3 + nnz);
        let rhs = std::fs::read_to_string(rhs_path(&out)).unwrap();
        assert_eq!(rhs.lines().count(), 3 + 3 * n);
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
