//! The `neuropilot` command line: thin dispatch to the library.

use anyhow::Result;
use clap::{Parser, Subcommand};
use std::path::PathBuf;

#[derive(Parser)]
#[command(
    name = "neuropilot",
    version,
    about = "Neural motion control and path planning (Szepesvári & Lőrincz 1998)"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Run the experiments of Sec. 4 and write fig2..fig9 (CSV + PNG) and summary.json.
    Reproduce {
        /// Output directory.
        #[arg(long, default_value = "neuropilot-reproduce")]
        out: PathBuf,
        /// Smaller, faster runs (for tests); the figures keep their shape but are noisier.
        #[arg(long)]
        quick: bool,
        /// Seed of every random choice.
        #[arg(long, default_value_t = 1)]
        seed: u64,
    },
    /// Measurements (JSON on stdout).
    Bench {
        #[command(subcommand)]
        what: BenchWhat,
    },
    /// Export the numerics for other tools.
    Export {
        #[command(subcommand)]
        what: ExportWhat,
    },
}

/// A random-obstacle lattice problem (shared by `bench solve` and `export laplacian`).
#[derive(clap::Args)]
struct ProblemArgs {
    /// Cells per axis, comma separated (e.g. 256,256 or 10,10,10,10,10,10).
    #[arg(long, value_delimiter = ',', required = true)]
    cells: Vec<usize>,
    /// Probability that a cell is an obstacle.
    #[arg(long, default_value_t = 0.2)]
    obstacles: f64,
    /// Seed of the obstacles, start and target.
    #[arg(long, default_value_t = 1)]
    seed: u64,
}

#[derive(Subcommand)]
enum BenchWhat {
    /// Relax the field tick after tick as the plant moves one lattice step per tick.
    Solve {
        #[command(flatten)]
        problem: ProblemArgs,
        /// Solver: auto, recurrent, cg, direct, multigrid.
        #[arg(long, default_value = "auto")]
        solver: String,
        /// Ticks measured after the cold solve.
        #[arg(long, default_value_t = 200)]
        ticks: usize,
        /// Relative residual ‖I − Lσ‖/‖I‖ of every solve.
        #[arg(long, default_value_t = 1e-8)]
        tolerance: f64,
        /// Iteration (sweep) budget per solve.
        #[arg(long, default_value_t = 100_000_000)]
        max_iterations: usize,
    },
}

#[derive(Subcommand)]
enum ExportWhat {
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
}

fn main() -> Result<()> {
    let cli = Cli::parse();
    match cli.command {
        Command::Reproduce { out, quick, seed } => {
            let cfg = if quick {
                neuropilot::reproduce::ReproduceConfig::quick(seed)
            } else {
                neuropilot::reproduce::ReproduceConfig::full(seed)
            };
            let summary = neuropilot::reproduce::run(&out, &cfg, true)
                .map_err(|e| anyhow::anyhow!(e))
                .map_err(|e| e.context(format!("reproducing into {}", out.display())))?;
            println!("{}", serde_json::to_string_pretty(&summary)?);
            Ok(())
        }
        Command::Bench {
            what:
                BenchWhat::Solve {
                    problem,
                    solver,
                    ticks,
                    tolerance,
                    max_iterations,
                },
        } => {
            let report = neuropilot::bench::run_solve(&neuropilot::bench::SolveBench {
                cells: problem.cells,
                obstacles: problem.obstacles,
                seed: problem.seed,
                solver,
                ticks,
                tolerance,
                max_iterations,
            })
            .map_err(|e| anyhow::anyhow!(e))?;
            println!("{}", serde_json::to_string(&report)?);
            Ok(())
        }
        Command::Export {
            what:
                ExportWhat::Laplacian {
                    problem,
                    out,
                    ticks,
                },
        } => {
            let p =
                neuropilot::bench::Problem::random(&problem.cells, problem.obstacles, problem.seed)
                    .map_err(|e| anyhow::anyhow!(e))?;
            let (n, nnz) = neuropilot::bench::export_laplacian(&p, ticks, &out)
                .map_err(|e| anyhow::anyhow!(e))?;
            println!(
                "{}",
                serde_json::json!({
                    "matrix": out.display().to_string(),
                    "rhs": neuropilot::bench::rhs_path(&out).display().to_string(),
                    "active": n,
                    "nnz_lower": nnz,
                    "ticks": ticks.max(1),
                })
            );
            Ok(())
        }
    }
}
