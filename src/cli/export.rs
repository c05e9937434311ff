//! `neuropilot export …`: the numerics for other tools.

use super::bench::ProblemArgs;
use anyhow::{anyhow, Result};
use neuropilot::apps::bench::solve;
use std::path::PathBuf;

/// What can be exported.
#[derive(clap::Subcommand)]
pub enum What {
    /// Write the free-space Laplacian (MatrixMarket) and the right-hand sides (FILE.rhs.mtx).
    Laplacian {
        #[command(flatten)]
        problem: ProblemArgs,
        /// Output file (.mtx).
        #[arg(long)]
        out: PathBuf,
        /// Right-hand sides to write, one per tick.
        #[arg(long, default_value_t = 10)]
        ticks: usize,
    },
    /// Print the shared-memory protocol as JSON (payload sizes, offsets and type names, service
    /// names and settings, event ids, status and flag bits), for plant adapters in other languages.
    Wire,
}

/// Writes the export and prints what was written.
pub fn run(what: What) -> Result<()> {
    let (problem, out, ticks) = match what {
        What::Laplacian {
            problem,
            out,
            ticks,
        } => (problem, out, ticks),
        What::Wire => {
            let layout = neuropilot::shm::wire::layout();
            println!("{}", serde_json::to_string_pretty(&layout)?);
            return Ok(());
        }
    };
    let p = neuropilot::model::relax::problem::Problem::random(
        &problem.cells,
        problem.obstacles,
        problem.seed,
    )
    .map_err(|e| anyhow!(e))?;
    let (n, nnz) = solve::export_laplacian(&p, ticks, &out).map_err(|e| anyhow!(e))?;
    println!(
        "{}",
        serde_json::json!({
            "matrix": out.display().to_string(),
            "rhs": solve::rhs_path(&out).display().to_string(),
            "active": n,
            "nnz_lower": nnz,
            "ticks": ticks.max(1),
        })
    );
    Ok(())
}
