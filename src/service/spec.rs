//! From the wire specs (`WorldSpec`, `PlantSpec`, `ControllerSpec`) to the model's types, with
//! every check that the model does not do itself.

use super::config::{Limits, ServiceConfig};
use super::proto;
use super::status::ServiceError;
use super::weights::{SharedCommands, WeightsStore};
use crate::model::closed_loop::{FieldMode, SpeedProfile};
use crate::model::coding::{CoarseCoder, DEFAULT_CUTOFF};
use crate::model::control::{CommandConnections, PrewiredCommands};
use crate::model::error::check_finite;
use crate::model::grid::{Discretization, Lattice};
use crate::model::obstacles::{Obstacle, Obstacles, OccupancyGrid};
use crate::model::plant::{LinearPlant, Plant, RotationPlant};
use crate::model::relax::RelaxOptions;
use crate::model::ModelError;
use std::sync::Arc;

/// Estimated bytes a session holds for a lattice of `neurons` with `max_neighbours` each: the free
/// space (slots, CSR adjacency, components), the field and the solver's vectors, the obstacle mask.
pub fn estimate_session_bytes(neurons: usize, max_neighbours: usize) -> u64 {
    const FIXED: u64 = 64 * 1024;
    let per_neuron = 4 * (4 + max_neighbours as u64) + 8 * 8 + 1;
    FIXED + per_neuron * neurons as u64
}

/// The occupancy grid's shape, when the world has a grid.
fn grid_shape(world: &proto::WorldSpec) -> Option<&[u32]> {
    world
        .occupancy
        .as_ref()
        .filter(|g| !(g.shape.is_empty() && g.occupied.is_empty()))
        .map(|g| g.shape.as_slice())
}

/// True when the world has an occupancy grid.
pub fn has_grid(world: &proto::WorldSpec) -> bool {
    grid_shape(world).is_some()
}

/// The lattice a world asks for: `cells`, or with an occupancy grid and no `cells`, one neuron
/// per grid cell (the lattice that lines up with the grid exactly, so the map's connectivity is
/// the free space's; the descent field needs nothing finer).
pub fn cells_of(world: &proto::WorldSpec) -> Result<Vec<u32>, ServiceError> {
    if !world.cells.is_empty() {
        return Ok(world.cells.clone());
    }
    match grid_shape(world) {
        Some(shape) if !shape.is_empty() => Ok(shape.to_vec()),
        _ => Err(ServiceError::invalid(
            "world.cells is empty: give the number of neurons along each axis (it may be left \
             empty only with an occupancy grid)",
        )),
    }
}

/// Checks the box and lattice of a world and builds the lattice.
pub fn lattice(world: &proto::WorldSpec, limits: &Limits) -> Result<Lattice, ServiceError> {
    let cells = cells_of(world)?;
    let n = cells.len();
    if world.lower.len() != n || world.upper.len() != n {
        return Err(ServiceError::invalid(format!(
            "world.lower ({}), world.upper ({}) and world.cells ({n}) must have one entry per axis",
            world.lower.len(),
            world.upper.len()
        )));
    }
    check_finite("world.lower", &world.lower)?;
    check_finite("world.upper", &world.upper)?;
    let mut neurons: u64 = 1;
    for &k in &cells {
        neurons = neurons.saturating_mul(k as u64);
    }
    if neurons > limits.max_neurons_per_session as u64 {
        let what = if world.cells.is_empty() {
            "the occupancy grid's shape (one neuron per cell)"
        } else {
            "world.cells"
        };
        return Err(ServiceError::Limit(format!(
            "{what} {cells:?} is {neurons} neurons; this server allows {} per session",
            limits.max_neurons_per_session
        )));
    }
    let cells: Vec<usize> = cells.iter().map(|&k| k as usize).collect();
    Ok(Lattice::new(&world.lower, &world.upper, &cells, false)?)
}

/// The clearance of a world in state units (`None` = half a spacing along each axis), checked.
pub fn clearance(world: &proto::WorldSpec) -> Result<Option<f64>, ServiceError> {
    match world.clearance {
        Some(c) if !(c.is_finite() && c >= 0.0) => Err(ModelError::invalid(
            "world.clearance",
            format!("{c} (must be 0 or positive, in state units)"),
        )
        .into()),
        Some(c) => Ok(Some(c)),
        None if has_grid(world) => Ok(Some(0.0)),
        None => Ok(None),
    }
}

/// The receptive fields of a world.
pub fn coder(world: &proto::WorldSpec) -> Result<CoarseCoder, ServiceError> {
    if world.receptive_field == 0.0 {
        Ok(CoarseCoder::default())
    } else {
        Ok(CoarseCoder::new(world.receptive_field, DEFAULT_CUTOFF)?)
    }
}

/// The obstacles of a world on `disc`'s box.
pub fn obstacles(
    world: &proto::WorldSpec,
    disc: &dyn Discretization,
) -> Result<Obstacles, ServiceError> {
    let mut items = Vec::with_capacity(world.obstacles.len() + 1);
    for (i, o) in world.obstacles.iter().enumerate() {
        match &o.shape {
            Some(proto::obstacle::Shape::Box(b)) => items.push(Obstacle::Box {
                lower: b.lower.clone(),
                upper: b.upper.clone(),
            }),
            Some(proto::obstacle::Shape::Ball(b)) => items.push(Obstacle::Ball {
                center: b.center.clone(),
                radius: b.radius,
            }),
            None => {
                return Err(ServiceError::invalid(format!(
                    "world.obstacles[{i}] has no shape (set box or ball)"
                )))
            }
        }
    }
    if let Some(g) = &world.occupancy {
        if !(g.shape.is_empty() && g.occupied.is_empty()) {
            let shape = g.shape.iter().map(|&k| k as usize).collect();
            items.push(Obstacle::Grid(OccupancyGrid::from_bytes(
                shape,
                &g.occupied,
            )?));
        }
    }
    Ok(Obstacles::new(disc.lower(), disc.upper(), items)?)
}

/// The shape of the occupancy grid among `obstacles`, if there is one.
pub fn grid_shape_of(obstacles: &Obstacles) -> Option<Vec<usize>> {
    obstacles.items().iter().find_map(|o| match o {
        Obstacle::Grid(g) => Some(g.shape().to_vec()),
        _ => None,
    })
}

/// The plant of a session; its dimension must be the world's.
pub fn plant(spec: Option<&proto::PlantSpec>, dim: usize) -> Result<Arc<dyn Plant>, ServiceError> {
    let Some(kind) = spec.and_then(|p| p.kind.as_ref()) else {
        return Err(ServiceError::invalid(
            "plant is required (set plant.linear or plant.rotation)",
        ));
    };
    let plant: Arc<dyn Plant> = match kind {
        proto::plant_spec::Kind::Linear(l) => {
            if l.f.is_empty() {
                if l.controls != 0 && l.controls != 4 {
                    return Err(ServiceError::invalid(format!(
                        "plant.linear.f is empty (the paper's f0, 4 controls) but controls = {}",
                        l.controls
                    )));
                }
                Arc::new(LinearPlant::paper())
            } else {
                let m = l.controls as usize;
                if m == 0 || l.f.len() % m != 0 {
                    return Err(ServiceError::invalid(format!(
                        "plant.linear.f has {} entries, not a multiple of controls = {m} (row-major n x m)",
                        l.f.len()
                    )));
                }
                Arc::new(LinearPlant::from_rows(l.f.len() / m, m, &l.f)?)
            }
        }
        proto::plant_spec::Kind::Rotation(r) => Arc::new(RotationPlant::new(r.alpha_max)?),
    };
    if plant.dim() != dim {
        return Err(ModelError::Dimension {
            what: "plant state".into(),
            expected: dim,
            got: plant.dim(),
        }
        .into());
    }
    Ok(plant)
}

/// Online adaptation of a session's command connections (`ControllerSpec.adapt`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AdaptSettings {
    /// Constant learning rate in (0, 1).
    pub rate: f64,
    /// Observed movements between refreshes of the commands.
    pub refresh: usize,
}

/// What a session's controller uses.
pub struct ControllerSettings {
    /// Command connections.
    pub commands: Arc<dyn CommandConnections>,
    /// Where they come from ("prewired", "learned:NAME").
    pub source: String,
    /// The store's slot of LEARNED weights, followed for later publishes.
    pub follow: Option<Arc<dyn SharedCommands>>,
    /// Online adaptation, when asked for.
    pub adapt: Option<AdaptSettings>,
    /// Tracked speed profile.
    pub speed: SpeedProfile,
    /// Reach tolerance.
    pub tolerance: f64,
    /// Solver name.
    pub solver: String,
    /// Relaxation options.
    pub relax: RelaxOptions,
    /// Which equilibrium the control follows.
    pub field: FieldMode,
}

/// The controller settings, with the defaults of [`crate::model::closed_loop::Controller`];
/// `grid` says whether the world has an occupancy grid (the default field is then `descent`).
pub fn controller(
    spec: Option<&proto::ControllerSpec>,
    disc: &dyn Discretization,
    plant: &Arc<dyn Plant>,
    weights: &dyn WeightsStore,
    config: &ServiceConfig,
    grid: bool,
) -> Result<ControllerSettings, ServiceError> {
    let default = proto::ControllerSpec::default();
    let spec = spec.unwrap_or(&default);
    let mut follow = None;
    let mut source = "prewired".to_string();
    let commands: Arc<dyn CommandConnections> = match proto::CommandSource::try_from(spec.commands)
    {
        Ok(proto::CommandSource::Unspecified) | Ok(proto::CommandSource::Prewired) => {
            Arc::new(PrewiredCommands::new(plant.clone()))
        }
        Ok(proto::CommandSource::Learned) => {
            let c = weights.load(&spec.weights, disc, plant.controls())?;
            follow = weights.follow(&spec.weights);
            source = format!("learned:{}", spec.weights);
            c
        }
        Err(_) => {
            return Err(ServiceError::invalid(format!(
                "controller.commands = {} is not a CommandSource",
                spec.commands
            )))
        }
    };
    if commands.controls() != plant.controls() {
        return Err(ServiceError::NoWeights(format!(
            "weights {:?} drive {} controls, the plant has {}",
            spec.weights,
            commands.controls(),
            plant.controls()
        )));
    }
    for (what, v) in [
        ("controller.speed", spec.speed),
        ("controller.tolerance", spec.tolerance),
    ] {
        if !(v.is_finite() && v >= 0.0) {
            return Err(ModelError::invalid(
                what,
                format!("{v} (must be 0 for the default, or positive)"),
            )
            .into());
        }
    }
    let h = disc.spacing();
    let h_min = h.iter().cloned().fold(f64::INFINITY, f64::min);
    let h_max = h.iter().cloned().fold(0.0, f64::max);
    let speed = SpeedProfile {
        speed: if spec.speed > 0.0 { spec.speed } else { 1.0 },
        slow_radius: 2.0 * h_max,
        min_fraction: 0.1,
    };
    let tolerance = if spec.tolerance > 0.0 {
        spec.tolerance
    } else {
        0.5 * h_min
    };
    let solver = if spec.solver.is_empty() {
        config.defaults.solver.clone()
    } else {
        spec.solver.clone()
    };
    if !crate::model::relax::SOLVER_NAMES.contains(&solver.as_str()) {
        return Err(ModelError::invalid(
            "controller.solver",
            format!(
                "unknown solver {solver:?}; known: {:?}",
                crate::model::relax::SOLVER_NAMES
            ),
        )
        .into());
    }
    let field = match spec.field.as_str() {
        "" if grid => FieldMode::Descent,
        "" => FieldMode::Dipole,
        other => FieldMode::from_name(other).ok_or_else(|| {
            ModelError::invalid(
                "controller.field",
                format!("{other:?} (\"dipole\", \"target\" or \"descent\")"),
            )
        })?,
    };
    let adapt = if spec.adapt {
        let rate = if spec.adapt_rate == 0.0 {
            0.1
        } else {
            spec.adapt_rate
        };
        if !(rate > 0.0 && rate < 1.0) {
            return Err(ModelError::invalid(
                "controller.adapt_rate",
                format!("{rate} (must be in (0, 1), or 0 for the default)"),
            )
            .into());
        }
        let refresh = if spec.adapt_refresh == 0 {
            100
        } else {
            spec.adapt_refresh as usize
        };
        Some(AdaptSettings { rate, refresh })
    } else {
        None
    };
    Ok(ControllerSettings {
        field,
        commands,
        source,
        follow,
        adapt,
        speed,
        tolerance,
        solver,
        relax: RelaxOptions {
            tolerance: config.defaults.relax_tolerance,
            max_iterations: config.defaults.relax_max_iterations,
        },
    })
}

/// Everything a `CreateSessionRequest` asks for, checked and built: what the service makes a
/// session from, and what `neuropilot scenarios` makes its library controller from, so that the
/// two drive the same world with the same controller.
pub struct SessionPlan {
    /// The lattice.
    pub lattice: Lattice,
    /// Receptive fields.
    pub coder: CoarseCoder,
    /// The plant model.
    pub plant: Arc<dyn Plant>,
    /// The controller's settings.
    pub settings: ControllerSettings,
    /// Clearance from obstacles (state units; `None` = half a spacing).
    pub clearance: Option<f64>,
    /// The obstacles.
    pub obstacles: Obstacles,
}

impl SessionPlan {
    /// Checks and builds the parts of `req` (the lattice first, so that a world too large for
    /// `config`'s limits is refused before anything else is made).
    pub fn new(
        req: &proto::CreateSessionRequest,
        weights: &dyn WeightsStore,
        config: &ServiceConfig,
    ) -> Result<Self, ServiceError> {
        let world = req
            .world
            .as_ref()
            .ok_or_else(|| ServiceError::invalid("world is required"))?;
        let lattice = self::lattice(world, &config.limits)?;
        let coder = self::coder(world)?;
        let plant = self::plant(req.plant.as_ref(), lattice.dim())?;
        let settings = self::controller(
            req.controller.as_ref(),
            &lattice,
            &plant,
            weights,
            config,
            has_grid(world),
        )?;
        let clearance = self::clearance(world)?;
        let obstacles = self::obstacles(world, &lattice)?;
        Ok(SessionPlan {
            lattice,
            coder,
            plant,
            settings,
            clearance,
            obstacles,
        })
    }

    /// The library controller's configuration for this plan (the service's defaults: wall guard
    /// on, signed flows, no per-neuron normalisation).
    pub fn controller_config(&self) -> crate::model::closed_loop::ControllerConfig {
        crate::model::closed_loop::ControllerConfig {
            coder: self.coder,
            clearance: self.clearance,
            relax: self.settings.relax,
            solver: self.settings.solver.clone(),
            field: self.settings.field,
            speed: Some(self.settings.speed),
            tolerance: Some(self.settings.tolerance),
            ..Default::default()
        }
    }
}
