//! `neuropilot bench …`: the benches, each printing JSON.

use super::SolverArg;
use anyhow::{anyhow, Context, Result};
use neuropilot::apps::bench;
use std::path::PathBuf;

/// A random-obstacle lattice problem (shared by `bench solve` and `export laplacian`).
#[derive(clap::Args)]
pub struct ProblemArgs {
    /// Cells per axis, comma separated (e.g. 256,256 or 10,10,10,10,10,10).
    #[arg(long, value_delimiter = ',', required = true)]
    pub cells: Vec<usize>,
    /// Probability that a cell is an obstacle.
    #[arg(long, default_value_t = 0.2)]
    pub obstacles: f64,
    /// Seed of the obstacles, start and target.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
}

/// Arguments of `neuropilot bench shm`.
#[derive(Debug, Clone, clap::Args)]
pub struct ShmArgs {
    /// Neurons per axis of the square world.
    #[arg(long, default_value_t = 32)]
    pub cells: usize,
    /// Control steps measured per bridge phase.
    #[arg(long, default_value_t = 5000)]
    pub steps: usize,
    /// Raw pings measured.
    #[arg(long, default_value_t = 10000)]
    pub pings: usize,
    /// Unmeasured warm-up iterations before each phase.
    #[arg(long, default_value_t = 300)]
    pub warmup: usize,
    /// Spin (µs) of the plant process before it sleeps (`neuropilot plant --spin-us`); a second
    /// plant with no spin runs the handler phase once more for comparison.
    #[arg(long, default_value_t = 500)]
    pub spin_us: u64,
    /// CPU time (µs) the no-op handler burns per state: a stand-in for a tick that touches no
    /// memory, to tell the transport's cost from effects of a long tick on wake-ups.
    #[arg(long, default_value_t = 0)]
    pub noop_busy_us: u64,
}

/// The benches.
#[derive(clap::Subcommand)]
pub enum What {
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
    /// Random worlds of 3–10 boxes and 0–3 balls in the unit square, cube or 6-cube through the
    /// gRPC API (holonomic plant, every controller setting default, Euler steps of a quarter
    /// spacing), paths against a fine-grid optimum; prints `{"scenarios", "reached",
    /// "collisions", "stalled", "median", "p90", "tick_p50_us"}`.
    Worlds {
        /// Dimension: 2, 3 or 6.
        #[arg(long, default_value_t = 2)]
        dim: usize,
        /// Worlds drawn (four start–target pairs each).
        #[arg(long, default_value_t = 12)]
        worlds: usize,
        /// Seed of the generator.
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Also print every scenario not reached, under `failures`.
        #[arg(long)]
        failures: bool,
        /// A running `neuropilot serve` (default: one in this process on a free port).
        #[arg(long)]
        server: Option<String>,
    },
    /// A drive whose replica drains under it, on two in-process replicas: what re-creating
    /// the session on the other one costs the client (the map's longest scenario, `bench
    /// maps`' session); prints medians over the rounds.
    Failover {
        /// A Moving AI map with its scenario file beside it.
        #[arg(long)]
        map: PathBuf,
        /// Rounds, each with two fresh replicas.
        #[arg(long, default_value_t = 5)]
        rounds: usize,
        /// Ticks before the serving replica is told to stop.
        #[arg(long, default_value_t = 20)]
        at: usize,
        /// Ticks per second of the client (0 = as fast as it goes; a fast drive may end on the
        /// draining replica before the session is ready elsewhere).
        #[arg(long, default_value_t = 100.0)]
        rate: f64,
    },
    /// Health checks and a small session's ticks on a quiet server, then beside heavy requests
    /// of every class the limits count (long ticks on four streams, Learns, large GetFields,
    /// 512² grid builds, builds given up after 50 ms, requests past a limit, idle
    /// connections); prints both phases' percentiles and the refusals' latency.
    Contention {
        /// Seconds of each phase.
        #[arg(long, default_value_t = 20.0)]
        seconds: f64,
        /// A running `neuropilot serve` (default: one in this process on a free port).
        #[arg(long)]
        server: Option<String>,
        /// The process id of `--server`, to report its resident memory.
        #[arg(long, requires = "server")]
        server_pid: Option<u32>,
        /// `limits.max_total_memory_bytes` of the server in this process (default: the
        /// default); with `--server`, the limit that server was given, to report beside its
        /// memory.
        #[arg(long)]
        max_total_memory_bytes: Option<u64>,
    },
    /// Many sessions at once over gRPC (client-side holonomic plants on StreamControl), on one
    /// shared world or each on a random world of its own, against a `neuropilot serve` child (or
    /// `--server`); prints throughput, round-trip percentiles, the server's peak RSS and threads.
    Fleet {
        /// Sessions open at once.
        #[arg(long, default_value_t = 100)]
        sessions: usize,
        /// Cells of every world's occupancy grid (and lattice), comma-separated.
        #[arg(long, value_delimiter = ',', default_value = "64,64")]
        cells: Vec<usize>,
        /// Probability that a cell is blocked.
        #[arg(long, default_value_t = 0.1)]
        obstacles: f64,
        /// Seed of the worlds (session i's is seed + i without --shared-world).
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Every session on one world.
        #[arg(long)]
        shared_world: bool,
        /// Ticks per session.
        #[arg(long, default_value_t = 100)]
        ticks: usize,
        /// Ticks per second per session (default: as fast as replies come).
        #[arg(long, default_value_t = 0.0)]
        rate: f64,
        /// A running `neuropilot serve` (default: a child process of this one).
        #[arg(long)]
        server: Option<String>,
        /// The process id of `--server`, to sample its memory and threads.
        #[arg(long, requires = "server")]
        server_pid: Option<u32>,
        /// Instead of the load: robots of one fleet that must avoid each other, `swap` (8
        /// robots, opposite corners of an open 64² map) or `crossing` (two groups of 16 through
        /// a junction of a 128² map); prints whether all reached and how close any two came.
        #[arg(long)]
        scenario: Option<String>,
        /// The scenario's map side in cells (default: its full size).
        #[arg(long)]
        size: Option<usize>,
        /// The scenario's robot radius in cells.
        #[arg(long, default_value_t = 1.5)]
        radius: f64,
        /// Run the scenario with `fleet` unset (each robot as if alone).
        #[arg(long)]
        no_fleet: bool,
        /// Where the scenario writes its paths (CSV) and picture (PNG).
        #[arg(long)]
        out: Option<std::path::PathBuf>,
        /// Rounds before the scenario gives up.
        #[arg(long, default_value_t = 4000)]
        max_rounds: usize,
    },
    /// Chaos (sessions created and closed, streams and learning cancelled, refused requests,
    /// plant processes killed) next to well-behaved clients; the server's threads, memory and
    /// descriptors before and after, and health's p99 meanwhile.
    Soak {
        /// Clients at once (a fifth drive well, the rest make chaos).
        #[arg(long, default_value_t = 50)]
        sessions: usize,
        /// Seconds the clients run.
        #[arg(long, default_value_t = 300.0)]
        seconds: f64,
        /// A running `neuropilot serve` (default: one in this process on a free port).
        #[arg(long)]
        server: Option<String>,
        /// The process id of `--server`, to report its threads, memory and descriptors.
        #[arg(long, requires = "server")]
        server_pid: Option<u32>,
        /// Seed of the chaos.
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Leave plant processes out (no `neuropilot plant` is started or killed).
        #[arg(long)]
        no_plants: bool,
        /// Seconds of the same load before the start is measured (default: as long as
        /// `--seconds`, at least 5).
        #[arg(long)]
        warmup: Option<f64>,
    },
    /// Relax the field tick after tick as the plant moves one lattice step per tick.
    Solve {
        #[command(flatten)]
        problem: ProblemArgs,
        /// The solver.
        #[arg(long, value_enum, default_value_t = SolverArg::Auto)]
        solver: SolverArg,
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
    Shm(ShmArgs),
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

fn print(v: &serde_json::Value) -> Result<()> {
    println!("{}", serde_json::to_string_pretty(v)?);
    Ok(())
}

/// Runs a bench and prints its JSON.
pub fn run(what: What) -> Result<()> {
    match what {
        What::Maps {
            maps,
            limit,
            server,
        } => print(
            &super::block_on(bench::maps::run(&maps, limit, server.as_deref()))?
                .with_context(|| format!("benchmarking the maps of {}", maps.display()))?,
        ),
        What::Failover {
            map,
            rounds,
            at,
            rate,
        } => print(
            &super::block_on(bench::failover::run(&map, rounds, at, rate))?
                .with_context(|| format!("the fail-over bench on {}", map.display()))?,
        ),
        What::Worlds {
            dim,
            worlds,
            seed,
            failures,
            server,
        } => {
            let (mut figures, runs) =
                super::block_on(bench::worlds::run(dim, worlds, seed, server.as_deref()))?
                    .with_context(|| format!("benchmarking {worlds} worlds in {dim}-D"))?;
            if failures {
                let bad: Vec<_> = runs.iter().filter(|r| r.outcome != "reached").collect();
                figures["failures"] = serde_json::to_value(bad)?;
            }
            print(&figures)
        }
        What::Contention {
            seconds,
            server,
            server_pid,
            max_total_memory_bytes,
        } => {
            let target = bench::contention::Target {
                server,
                server_pid,
                max_total_memory_bytes,
            };
            print(
                &super::block_on(bench::contention::run(seconds, &target))?
                    .context("the contention bench")?,
            )
        }
        What::Fleet {
            sessions,
            cells,
            obstacles,
            seed,
            shared_world,
            ticks,
            rate,
            server,
            server_pid,
            scenario,
            size,
            radius,
            no_fleet,
            out,
            max_rounds,
        } => {
            if let Some(name) = scenario {
                use bench::fleet_scenario::{Scenario, ScenarioOptions};
                let scenario = Scenario::from_name(&name)
                    .with_context(|| format!("--scenario {name:?}: swap or crossing"))?;
                let o = ScenarioOptions {
                    size: size.unwrap_or(scenario.full_size()),
                    radius,
                    fleet: !no_fleet,
                    max_rounds,
                    out,
                    ..ScenarioOptions::new(scenario)
                };
                let v = super::block_on(bench::fleet_scenario::bench(server, o))?
                    .context("the fleet scenario")?;
                return print(&v);
            }
            let o = bench::fleet::FleetOptions {
                sessions,
                cells,
                obstacles,
                seed,
                shared_world,
                ticks,
                rate,
                server,
                server_pid,
            };
            print(&super::block_on(bench::fleet::run(&o))?.context("the fleet bench")?)
        }
        What::Soak {
            sessions,
            seconds,
            server,
            server_pid,
            seed,
            no_plants,
            warmup,
        } => print(
            &super::block_on(bench::soak::run(&bench::soak::SoakOptions {
                sessions,
                seconds,
                server,
                server_pid,
                seed,
                plants: !no_plants,
                warmup_seconds: warmup,
            }))?
            .context("the soak")?,
        ),
        What::Solve {
            problem,
            solver,
            ticks,
            tolerance,
            max_iterations,
        } => {
            let report = bench::solve::run_solve(&bench::solve::SolveBench {
                cells: problem.cells,
                obstacles: problem.obstacles,
                seed: problem.seed,
                solver: solver.name().to_string(),
                ticks,
                tolerance,
                max_iterations,
            })
            .map_err(|e| anyhow!(e))?;
            println!("{}", serde_json::to_string(&report)?);
            Ok(())
        }
        What::Shm(a) => print(&bench::shm::run(&bench::shm::BenchOptions {
            cells: a.cells,
            steps: a.steps,
            pings: a.pings,
            warmup: a.warmup,
            spin_us: a.spin_us,
            noop_busy_us: a.noop_busy_us,
        })?),
        What::Learn {
            cells,
            samples,
            checkpoints,
            seed,
            plot,
            rpc_samples,
        } => {
            let mut v = neuropilot::apps::learn::bench_learn(cells, samples, checkpoints, seed)?;
            if rpc_samples > 0 {
                v["learn_rpc"] =
                    super::block_on(bench::grpc::learn_rpc(cells as u32, rpc_samples, seed))?
                        .map_err(|e| anyhow!(e))
                        .context("the Learn RPC bench")?;
            }
            if let Some(p) = plot {
                neuropilot::apps::learn::plot_bench(&v, &p)?;
            }
            print(&v)
        }
        What::Grpc {
            cells,
            ticks,
            streams,
        } => print(
            &super::block_on(bench::grpc::grpc(cells, ticks, streams))?
                .map_err(|e| anyhow!(e))
                .context("running the gRPC bench")?,
        ),
        What::Tracing {
            cells,
            ticks,
            rounds,
            trace_file,
        } => print(
            &super::block_on(bench::tracing::run(cells, ticks, rounds, &trace_file))?
                .map_err(|e| anyhow!(e))
                .context("running the tracing bench")?,
        ),
    }
}
