//! `neuropilot scenarios`: Moving AI scenarios on a map, in-process or against a server.

use super::{PlantArg, SolverArg};
use anyhow::{Context, Result};
use neuropilot::apps::scenarios;
use neuropilot::grpc::proto;
use neuropilot::model::closed_loop::FieldMode;
use std::path::PathBuf;

/// Fields the plant can follow.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum FieldArg {
    /// The target's neuron as the sink of a screened field, read at the home neuron.
    Descent,
    /// The target's part of the equilibrium with a uniform compensating source.
    Target,
    /// The paper's I = s/s - t/t, relaxed every tick.
    Dipole,
}

impl From<FieldArg> for FieldMode {
    fn from(f: FieldArg) -> Self {
        match f {
            FieldArg::Descent => FieldMode::Descent,
            FieldArg::Target => FieldMode::Target,
            FieldArg::Dipole => FieldMode::Dipole,
        }
    }
}

/// Arguments of `neuropilot scenarios`.
#[derive(clap::Args)]
pub struct Args {
    /// The `.map` file.
    #[arg(long)]
    map: PathBuf,
    /// The `.scen` file (default: the map's path with `.scen` appended).
    #[arg(long)]
    scen: Option<PathBuf>,
    /// Run this many scenarios, spread evenly over the file (0 = all).
    #[arg(long, default_value_t = 20)]
    limit: usize,
    /// The plant.
    #[arg(long, value_enum, default_value_t = PlantArg::Linear)]
    plant: PlantArg,
    /// alpha_max of the rotation plant.
    #[arg(long, default_value_t = std::f64::consts::FRAC_PI_2)]
    alpha_max: f64,
    /// Relaxation solver (default: the service's).
    #[arg(long, value_enum)]
    solver: Option<SolverArg>,
    /// Discretizing neurons per map cell and axis (default: the service's choice, one).
    #[arg(long)]
    refine: Option<usize>,
    /// Field the plant follows (default: the service's for occupancy maps, descent).
    #[arg(long, value_enum)]
    field: Option<FieldArg>,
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
}

/// Runs the scenarios and prints the summary.
pub fn run(a: Args) -> Result<()> {
    let plant = match a.plant {
        PlantArg::Linear => proto::plant_spec::Kind::Linear(proto::LinearPlant::default()),
        PlantArg::Rotation => proto::plant_spec::Kind::Rotation(proto::RotationPlant {
            alpha_max: a.alpha_max,
        }),
    };
    let setup = scenarios::ScenarioSetup {
        plant: proto::PlantSpec {
            kind: Some(plant),
            ..Default::default()
        },
        refine: a.refine,
        field: a
            .field
            .map_or("", |f| FieldMode::from(f).name())
            .to_string(),
        width: a.width,
        solver: a.solver.map_or("", SolverArg::name).to_string(),
        clearance: a.clearance,
    };
    let world = scenarios::MapWorld::load(&a.map, &setup)
        .with_context(|| format!("loading map {}", a.map.display()))?;
    let scen_path = a.scen.clone().unwrap_or_else(|| {
        let mut p = a.map.clone().into_os_string();
        p.push(".scen");
        PathBuf::from(p)
    });
    let text = std::fs::read_to_string(&scen_path)
        .with_context(|| format!("reading scenarios {}", scen_path.display()))?;
    let list = scenarios::parse_scen(&scen_path.display().to_string(), &text)?;
    let list = scenarios::spread(list, a.limit);
    let bar = indicatif::ProgressBar::new(list.len() as u64);
    let results = match &a.server {
        None => scenarios::run_scenarios(&world, &list, &mut |_| bar.inc(1))?,
        Some(addr) => {
            let url = if addr.starts_with("http") {
                addr.clone()
            } else {
                format!("http://{addr}")
            };
            super::block_on(scenarios::run_scenarios_grpc(
                &url,
                &world,
                &list,
                &mut |_| bar.inc(1),
            ))??
        }
    };
    bar.finish_and_clear();
    if let Some(dir) = &a.plot {
        scenarios::plot_results(&world, &results, dir)?;
    }
    let summary = scenarios::summary(&a.map.display().to_string(), &results);
    println!("{}", serde_json::to_string_pretty(&summary)?);
    Ok(())
}
