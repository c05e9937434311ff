//! The `neuropilot` command line: thin dispatch to the library.

use anyhow::{Context, Result};
use clap::{Parser, Subcommand};
use std::path::PathBuf;

#[derive(Parser)]
#[command(name = "neuropilot", version, about = "Neural motion control and path planning (Szepesvári & Lőrincz 1998)")]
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
    /// Serve the gRPC API (neuropilot.v1.Controller, health, reflection) until SIGINT/SIGTERM.
    Serve {
        /// Address to listen on.
        #[arg(long, default_value = "127.0.0.1:50051")]
        listen: std::net::SocketAddr,
        /// TOML file with limits and defaults (see `neuropilot::service::config`).
        #[arg(long)]
        config: Option<PathBuf>,
    },
    /// Benchmarks; prints JSON.
    Bench {
        #[command(subcommand)]
        what: BenchCommand,
    },
}

#[derive(Subcommand)]
enum BenchCommand {
    /// The closed loop over gRPC on loopback against the same ticks by direct library calls.
    Grpc {
        /// Lattice cells per axis (unit square).
        #[arg(long, default_value_t = 32)]
        cells: u32,
        /// Ticks per stream.
        #[arg(long, default_value_t = 2000)]
        ticks: usize,
        /// Concurrent streams (each its own session).
        #[arg(long, default_value_t = 1)]
        streams: usize,
    },
}

fn main() -> Result<()> {
    let cli = Cli::parse();
    match cli.command {
        Command::Serve { listen, config } => {
            tracing_subscriber::fmt()
                .with_env_filter(
                    tracing_subscriber::EnvFilter::try_from_default_env()
                        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info")),
                )
                .init();
            let config = match &config {
                Some(path) => neuropilot::service::ServiceConfig::from_file(path)
                    .map_err(|e| anyhow::anyhow!(e))
                    .context("reading --config")?,
                None => neuropilot::service::ServiceConfig::default(),
            };
            tokio::runtime::Runtime::new()
                .context("starting the async runtime")?
                .block_on(async move {
                    let listener = tokio::net::TcpListener::bind(listen)
                        .await
                        .with_context(|| format!("listening on {listen}"))?;
                    neuropilot::service::serve(listener, config, shutdown_signal())
                        .await
                        .context("serving")
                })
        }
        Command::Bench {
            what: BenchCommand::Grpc { cells, ticks, streams },
        } => {
            let report = tokio::runtime::Runtime::new()
                .context("starting the async runtime")?
                .block_on(neuropilot::service::bench::grpc(cells, ticks, streams))
                .map_err(|e| anyhow::anyhow!(e))
                .context("running the gRPC bench")?;
            println!("{}", serde_json::to_string_pretty(&report)?);
            Ok(())
        }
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
    }
}

/// Resolves on SIGINT (Ctrl-C) or SIGTERM.
async fn shutdown_signal() {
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
