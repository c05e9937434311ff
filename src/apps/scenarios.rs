//! Moving AI benchmark scenarios: drive the plant through a `.map` from each scenario's start to its
//! goal and compare the path with the grid optimum (`neuropilot scenarios`).
//!
//! The map goes to the service's session builder as a `CreateSessionRequest` (an occupancy world
//! with `cells` left to the service, or refined by `--refine`); the box is the unit square scaled
//! to the map's aspect (`[0, W/s] × [0, H/s]`, `s = max(W, H)`), so the paper's rotation plant
//! (defined on the unit square) applies unchanged. Cell `(x, y)` of the file is grid cell
//! `(x, y)`; a scenario's start and goal are the centres of their cells. The run is either in this
//! process, with the library controller built from the same request exactly as the service builds
//! a session ([`SessionPlan`]), or against a running server over gRPC. Path lengths are reported
//! in cells, against the scenario's optimal 8-connected length.

use crate::client::{Client, LoopEnd};
use crate::grpc::proto;
use crate::model::closed_loop::{dist, drive, segment_hits, Controller, DriveOptions, Outcome};
use crate::model::grid::Discretization;
use crate::model::obstacles::OccupancyGrid;
use crate::model::plant::rk4_step;
use crate::model::ModelError;
use crate::service::plan::SessionPlan;
use crate::service::{NoWeights, ServiceConfig, ServiceError};
use serde::Serialize;
use std::path::Path;
use std::sync::Arc;
use std::time::Instant;

/// One scenario line.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Scenario {
    /// Bucket (difficulty class).
    pub bucket: u32,
    /// Start cell (x, y).
    pub start: [usize; 2],
    /// Goal cell (x, y).
    pub goal: [usize; 2],
    /// Optimal 8-connected path length in cells.
    pub optimal: f64,
}

/// Parses a `.scen` file (`version 1`, tab-separated
/// `bucket map width height startx starty goalx goaly optimal`).
pub fn parse_scen(name: &str, text: &str) -> Result<Vec<Scenario>, ModelError> {
    let bad = |line: usize, why: &str| ModelError::Map {
        source_name: name.to_string(),
        why: format!("line {line}: {why}"),
    };
    let mut out = Vec::new();
    for (no, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() || line.starts_with("version") {
            continue;
        }
        let f: Vec<&str> = line.split_whitespace().collect();
        if f.len() < 9 {
            return Err(bad(no + 1, "expected 9 fields"));
        }
        let num = |k: usize| -> Result<usize, ModelError> {
            f[k].parse().map_err(|_| bad(no + 1, "bad integer"))
        };
        let n = f.len();
        out.push(Scenario {
            bucket: f[0].parse().map_err(|_| bad(no + 1, "bad bucket"))?,
            start: [num(n - 5)?, num(n - 4)?],
            goal: [num(n - 3)?, num(n - 2)?],
            optimal: f[n - 1]
                .parse()
                .ok()
                .filter(|x: &f64| x.is_finite() && *x >= 0.0)
                .ok_or_else(|| bad(no + 1, "bad optimal length"))?,
        });
    }
    Ok(out)
}

/// What one scenario run gave.
#[derive(Debug, Clone, Serialize)]
pub struct ScenarioResult {
    /// Position in the run (the picture `scenario-K.png`).
    pub index: usize,
    /// The scenario.
    pub scenario: Scenario,
    /// How it ended.
    pub outcome: Option<Outcome>,
    /// Path length in cells.
    pub path_cells: f64,
    /// Path length over the optimum.
    pub ratio: f64,
    /// Control steps.
    pub steps: usize,
    /// Mean wall time per tick in milliseconds.
    pub ms_per_tick: f64,
    /// Error message when the run could not start (e.g. start in an obstacle).
    pub error: Option<String>,
    /// The path (box units), kept for pictures; not serialised.
    #[serde(skip)]
    pub path: Vec<[f64; 2]>,
}

/// How `neuropilot scenarios` sets a map up: the flags that override the service's defaults.
#[derive(Debug, Clone, PartialEq)]
pub struct ScenarioSetup {
    /// The plant.
    pub plant: proto::PlantSpec,
    /// Neurons per map cell and axis; `None` = the service's choice (one per cell).
    pub refine: Option<usize>,
    /// Field mode name; empty = the service's default for occupancy worlds.
    pub field: String,
    /// Receptive-field width in spacings; 0 = the service's default.
    pub width: f64,
    /// Solver name; empty = the service's default.
    pub solver: String,
    /// Clearance in map cells; `None` = the service's default.
    pub clearance: Option<f64>,
}

/// A map set up for driving: the request the service gets and the box geometry.
#[derive(Debug, Clone)]
pub struct MapWorld {
    /// The map.
    pub grid: OccupancyGrid,
    /// What a client sends to `CreateSession`.
    pub request: proto::CreateSessionRequest,
    /// Box units per map cell.
    pub cell: f64,
}

impl MapWorld {
    /// Loads a Moving AI map.
    pub fn load(path: &Path, setup: &ScenarioSetup) -> Result<Self, ModelError> {
        MapWorld::from_grid(crate::formats::maps::read_movingai(path)?, setup)
    }

    /// A map on the unit square scaled to its aspect (`[0, W/s] × [0, H/s]`, `s = max(W, H)`),
    /// so that the paper's rotation plant, defined on the unit square, applies unchanged.
    pub fn from_grid(grid: OccupancyGrid, setup: &ScenarioSetup) -> Result<Self, ModelError> {
        if let Some(r) = setup.refine {
            if !(1..=8).contains(&r) {
                return Err(ModelError::invalid(
                    "refine",
                    format!("{r} (must be 1..=8)"),
                ));
            }
        }
        let (w, h) = (grid.shape()[0], grid.shape()[1]);
        let s = w.max(h) as f64;
        let cell = 1.0 / s;
        let mut world =
            crate::client::world_from_grid(&grid, &[0.0, 0.0], &[w as f64 / s, h as f64 / s]);
        if let Some(r) = setup.refine {
            world.cells = vec![(w * r) as u32, (h * r) as u32];
        }
        world.receptive_field = setup.width;
        world.clearance = setup.clearance.map(|c| c * cell);
        let request = proto::CreateSessionRequest {
            world_ref: String::new(),
            world: Some(world),
            plant: Some(setup.plant.clone()),
            controller: Some(proto::ControllerSpec {
                field: setup.field.clone(),
                solver: setup.solver.clone(),
                tolerance: 0.5 * cell,
                ..Default::default()
            }),
        };
        Ok(MapWorld {
            grid,
            request,
            cell,
        })
    }

    /// Centre of cell (x, y) in box units.
    pub fn cell_centre(&self, c: [usize; 2]) -> [f64; 2] {
        [
            (c[0] as f64 + 0.5) * self.cell,
            (c[1] as f64 + 0.5) * self.cell,
        ]
    }

    /// What the service makes of the request (default limits, no weights directory).
    pub fn plan(&self) -> Result<SessionPlan, ServiceError> {
        crate::grpc::spec::plan(&self.request, &NoWeights, &ServiceConfig::default())
    }

    #[allow(clippy::too_many_arguments)]
    fn result(
        &self,
        index: usize,
        sc: &Scenario,
        outcome: Option<Outcome>,
        path: Vec<Vec<f64>>,
        ticks: usize,
        secs: f64,
        error: Option<String>,
    ) -> ScenarioResult {
        let length: f64 = path.windows(2).map(|w| dist(&w[0], &w[1])).sum();
        let path_cells = length / self.cell;
        ScenarioResult {
            index,
            scenario: sc.clone(),
            outcome,
            path_cells,
            ratio: if sc.optimal > 0.0 {
                path_cells / sc.optimal
            } else {
                1.0
            },
            steps: path.len().saturating_sub(1),
            ms_per_tick: if ticks > 0 {
                secs * 1e3 / ticks as f64
            } else {
                0.0
            },
            error,
            path: path.iter().map(|q| [q[0], q[1]]).collect(),
        }
    }
}

/// The step budget of a scenario: forty integration steps per cell of the optimum, at least 2000.
fn budget(sc: &Scenario) -> usize {
    ((sc.optimal * 40.0) as usize).max(2_000)
}

/// Runs `scenarios` on `world` in this process, with the library controller built exactly as the
/// service builds a session from `world.request`; one controller reused (its solver's caches
/// per layout survive across scenarios).
pub fn run_scenarios(
    world: &MapWorld,
    scenarios: &[Scenario],
    progress: &mut dyn FnMut(&ScenarioResult),
) -> Result<Vec<ScenarioResult>, ServiceError> {
    let plan = world.plan()?;
    let plant = plan.plant.clone();
    let config = plan.controller_config();
    let mut ctl = Controller::new(
        Arc::new(plan.lattice.clone()),
        plan.obstacles.clone(),
        plan.settings.commands.clone(),
        config,
    )?;
    let mut results = Vec::new();
    for (index, sc) in scenarios.iter().enumerate() {
        let start = world.cell_centre(sc.start);
        let goal = world.cell_centre(sc.goal);
        let opts = DriveOptions {
            max_steps: budget(sc),
            ..DriveOptions::default()
        };
        let t0 = Instant::now();
        let r = match drive(&mut ctl, plant.as_ref(), &start, &goal, &opts) {
            Ok(traj) => world.result(
                index,
                sc,
                traj.outcome,
                traj.states.clone(),
                traj.steps() + 1,
                t0.elapsed().as_secs_f64(),
                None,
            ),
            Err(e) => world.result(index, sc, None, vec![], 0, 0.0, Some(e.to_string())),
        };
        progress(&r);
        results.push(r);
    }
    Ok(results)
}

/// Runs `scenarios` on `world` through a running server at `url`: one session from
/// `world.request`, each scenario a closed loop over `StreamControl` with the plant model's RK4
/// steps of a quarter cell at cruise speed (the library run's steps), checked against the map at
/// quarter steps.
pub async fn run_scenarios_grpc(
    url: &str,
    world: &MapWorld,
    scenarios: &[Scenario],
    progress: &mut (dyn FnMut(&ScenarioResult) + Send),
) -> Result<Vec<ScenarioResult>, crate::client::ClientError> {
    let plan = world.plan().map_err(tonic::Status::from)?;
    let plant = plan.plant.clone();
    let mut client = Client::connect(url).await?;
    let info = client.create_session(world.request.clone()).await?;
    let dt = 0.25 * world.cell / info.speed;
    let mut results = Vec::new();
    for (index, sc) in scenarios.iter().enumerate() {
        let start = world.cell_centre(sc.start);
        let goal = world.cell_centre(sc.goal);
        let step = |q: &[f64], u: &[f64], dt: f64| {
            let mut next = vec![0.0; q.len()];
            rk4_step(plant.as_ref(), q, u, dt, &mut next);
            next
        };
        let t0 = Instant::now();
        let r = match client
            .drive(&info.session_id, &start, &goal, step, dt, budget(sc))
            .await
        {
            Ok(run) => {
                let collided = run.states.windows(2).any(|w| {
                    segment_hits(&plan.obstacles, &w[0], &w[1])
                        || plan.lattice.check_point("state", &w[1]).is_err()
                });
                let outcome = if collided {
                    Outcome::Collision
                } else {
                    match run.end {
                        LoopEnd::Reached => Outcome::Reached,
                        LoopEnd::Stalled => Outcome::Stalled,
                        LoopEnd::OutOfSteps => Outcome::OutOfSteps,
                    }
                };
                let ticks = run.round_trip_ms.len();
                world.result(
                    index,
                    sc,
                    Some(outcome),
                    run.states,
                    ticks,
                    t0.elapsed().as_secs_f64(),
                    None,
                )
            }
            Err(e) => world.result(index, sc, None, vec![], 0, 0.0, Some(e.to_string())),
        };
        progress(&r);
        results.push(r);
    }
    let _ = client.close(&info.session_id).await;
    Ok(results)
}

/// Picks `limit` scenarios spread evenly over the list (all when `limit` is 0 or larger).
pub fn spread(scenarios: Vec<Scenario>, limit: usize) -> Vec<Scenario> {
    if limit == 0 || limit >= scenarios.len() {
        return scenarios;
    }
    let n = scenarios.len();
    (0..limit)
        .map(|k| scenarios[k * n / limit].clone())
        .collect()
}

/// The JSON summary of a scenario run.
pub fn summary(map: &str, results: &[ScenarioResult]) -> serde_json::Value {
    let reached: Vec<&ScenarioResult> = results
        .iter()
        .filter(|r| r.outcome == Some(Outcome::Reached))
        .collect();
    let mut ratios: Vec<f64> = reached.iter().map(|r| r.ratio).collect();
    ratios.sort_by(f64::total_cmp);
    let pick = |p: f64| {
        if ratios.is_empty() {
            0.0
        } else {
            ratios[((ratios.len() - 1) as f64 * p).round() as usize]
        }
    };
    let collisions = results
        .iter()
        .filter(|r| r.outcome == Some(Outcome::Collision))
        .count();
    let ticks: usize = results.iter().map(|r| r.steps + 1).sum();
    let ms: f64 = results
        .iter()
        .map(|r| r.ms_per_tick * (r.steps + 1) as f64)
        .sum();
    let mut by_ratio = reached.clone();
    by_ratio.sort_by(|a, b| b.ratio.total_cmp(&a.ratio));
    let longest: Vec<serde_json::Value> = by_ratio
        .iter()
        .take(5)
        .map(|r| {
            serde_json::json!({
                "index": r.index, "start": r.scenario.start, "goal": r.scenario.goal,
                "ratio": r.ratio, "optimal": r.scenario.optimal,
            })
        })
        .collect();
    serde_json::json!({
        "map": map,
        "scenarios": results.len(),
        "reached": reached.len(),
        "collisions": collisions,
        "mean_ratio_to_optimal": if ratios.is_empty() { 0.0 } else { ratios.iter().sum::<f64>() / ratios.len() as f64 },
        "median_ratio_to_optimal": pick(0.5),
        "p90_ratio_to_optimal": pick(0.9),
        "max_ratio_to_optimal": pick(1.0),
        "ms_per_tick": if ticks > 0 { ms / ticks as f64 } else { 0.0 },
        "failures": results.iter().filter(|r| r.outcome != Some(Outcome::Reached)).collect::<Vec<_>>(),
        "longest": longest,
    })
}

/// Draws the map (active neurons light, silent free ones grey, blocked dark) with the path of each
/// result into `dir/scenario-K.png`.
pub fn plot_results(
    world: &MapWorld,
    results: &[ScenarioResult],
    dir: &Path,
) -> Result<(), crate::apps::plot::PlotError> {
    let fail = |why: String| crate::apps::plot::PlotError {
        path: dir.display().to_string(),
        why,
    };
    std::fs::create_dir_all(dir).map_err(|e| fail(e.to_string()))?;
    let plan = world.plan().map_err(|e| fail(e.to_string()))?;
    let lattice = &plan.lattice;
    let mask = crate::model::closed_loop::free_layout(
        lattice,
        &plan.obstacles,
        0.0,
        plan.clearance,
        plan.settings.field.coverage(),
    )
    .map_err(|e| fail(e.to_string()))?
    .mask;
    let occupied: Vec<f64> = (0..lattice.len())
        .map(|i| {
            let c = lattice.centre_vec(i);
            if plan.obstacles.contains(&c) {
                f64::NAN
            } else if mask[i] {
                1.0
            } else {
                0.6
            }
        })
        .collect();
    let cells = lattice.cells();
    for (k, r) in results.iter().enumerate() {
        let panel = crate::apps::plot::Panel {
            title: format!(
                "{:?} -> {:?}: {:?}, {:.1} cells (optimal {:.1})",
                r.scenario.start, r.scenario.goal, r.outcome, r.path_cells, r.scenario.optimal
            ),
            lower: [0.0, 0.0],
            upper: [lattice.upper()[0], lattice.upper()[1]],
            heat: Some(crate::apps::plot::Heat {
                cells: [cells[0], cells[1]],
                values: occupied.clone(),
            }),
            paths: vec![r.path.clone()],
            points: vec![
                (world.cell_centre(r.scenario.start), "S".into()),
                (world.cell_centre(r.scenario.goal), "G".into()),
            ],
            arrows: vec![],
        };
        crate::apps::plot::panels(
            &dir.join(format!("scenario-{k}.png")),
            "neuropilot scenarios",
            1,
            1,
            720,
            &[panel],
        )?;
    }
    Ok(())
}
