//! The `neuropilot` command line: one file per subcommand, each holding its clap arguments and a
//! thin call into the library.

mod bench;
mod demo;
mod export;
mod learn;
mod plant;
mod reproduce;
mod scenarios;
mod serve;
mod telemetry;
mod watch;

use anyhow::{Context, Result};
use clap::{Parser, Subcommand};

/// Neural motion control and path planning (Szepesvári & Lőrincz 1998).
#[derive(Parser)]
#[command(name = "neuropilot", version)]
pub struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Run the experiments of Sec. 4 and write fig2..fig9 (CSV + PNG) and summary.json.
    Reproduce(reproduce::Args),
    /// Drive the plant through Moving AI scenarios on a map and compare with the grid optimum.
    /// The map is set up as the service sets up the same request (the flags override the
    /// service's defaults); `--server` drives a running `neuropilot serve` instead.
    Scenarios(scenarios::Args),
    /// Learn command connections by babbling against a model plant; save them (safetensors).
    Learn(learn::Args),
    /// Drive the paper's rotation plant, simulated in a separate process, over shared memory
    /// around an obstacle; writes trajectory.csv, demo.png and summary.json.
    Demo(demo::Args),
    /// Run a plant simulator process over shared memory (iceoryx2) until stopped.
    Plant(plant::Args),
    /// Serve the gRPC API (neuropilot.v1.Controller, health, reflection) until SIGINT/SIGTERM.
    Serve(serve::Args),
    /// A server with the live dashboard and a built-in client driving the rotation plant between
    /// two corners around two obstacles, until Ctrl-C (also `demo --dashboard ADDR`).
    Watch(watch::Args),
    /// Benchmarks, printing JSON.
    Bench {
        #[command(subcommand)]
        what: bench::What,
    },
    /// Export the numerics for other tools.
    Export {
        #[command(subcommand)]
        what: export::What,
    },
}

impl Cli {
    /// Runs the chosen subcommand.
    pub fn run(self) -> Result<()> {
        match self.command {
            Command::Reproduce(a) => reproduce::run(a),
            Command::Scenarios(a) => scenarios::run(a),
            Command::Learn(a) => learn::run(a),
            Command::Demo(a) => demo::run(&a),
            Command::Plant(a) => plant::run(&a),
            Command::Serve(a) => serve::run(a),
            Command::Watch(a) => watch::run(a),
            Command::Bench { what } => bench::run(what),
            Command::Export { what } => export::run(what),
        }
    }
}

/// The one async runtime of a command, built on demand.
pub fn block_on<F: std::future::Future>(fut: F) -> Result<F::Output> {
    let rt = tokio::runtime::Runtime::new().context("starting the async runtime")?;
    let out = rt.block_on(fut);
    // the future is done: blocking work still running (a plant link's join, a babbling run
    // whose client left) must not keep the process alive
    rt.shutdown_background();
    Ok(out)
}

/// Resolves on SIGINT (Ctrl-C) or SIGTERM.
pub async fn shutdown_signal() {
    let ctrl_c = async {
        let _ = tokio::signal::ctrl_c().await;
    };
    #[cfg(unix)]
    let term = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(_) => std::future::pending::<()>().await,
        }
    };
    #[cfg(not(unix))]
    let term = std::future::pending::<()>();
    tokio::select! {
        _ = ctrl_c => {}
        _ = term => {}
    }
}

/// The plant models the commands drive: the paper's linear f0 and the rotation plant of Eq. 17.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum PlantArg {
    /// The paper's linear plant f0.
    Linear,
    /// The rotation plant of Eq. 17.
    Rotation,
}

/// Relaxation solvers.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum SolverArg {
    /// Chosen by size and dimension.
    Auto,
    /// The paper's recurrent dynamics (reference).
    Recurrent,
    /// Conjugate gradients.
    Cg,
    /// Sparse Cholesky.
    Direct,
    /// Algebraic multigrid.
    Multigrid,
}

impl SolverArg {
    /// The solver's name in the library.
    pub fn name(self) -> &'static str {
        match self {
            SolverArg::Auto => "auto",
            SolverArg::Recurrent => "recurrent",
            SolverArg::Cg => "cg",
            SolverArg::Direct => "direct",
            SolverArg::Multigrid => "multigrid",
        }
    }
}
