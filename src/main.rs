//! The `neuropilot` command line: thin dispatch to the library.

use anyhow::{Context, Result};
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
    /// Drive the plant through Moving AI scenarios on a map and compare with the grid optimum.
    Scenarios {
        /// The `.map` file.
        #[arg(long)]
        map: PathBuf,
        /// The `.scen` file (default: the map's path with `.scen` appended).
        #[arg(long)]
        scen: Option<PathBuf>,
        /// Run this many scenarios, spread evenly over the file (0 = all).
        #[arg(long, default_value_t = 20)]
        limit: usize,
        /// Plant: `linear` (the paper's f0) or `rotation` (Eq. 17).
        #[arg(long, default_value = "linear")]
        plant: String,
        /// alpha_max of the rotation plant.
        #[arg(long, default_value_t = std::f64::consts::FRAC_PI_2)]
        alpha_max: f64,
        /// Relaxation solver.
        #[arg(long, default_value = "auto")]
        solver: String,
        /// Discretizing neurons per map cell and axis (3 keeps one-cell corridors open while
        /// the plant keeps clear of walls).
        #[arg(long, default_value_t = 3)]
        refine: usize,
        /// Field the plant follows: `target` (the target's part of the equilibrium, relaxed once)
        /// or `dipole` (the paper's I = s/s - t/t, relaxed every tick).
        #[arg(long, default_value = "target")]
        field: String,
        /// Receptive-field width in lattice spacings (narrow fields follow corridors closely).
        #[arg(long, default_value_t = 0.6)]
        width: f64,
        /// Write a picture of each run into this directory.
        #[arg(long)]
        plot: Option<PathBuf>,
    },
    /// Serve the gRPC API (neuropilot.v1.Controller, health, reflection) until SIGINT/SIGTERM.
    Serve {
        /// Address to listen on.
        #[arg(long, default_value = "127.0.0.1:50051")]
        listen: std::net::SocketAddr,
        /// TOML file with limits and defaults (see `neuropilot::service::config`).
        #[arg(long)]
        config: Option<PathBuf>,
        #[command(flatten)]
        telemetry: TelemetryArgs,
    },
    /// A server with the live dashboard and a built-in client driving the rotation plant between
    /// two corners around two obstacles, until Ctrl-C.
    Demo {
        /// Lattice cells per axis.
        #[arg(long, default_value_t = 32)]
        cells: u32,
        /// Milliseconds between ticks.
        #[arg(long, default_value_t = 10)]
        pace_ms: u64,
        #[command(flatten)]
        telemetry: TelemetryArgs,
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
    /// What tracing costs in the gRPC closed loop: no tracing / exporters off / trace file on,
    /// interleaved in one process.
    Tracing {
        /// Lattice cells per axis (unit square).
        #[arg(long, default_value_t = 32)]
        cells: u32,
        /// Ticks per run.
        #[arg(long, default_value_t = 2000)]
        ticks: usize,
        /// Rounds of the three settings.
        #[arg(long, default_value_t = 5)]
        rounds: usize,
        /// Where the trace-file phase writes.
        #[arg(long, default_value = "target/bench-trace.json")]
        trace_file: PathBuf,
    },
}

/// Telemetry flags; each overrides the `[telemetry]` table of `--config`.
#[derive(clap::Args, Debug, Default)]
struct TelemetryArgs {
    /// Log line format on stderr (`RUST_LOG` filters, default `info`).
    #[arg(long, value_enum)]
    log_format: Option<neuropilot::telemetry::LogFormat>,
    /// Write a Chrome/Perfetto trace of every tick to FILE (open it in ui.perfetto.dev).
    #[arg(long, value_name = "FILE")]
    trace_file: Option<PathBuf>,
    /// Serve Prometheus metrics at http://ADDR/metrics.
    #[arg(long, value_name = "ADDR")]
    metrics: Option<std::net::SocketAddr>,
    /// Serve the live dashboard at http://ADDR/.
    #[arg(long, value_name = "ADDR")]
    dashboard: Option<std::net::SocketAddr>,
    /// Export spans by OTLP/gRPC to URL (build with `--features otel`).
    #[arg(long, value_name = "URL")]
    otlp_endpoint: Option<String>,
    /// tokio-console instrumentation (build with `--features console`).
    #[arg(long)]
    console: bool,
}

impl TelemetryArgs {
    fn apply(self, t: &mut neuropilot::telemetry::TelemetryConfig) {
        if let Some(f) = self.log_format {
            t.log_format = f;
        }
        if self.trace_file.is_some() {
            t.trace_file = self.trace_file;
        }
        if self.metrics.is_some() {
            t.metrics = self.metrics;
        }
        if self.dashboard.is_some() {
            t.dashboard = self.dashboard;
        }
        if self.otlp_endpoint.is_some() {
            t.otlp_endpoint = self.otlp_endpoint;
        }
        t.console |= self.console;
    }
}

fn main() -> Result<()> {
    let cli = Cli::parse();
    match cli.command {
        Command::Serve {
            listen,
            config,
            telemetry,
        } => {
            let mut config = match &config {
                Some(path) => neuropilot::service::ServiceConfig::from_file(path)
                    .map_err(|e| anyhow::anyhow!(e))
                    .context("reading --config")?,
                None => neuropilot::service::ServiceConfig::default(),
            };
            telemetry.apply(&mut config.telemetry);
            tokio::runtime::Runtime::new()
                .context("starting the async runtime")?
                .block_on(async move {
                    let _guard = neuropilot::telemetry::init(&config.telemetry)
                        .context("starting telemetry")?;
                    let listener = tokio::net::TcpListener::bind(listen)
                        .await
                        .with_context(|| format!("listening on {listen}"))?;
                    neuropilot::service::serve(listener, config, shutdown_signal())
                        .await
                        .context("serving")
                })
        }
        Command::Demo {
            cells,
            pace_ms,
            telemetry,
        } => {
            let mut cfg = neuropilot::telemetry::demo::DemoConfig {
                cells,
                pace: std::time::Duration::from_millis(pace_ms),
                ..Default::default()
            };
            telemetry.apply(&mut cfg.telemetry);
            tokio::runtime::Runtime::new()
                .context("starting the async runtime")?
                .block_on(async move {
                    let _guard = neuropilot::telemetry::init(&cfg.telemetry)
                        .context("starting telemetry")?;
                    neuropilot::telemetry::demo::run(cfg, shutdown_signal())
                        .await
                        .map_err(|e| anyhow::anyhow!(e))
                        .context("running the demo")
                })
        }
        Command::Bench {
            what:
                BenchCommand::Tracing {
                    cells,
                    ticks,
                    rounds,
                    trace_file,
                },
        } => {
            let report = tokio::runtime::Runtime::new()
                .context("starting the async runtime")?
                .block_on(neuropilot::telemetry::overhead::run(
                    cells,
                    ticks,
                    rounds,
                    &trace_file,
                ))
                .map_err(|e| anyhow::anyhow!(e))
                .context("running the tracing bench")?;
            println!("{}", serde_json::to_string_pretty(&report)?);
            Ok(())
        }
        Command::Bench {
            what:
                BenchCommand::Grpc {
                    cells,
                    ticks,
                    streams,
                },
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
        Command::Scenarios {
            map,
            scen,
            limit,
            plant,
            alpha_max,
            solver,
            refine,
            field,
            width,
            plot,
        } => {
            use neuropilot::scenarios;
            let world = scenarios::MapWorld::load(&map, refine)
                .with_context(|| format!("loading map {}", map.display()))?;
            let scen_path = scen.unwrap_or_else(|| {
                let mut p = map.clone().into_os_string();
                p.push(".scen");
                PathBuf::from(p)
            });
            let text = std::fs::read_to_string(&scen_path)
                .with_context(|| format!("reading scenarios {}", scen_path.display()))?;
            let list = scenarios::parse_scen(&scen_path.display().to_string(), &text)?;
            let list = scenarios::spread(list, limit);
            let plant: std::sync::Arc<dyn neuropilot::model::plant::Plant> = match plant.as_str() {
                "linear" => std::sync::Arc::new(neuropilot::model::plant::LinearPlant::paper()),
                "rotation" => {
                    std::sync::Arc::new(neuropilot::model::plant::RotationPlant::new(alpha_max)?)
                }
                other => anyhow::bail!("unknown plant {other:?} (linear or rotation)"),
            };
            let field = match field.as_str() {
                "target" => neuropilot::model::closed_loop::FieldMode::Target,
                "dipole" => neuropilot::model::closed_loop::FieldMode::Dipole,
                other => anyhow::bail!("unknown field {other:?} (target or dipole)"),
            };
            let bar = indicatif::ProgressBar::new(list.len() as u64);
            let results =
                scenarios::run_scenarios(&world, &list, plant, &solver, field, width, &mut |_| {
                    bar.inc(1)
                })?;
            bar.finish_and_clear();
            if let Some(dir) = plot {
                scenarios::plot_results(&world, &results, &dir)?;
            }
            let summary = scenarios::summary(&map.display().to_string(), &results);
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
