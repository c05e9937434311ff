//! `neuropilot bench maps`: every Moving AI map of a directory driven through the gRPC API the way
//! a new user drives it: the map at its own resolution (`cells` left to the service, box
//! `[0, W] × [0, H]`), a holonomic plant (`linear`, F = I₂), `speed = 4`, `tolerance = 0.5`,
//! everything else default, the client's own Euler steps of `dt = 0.1` over `StreamControl`,
//! start and goal at the centres of the `.scen` file's cells. Each path is checked at a quarter of
//! each step against the map's blocked cells and the box.

use crate::apps::scenarios::{parse_scen, spread, Scenario};
use crate::client::{holonomic_plant, world_from_movingai, Client, ClientError, LoopEnd};
use crate::grpc::{proto, RunningServer};
use crate::model::closed_loop::dist;
use crate::model::obstacles::OccupancyGrid;
use crate::service::{NoWeights, ServiceConfig};
use serde_json::{json, Value};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

/// Cruise speed of the bench's sessions (cells per second).
pub const SPEED: f64 = 4.0;
/// Reach tolerance (cells).
pub const TOLERANCE: f64 = 0.5;
/// The client's Euler step (seconds): 0.4 cells at cruise speed, within the tolerance.
pub const DT: f64 = 0.1;

/// What can stop the bench.
#[derive(Debug, thiserror::Error)]
pub enum BenchError {
    /// A file could not be read.
    #[error("{path}: {why}")]
    Io {
        /// The file or directory.
        path: String,
        /// Why.
        why: String,
    },
    /// A scenario file is malformed.
    #[error(transparent)]
    Model(#[from] crate::model::ModelError),
    /// A map file is malformed.
    #[error(transparent)]
    Map(#[from] crate::formats::maps::MapError),
    /// The client failed.
    #[error(transparent)]
    Client(#[from] ClientError),
    /// The in-process server did not start.
    #[error("cannot start the in-process server: {0}")]
    Serve(String),
}

/// The maps of `dir` with their scenario files: each `X.map` with `X.map.scen`, or else the first
/// `X-*.scen` by name.
pub fn maps_in(dir: &Path) -> Result<Vec<(PathBuf, PathBuf)>, BenchError> {
    let io = |e: std::io::Error| BenchError::Io {
        path: dir.display().to_string(),
        why: e.to_string(),
    };
    let mut names: Vec<PathBuf> = std::fs::read_dir(dir)
        .map_err(io)?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .collect();
    names.sort();
    let mut out = Vec::new();
    for map in names
        .iter()
        .filter(|p| p.extension().is_some_and(|e| e == "map"))
    {
        let stem = map
            .file_stem()
            .unwrap_or_default()
            .to_string_lossy()
            .to_string();
        let exact = dir.join(format!("{stem}.map.scen"));
        let scen = if exact.exists() {
            Some(exact)
        } else {
            names
                .iter()
                .find(|p| {
                    let n = p.file_name().unwrap_or_default().to_string_lossy();
                    n.starts_with(&format!("{stem}-")) && n.ends_with(".scen")
                })
                .cloned()
        };
        if let Some(s) = scen {
            out.push((map.clone(), s));
        }
    }
    Ok(out)
}

/// The session request of the bench for a map.
pub fn request(map: &Path) -> Result<proto::CreateSessionRequest, BenchError> {
    Ok(proto::CreateSessionRequest {
        world_ref: String::new(),
        world: Some(world_from_movingai(map)?),
        plant: Some(holonomic_plant(2)),
        controller: Some(proto::ControllerSpec {
            speed: SPEED,
            tolerance: TOLERANCE,
            ..Default::default()
        }),
    })
}

/// True when the step from `a` to `b`, sampled at a quarter of the step, enters a blocked cell of
/// `grid` (over `[0, W] × [0, H]`) or leaves the box.
pub fn step_collides(grid: &OccupancyGrid, a: &[f64], b: &[f64]) -> bool {
    let (w, h) = (grid.shape()[0], grid.shape()[1]);
    [0.25, 0.5, 0.75, 1.0].iter().any(|t| {
        let x = a[0] + t * (b[0] - a[0]);
        let y = a[1] + t * (b[1] - a[1]);
        if !(0.0..=w as f64).contains(&x) || !(0.0..=h as f64).contains(&y) {
            return true;
        }
        let cx = (x.floor() as usize).min(w - 1);
        let cy = (y.floor() as usize).min(h - 1);
        grid.occupied()[cy * w + cx]
    })
}

/// One scenario's result.
#[derive(Debug, Clone, serde::Serialize)]
pub struct Run {
    /// The scenario.
    pub scenario: Scenario,
    /// `reached`, `stalled`, `out_of_steps`, `collision`, `no_path` or `error`.
    pub outcome: String,
    /// Path length over the optimum (reached runs).
    pub ratio: f64,
    /// Steps taken.
    pub steps: usize,
    /// The error, when the server refused.
    pub error: Option<String>,
}

fn percentile(sorted: &[f64], p: f64) -> f64 {
    if sorted.is_empty() {
        return 0.0;
    }
    sorted[((sorted.len() - 1) as f64 * p).round() as usize]
}

/// Drives `scenarios` on `map` through the server at `url` with the session `req` (the bench's
/// [`request`], or another over the same box); returns the map's JSON entry and the runs.
pub async fn bench_map(
    url: &str,
    map: &Path,
    req: proto::CreateSessionRequest,
    scenarios: &[Scenario],
) -> Result<(Value, Vec<Run>), BenchError> {
    let grid = crate::formats::maps::read_movingai(map)?;
    let mut client = Client::connect(url).await?;
    let t0 = Instant::now();
    let info = client.create_session(req).await?;
    let setup_s = t0.elapsed().as_secs_f64();
    let euler = |q: &[f64], u: &[f64], dt: f64| -> Vec<f64> {
        q.iter().zip(u).map(|(x, v)| x + dt * v).collect()
    };
    let mut runs = Vec::new();
    let (mut ticks, mut round_trips, mut first_ticks) = (Vec::new(), Vec::new(), Vec::new());
    for sc in scenarios {
        let start = [sc.start[0] as f64 + 0.5, sc.start[1] as f64 + 0.5];
        let goal = [sc.goal[0] as f64 + 0.5, sc.goal[1] as f64 + 0.5];
        let budget = (sc.optimal / (SPEED * DT) * 5.0) as usize + 1_000;
        let run = match client
            .drive(&info.session_id, &start, &goal, euler, DT, budget)
            .await
        {
            Ok(run) => {
                if let Some((first, rest)) = run.compute_ms.split_first() {
                    first_ticks.push(*first);
                    ticks.extend_from_slice(rest);
                }
                round_trips.extend(run.round_trip_ms.iter().skip(1));
                let collided = run
                    .states
                    .windows(2)
                    .any(|w| step_collides(&grid, &w[0], &w[1]));
                let length: f64 = run.states.windows(2).map(|w| dist(&w[0], &w[1])).sum();
                let outcome = match (collided, run.end) {
                    (true, _) => "collision",
                    (false, LoopEnd::Reached) => "reached",
                    (false, LoopEnd::Stalled) => "stalled",
                    (false, LoopEnd::OutOfSteps) => "out_of_steps",
                };
                Run {
                    scenario: sc.clone(),
                    outcome: outcome.into(),
                    ratio: if sc.optimal > 0.0 {
                        length / sc.optimal
                    } else {
                        1.0
                    },
                    steps: run.states.len() - 1,
                    error: None,
                }
            }
            Err(ClientError::Status(s)) => Run {
                scenario: sc.clone(),
                outcome: if s.code() == tonic::Code::FailedPrecondition {
                    "no_path".into()
                } else {
                    "error".into()
                },
                ratio: 0.0,
                steps: 0,
                error: Some(s.message().to_string()),
            },
            Err(e) => return Err(e.into()),
        };
        runs.push(run);
    }
    let _ = client.close(&info.session_id).await;
    let count = |o: &str| runs.iter().filter(|r| r.outcome == o).count();
    let mut ratios: Vec<f64> = runs
        .iter()
        .filter(|r| r.outcome == "reached" && r.scenario.optimal > 0.0)
        .map(|r| r.ratio)
        .collect();
    ratios.sort_by(f64::total_cmp);
    ticks.sort_by(f64::total_cmp);
    round_trips.sort_by(f64::total_cmp);
    first_ticks.sort_by(f64::total_cmp);
    let entry = json!({
        "map": map.file_stem().unwrap_or_default().to_string_lossy(),
        "scenarios": runs.len(),
        "reached": count("reached"),
        "no_path": count("no_path"),
        "collisions": count("collision"),
        "stalled": count("stalled"),
        "out_of_steps": count("out_of_steps"),
        "errors": count("error"),
        "median_ratio": percentile(&ratios, 0.5),
        "p90_ratio": percentile(&ratios, 0.9),
        "max_ratio": percentile(&ratios, 1.0),
        "setup_s": setup_s,
        "tick_p50_ms": percentile(&ticks, 0.5),
        "round_trip_p50_ms": percentile(&round_trips, 0.5),
        "new_target_p50_ms": percentile(&first_ticks, 0.5),
        "new_target_max_ms": percentile(&first_ticks, 1.0),
        "neurons": info.active_neurons,
        "memory_bytes": info.memory_bytes,
        "world_bytes": info.world_bytes,
    });
    Ok((entry, runs))
}

/// The whole bench: every map of `dir` (`limit` scenarios each, spread evenly, 0 = all) against
/// `server`, or an in-process server on a free loopback port when `None`. Returns the report;
/// `failures` lists every scenario not reached.
pub async fn run(dir: &Path, limit: usize, server: Option<&str>) -> Result<Value, BenchError> {
    let local = match server {
        Some(_) => None,
        None => Some(
            RunningServer::start(
                ([127, 0, 0, 1], 0).into(),
                ServiceConfig::default(),
                Arc::new(NoWeights),
            )
            .await
            .map_err(|e| BenchError::Serve(e.to_string()))?,
        ),
    };
    let url = match (server, &local) {
        (Some(s), _) if s.starts_with("http") => s.to_string(),
        (Some(s), _) => format!("http://{s}"),
        (None, Some(l)) => l.url(),
        (None, None) => unreachable!("a local server is started when none is given"),
    };
    let mut maps = Vec::new();
    let mut failures = Vec::new();
    let (mut reached, mut total) = (0, 0);
    for (map, scen) in maps_in(dir)? {
        let text = std::fs::read_to_string(&scen).map_err(|e| BenchError::Io {
            path: scen.display().to_string(),
            why: e.to_string(),
        })?;
        let list = spread(parse_scen(&scen.display().to_string(), &text)?, limit);
        let (entry, runs) = bench_map(&url, &map, request(&map)?, &list).await?;
        reached += entry["reached"].as_u64().unwrap_or(0);
        total += list.len() as u64;
        for r in runs.into_iter().filter(|r| r.outcome != "reached") {
            failures.push(json!({"map": entry["map"], "run": r}));
        }
        maps.push(entry);
    }
    if let Some(l) = local {
        let _ = l.shutdown().await;
    }
    Ok(json!({
        "maps": maps,
        "reached": reached,
        "scenarios": total,
        "failures": failures,
    }))
}
