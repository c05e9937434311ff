//! Moving AI benchmark scenarios: drive the plant through a `.map` from each scenario's start to its
//! goal and compare the path with the grid optimum (`neuropilot scenarios`).
//!
//! The map's cells become the lattice one to one (`cells = [width, height]`); the box is the unit
//! square scaled to the map's aspect (`[0, W/s] × [0, H/s]`, `s = max(W, H)`), so the paper's
//! rotation plant (defined on the unit square) applies unchanged. Cell `(x, y)` of the file is
//! lattice cell `(x, y)`; a scenario's start and goal are the centres of their cells. Path lengths
//! are reported in cells, against the scenario's optimal 8-connected length.

use crate::model::closed_loop::{
    drive, Controller, ControllerConfig, DriveOptions, FieldMode, Outcome,
};
use crate::model::control::{CommandConnections, PrewiredCommands};
use crate::model::grid::Lattice;
use crate::model::obstacles::{Obstacle, Obstacles, OccupancyGrid};
use crate::model::plant::Plant;
use crate::model::ModelError;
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

/// A map set up for driving.
pub struct MapWorld {
    /// The lattice (`refine` neurons per map cell and axis).
    pub lattice: Lattice,
    /// Neurons per map cell and axis.
    pub refine: usize,
    /// The map's obstacles.
    pub obstacles: Obstacles,
    /// Box units per cell.
    pub cell: f64,
}

impl MapWorld {
    /// Loads a Moving AI map with `refine` neurons per cell and axis.
    pub fn load(path: &Path, refine: usize) -> Result<Self, ModelError> {
        MapWorld::from_grid(OccupancyGrid::read_movingai(path)?, refine)
    }

    /// From an occupancy grid.
    pub fn from_grid(grid: OccupancyGrid, refine: usize) -> Result<Self, ModelError> {
        if !(1..=8).contains(&refine) {
            return Err(ModelError::invalid(
                "refine",
                format!("{refine} (must be 1..=8)"),
            ));
        }
        let (w, h) = (grid.shape()[0], grid.shape()[1]);
        let s = w.max(h) as f64;
        let upper = [w as f64 / s, h as f64 / s];
        let lattice = Lattice::new(&[0.0, 0.0], &upper, &[w * refine, h * refine], false)?;
        let obstacles = Obstacles::new(&[0.0, 0.0], &upper, vec![Obstacle::Grid(grid)])?;
        Ok(MapWorld {
            lattice,
            refine,
            obstacles,
            cell: 1.0 / s,
        })
    }

    /// Centre of cell (x, y) in box units.
    pub fn cell_centre(&self, c: [usize; 2]) -> [f64; 2] {
        [
            (c[0] as f64 + 0.5) * self.cell,
            (c[1] as f64 + 0.5) * self.cell,
        ]
    }
}

/// The obstacle margin for a refinement: with 3 or more neurons per cell, half a spacing keeps
/// one-cell corridors open; with fewer it would close them, so there is none.
pub fn margin_for(refine: usize) -> f64 {
    if refine >= 3 {
        0.5
    } else {
        0.0
    }
}

/// Runs `scenarios` on `world` with `plant` and prewired commands; one controller reused (its
/// solver caches per layout survive across scenarios).
pub fn run_scenarios(
    world: &MapWorld,
    scenarios: &[Scenario],
    plant: Arc<dyn Plant>,
    solver: &str,
    field: FieldMode,
    width: f64,
    progress: &mut dyn FnMut(&ScenarioResult),
) -> Result<Vec<ScenarioResult>, ModelError> {
    let commands: Arc<dyn CommandConnections> = Arc::new(PrewiredCommands::new(plant.clone()));
    // With a refined lattice, a margin of half a spacing silences the neurons next to walls and
    // keeps the ones at cell centres: the plant keeps clear of walls yet one-cell corridors
    // stay open (refine 3: the corridor's middle neuron line).
    let config = ControllerConfig {
        solver: solver.to_string(),
        clearance: Some(margin_for(world.refine) * world.cell / world.refine as f64),
        coder: crate::model::coding::CoarseCoder::new(width, crate::model::coding::DEFAULT_CUTOFF)?,
        tolerance: Some(0.5 * world.cell),
        field,
        normalise_flows: true,
        ..ControllerConfig::default()
    };
    let mut ctl = Controller::new(
        Arc::new(world.lattice.clone()),
        world.obstacles.clone(),
        commands,
        config,
    )?;
    let mut results = Vec::new();
    for (index, sc) in scenarios.iter().enumerate() {
        let start = world.cell_centre(sc.start);
        let goal = world.cell_centre(sc.goal);
        let opts = DriveOptions {
            max_steps: ((sc.optimal * 40.0) as usize).max(2_000),
            ..DriveOptions::default()
        };
        let t0 = Instant::now();
        let r = match drive(&mut ctl, plant.as_ref(), &start, &goal, &opts) {
            Ok(traj) => {
                let path_cells = traj.path_length() / world.cell;
                ScenarioResult {
                    index,
                    scenario: sc.clone(),
                    outcome: traj.outcome,
                    path_cells,
                    ratio: if sc.optimal > 0.0 {
                        path_cells / sc.optimal
                    } else {
                        1.0
                    },
                    steps: traj.steps(),
                    ms_per_tick: t0.elapsed().as_secs_f64() * 1e3 / (traj.steps() + 1) as f64,
                    error: None,
                    path: traj.states.iter().map(|q| [q[0], q[1]]).collect(),
                }
            }
            Err(e) => ScenarioResult {
                index,
                scenario: sc.clone(),
                outcome: None,
                path_cells: 0.0,
                ratio: 0.0,
                steps: 0,
                ms_per_tick: 0.0,
                error: Some(e.to_string()),
                path: vec![],
            },
        };
        progress(&r);
        results.push(r);
    }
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

/// Draws the map (active neurons light, silent ones dark) with the path of each result into
/// `dir/scenario-K.png`.
pub fn plot_results(
    world: &MapWorld,
    results: &[ScenarioResult],
    dir: &Path,
) -> Result<(), crate::plot::PlotError> {
    use crate::model::grid::Discretization;
    std::fs::create_dir_all(dir).map_err(|e| crate::plot::PlotError {
        path: dir.display().to_string(),
        why: e.to_string(),
    })?;
    let margin = margin_for(world.refine);
    let mask = world.obstacles.active_mask(&world.lattice, 0.0, margin);
    let occupied: Vec<f64> = (0..world.lattice.len())
        .map(|i| {
            let c = world.lattice.centre_vec(i);
            if world.obstacles.contains(&c) {
                f64::NAN
            } else if mask[i] {
                1.0
            } else {
                0.6
            }
        })
        .collect();
    let cells = world.lattice.cells();
    for (k, r) in results.iter().enumerate() {
        let panel = crate::plot::Panel {
            title: format!(
                "{:?} -> {:?}: {:?}, {:.1} cells (optimal {:.1})",
                r.scenario.start, r.scenario.goal, r.outcome, r.path_cells, r.scenario.optimal
            ),
            lower: [0.0, 0.0],
            upper: [world.lattice.upper()[0], world.lattice.upper()[1]],
            heat: Some(crate::plot::Heat {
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
        crate::plot::panels(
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
