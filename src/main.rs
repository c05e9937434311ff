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
    /// The map is set up as the service sets up the same request (the flags override the
    /// service's defaults); `--server` drives a running `neuropilot serve` instead.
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
        /// Relaxation solver (default: the service's).
        #[arg(long, default_value = "")]
        solver: String,
        /// Discretizing neurons per map cell and axis (default: the service's choice, one).
        #[arg(long)]
        refine: Option<usize>,
        /// Field the plant follows: `descent`, `target` or `dipole` (default: the service's for
        /// occupancy maps, `descent`).
        #[arg(long, default_value = "")]
        field: String,
        /// Receptive-field width in lattice spacings (0 = the service's default).
        #[arg(long, default_value_t = 0.0)]
        width: f64,
        /// Clearance from blocked cells, in map cells (default: the service's).
        #[arg(long)]
        clearance: Option<f64>,
        /// Drive a running `neuropilot serve` at this address over gRPC instead of in-process.
        #[arg(long)]
        server: Option<String>,
        /// Write a picture of each run into this directory.
        #[arg(long)]
        plot: Option<PathBuf>,
    },
    /// Learn command connections by babbling against a model plant; save them (safetensors).
    Learn(LearnArgs),
    /// Drive the paper's rotation plant, simulated in a separate process, over shared memory
    /// around an obstacle; writes trajectory.csv, demo.png and summary.json.
    Demo(neuropilot::demo::DemoArgs),
    /// Run a plant simulator process over shared memory (iceoryx2) until stopped.
    Plant(neuropilot::shm::plant_process::PlantArgs),
    /// Serve the gRPC API (neuropilot.v1.Controller, health, reflection) until SIGINT/SIGTERM.
    Serve {
        /// Address to listen on.
        #[arg(long, default_value = "127.0.0.1:50051")]
        listen: std::net::SocketAddr,
        /// TOML file with limits and defaults (see `neuropilot::service::config`).
        #[arg(long)]
        config: Option<PathBuf>,
        /// Serve the `*.safetensors` weights files of this directory by name (the file stem) for
        /// `ControllerSpec.weights` of LEARNED sessions; `Learn` with `save_as` saves here.
        #[arg(long)]
        weights: Option<PathBuf>,
        #[command(flatten)]
        telemetry: TelemetryArgs,
    },
    /// A server with the live dashboard and a built-in client driving the rotation plant between
    /// two corners around two obstacles, until Ctrl-C (also `demo --dashboard ADDR`).
    Watch {
        /// Lattice cells per axis.
        #[arg(long, default_value_t = 32)]
        cells: u32,
        /// Milliseconds between ticks.
        #[arg(long, default_value_t = 10)]
        pace_ms: u64,
        #[command(flatten)]
        telemetry: TelemetryArgs,
    },
    /// Benchmarks, printing JSON.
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
    /// Every Moving AI map of a directory through the gRPC API at the map's own resolution
    /// (holonomic plant, speed 4, tolerance 0.5, the client's Euler steps of 0.1 s).
    Maps {
        /// Directory of `X.map` files with `X.map.scen` or `X-*.scen` beside them.
        #[arg(long)]
        maps: PathBuf,
        /// Scenarios per map, spread evenly over its file (0 = all).
        #[arg(long, default_value_t = 0)]
        limit: usize,
        /// A running `neuropilot serve` (default: one in this process on a free port).
        #[arg(long)]
        server: Option<String>,
    },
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
    /// Plant in the loop over shared memory: bridge round trip next to a raw iceoryx2 ping-pong.
    Shm(neuropilot::shm::bench::BenchArgs),
    /// Babbling speed and learning curves (error vs samples) for alpha_max in {0, pi/4, pi/2}.
    Learn {
        /// Lattice cells per axis (unit square).
        #[arg(long, default_value_t = 20)]
        cells: usize,
        /// Samples per curve.
        #[arg(long, default_value_t = 6000)]
        samples: usize,
        /// Points per curve.
        #[arg(long, default_value_t = 12)]
        checkpoints: usize,
        /// Seed.
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Also draw the curves into this PNG.
        #[arg(long)]
        plot: Option<PathBuf>,
        /// Samples of the side-by-side Learn-RPC run (model plant vs a plant process over shared
        /// memory); 0 = skip it.
        #[arg(long, default_value_t = 2000)]
        rpc_samples: u64,
    },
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

#[derive(clap::Args)]
struct LearnArgs {
    /// Plant: `linear` (the paper's f0) or `rotation` (Eq. 17).
    #[arg(long)]
    plant: String,
    /// alpha_max of the rotation plant.
    #[arg(long, default_value_t = std::f64::consts::FRAC_PI_2)]
    alpha_max: f64,
    /// Neurons per axis, comma separated.
    #[arg(long, value_delimiter = ',', default_value = "20,20")]
    cells: Vec<usize>,
    /// Lower corner of the box (default all 0).
    #[arg(long, value_delimiter = ',')]
    lower: Option<Vec<f64>>,
    /// Upper corner of the box (default all 1).
    #[arg(long, value_delimiter = ',')]
    upper: Option<Vec<f64>>,
    /// Diagonal neighbours.
    #[arg(long)]
    diagonal: bool,
    /// Receptive-field width in lattice spacings.
    #[arg(long, default_value_t = neuropilot::model::coding::DEFAULT_WIDTH)]
    width: f64,
    /// Receptive-field cutoff in widths.
    #[arg(long, default_value_t = neuropilot::model::coding::DEFAULT_CUTOFF)]
    cutoff: f64,
    /// Babbling samples.
    #[arg(long, default_value_t = 10_000)]
    samples: usize,
    /// Output weights file (.safetensors).
    #[arg(long)]
    out: PathBuf,
    /// Seed.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Rule: regression, gated or printed.
    #[arg(long, default_value = "regression")]
    rule: String,
    /// Schedule: robbins-monro or constant.
    #[arg(long, default_value = "robbins-monro")]
    schedule: String,
    /// Rate of the constant schedule.
    #[arg(long, default_value_t = 0.02)]
    alpha: f64,
    /// Prior weight of the Robbins-Monro schedule.
    #[arg(long, default_value_t = 0.0)]
    n0: f64,
    /// Save atomically every this many samples as well (0 = only at the end).
    #[arg(long, default_value_t = 0)]
    checkpoint_every: usize,
    /// Testing aid: abort the process after writing the final temporary file, before the rename.
    #[arg(long, hide = true)]
    abort_before_commit: bool,
}

fn learn(a: LearnArgs) -> Result<()> {
    use neuropilot::learn as l;
    let n = a.cells.len();
    let coder = neuropilot::model::coding::CoarseCoder::new(a.width, a.cutoff)?;
    let opts = l::LearnOptions {
        plant: l::PlantChoice::parse(&a.plant, a.alpha_max)?,
        lattice: neuropilot::formats::weights::LatticeSpec {
            lower: a.lower.unwrap_or_else(|| vec![0.0; n]),
            upper: a.upper.unwrap_or_else(|| vec![1.0; n]),
            cells: a.cells,
            diagonal: a.diagonal,
        },
        coder,
        samples: a.samples,
        learn: neuropilot::model::learning::LearnConfig {
            rule: l::parse_rule(&a.rule)?,
            schedule: l::parse_schedule(&a.schedule, a.alpha, a.n0)?,
            seed: a.seed,
            ..Default::default()
        },
        out: a.out.clone(),
        checkpoint_every: a.checkpoint_every,
        abort_before_commit: a.abort_before_commit,
    };
    let bar = indicatif::ProgressBar::new(a.samples as u64);
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "babbling [{bar:40}] {pos}/{len} samples ({per_sec}, {eta})",
        )?
        .progress_chars("=> "),
    );
    let summary = l::learn_to_file(&opts, &mut |k| bar.set_position(k as u64))
        .with_context(|| format!("learning into {}", a.out.display()))?;
    bar.finish_and_clear();
    println!("{}", serde_json::to_string_pretty(&summary)?);
    Ok(())
}

/// The live-dashboard demo: an in-process server and a client driving the rotation plant.
fn watch(
    cells: u32,
    pace_ms: u64,
    telemetry: impl FnOnce(&mut neuropilot::telemetry::TelemetryConfig),
) -> Result<()> {
    let mut cfg = neuropilot::telemetry::demo::DemoConfig {
        cells,
        pace: std::time::Duration::from_millis(pace_ms),
        ..Default::default()
    };
    telemetry(&mut cfg.telemetry);
    tokio::runtime::Runtime::new()
        .context("starting the async runtime")?
        .block_on(async move {
            let _guard =
                neuropilot::telemetry::init(&cfg.telemetry).context("starting telemetry")?;
            neuropilot::telemetry::demo::run(cfg, shutdown_signal())
                .await
                .map_err(|e| anyhow::anyhow!(e))
                .context("running the demo")
        })
}

fn main() -> Result<()> {
    let cli = Cli::parse();
    match cli.command {
        Command::Serve {
            listen,
            config,
            weights,
            telemetry,
        } => {
            let store: std::sync::Arc<dyn neuropilot::service::WeightsStore> = match &weights {
                Some(dir) => std::sync::Arc::new(
                    neuropilot::formats::weights::WeightsDir::open(dir)
                        .with_context(|| format!("opening --weights {}", dir.display()))?,
                ),
                None => std::sync::Arc::new(neuropilot::service::NoWeights),
            };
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
                    neuropilot::service::serve_with(listener, config, store, shutdown_signal())
                        .await
                        .context("serving")
                })
        }
        Command::Watch {
            cells,
            pace_ms,
            telemetry,
        } => watch(cells, pace_ms, |t| telemetry.apply(t)),
        Command::Bench {
            what:
                BenchWhat::Tracing {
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
                BenchWhat::Grpc {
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
            clearance,
            server,
            plot,
        } => {
            use neuropilot::scenarios;
            use neuropilot::service::proto;
            let plant = match plant.as_str() {
                "linear" => proto::plant_spec::Kind::Linear(proto::LinearPlant::default()),
                "rotation" => proto::plant_spec::Kind::Rotation(proto::RotationPlant { alpha_max }),
                other => anyhow::bail!("unknown plant {other:?} (linear or rotation)"),
            };
            let setup = scenarios::ScenarioSetup {
                plant: proto::PlantSpec { kind: Some(plant) },
                refine,
                field,
                width,
                solver,
                clearance,
            };
            let world = scenarios::MapWorld::load(&map, &setup)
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
            let bar = indicatif::ProgressBar::new(list.len() as u64);
            let results = match server {
                None => scenarios::run_scenarios(&world, &list, &mut |_| bar.inc(1))?,
                Some(addr) => {
                    let url = if addr.starts_with("http") {
                        addr
                    } else {
                        format!("http://{addr}")
                    };
                    tokio::runtime::Runtime::new()?.block_on(scenarios::run_scenarios_grpc(
                        &url,
                        &world,
                        &list,
                        &mut |_| bar.inc(1),
                    ))?
                }
            };
            bar.finish_and_clear();
            if let Some(dir) = plot {
                scenarios::plot_results(&world, &results, &dir)?;
            }
            let summary = scenarios::summary(&map.display().to_string(), &results);
            println!("{}", serde_json::to_string_pretty(&summary)?);
            Ok(())
        }
        Command::Bench {
            what:
                BenchWhat::Maps {
                    maps,
                    limit,
                    server,
                },
        } => {
            let report = tokio::runtime::Runtime::new()?
                .block_on(neuropilot::bench_maps::run(&maps, limit, server.as_deref()))
                .with_context(|| format!("benchmarking the maps of {}", maps.display()))?;
            println!("{}", serde_json::to_string_pretty(&report)?);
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
        Command::Demo(args) => match args.dashboard {
            Some(addr) => watch(32, 10, |t| t.dashboard = Some(addr)),
            None => neuropilot::demo::main(&args),
        },
        Command::Plant(args) => neuropilot::shm::plant_process::main(&args),
        Command::Bench {
            what: BenchWhat::Shm(args),
        } => neuropilot::shm::bench::main(&args),
        Command::Learn(args) => learn(args),
        Command::Bench {
            what:
                BenchWhat::Learn {
                    cells,
                    samples,
                    checkpoints,
                    seed,
                    plot,
                    rpc_samples,
                },
        } => {
            let mut v = neuropilot::learn::bench_learn(cells, samples, checkpoints, seed)?;
            if rpc_samples > 0 {
                let rpc = tokio::runtime::Runtime::new()
                    .context("starting the async runtime")?
                    .block_on(neuropilot::service::bench::learn_rpc(
                        cells as u32,
                        rpc_samples,
                        seed,
                    ))
                    .map_err(|e| anyhow::anyhow!(e))
                    .context("the Learn RPC bench")?;
                v["learn_rpc"] = rpc;
            }
            if let Some(p) = plot {
                neuropilot::learn::plot_bench(&v, &p)?;
            }
            println!("{}", serde_json::to_string_pretty(&v)?);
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
