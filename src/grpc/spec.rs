//! From the wire specs (`WorldSpec`, `PlantSpec`, `ControllerSpec`) to the service's session plan,
//! with every check that the model does not do itself.

use super::proto;
use crate::formats::weights::{LatticeSpec, SessionSpec};
use crate::layers::adaptation::AdaptSettings;
use crate::model::closed_loop::{FieldMode, SpeedProfile};
use crate::model::coding::{CoarseCoder, DEFAULT_CUTOFF};
use crate::model::control::{CommandConnections, PrewiredCommands};
use crate::model::error::check_finite;
use crate::model::grid::{Discretization, Lattice};
use crate::model::learning::{LearnConfig, Schedule};
use crate::model::obstacles::{Obstacle, Obstacles, OccupancyGrid};
use crate::model::plant::{LinearPlant, Plant, RotationPlant};
use crate::model::preset::Preset;
use crate::model::relax::RelaxOptions;
use crate::model::ModelError;
use crate::service::config::{Limits, ServiceConfig};
use crate::service::learning::{LearnPlan, MAX_SAMPLES};
use crate::service::plan::{
    estimate_session_bytes, estimate_tables_bytes, grid_shape_of, ControllerSettings, SessionPlan,
};
use crate::service::session::Session;
use crate::service::weights::WeightsStore;
use crate::service::ServiceError;
use std::sync::Arc;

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
    if n > crate::model::grid::MAX_AXES {
        return Err(ServiceError::invalid(format!(
            "world.cells has {n} axes; at most {} are supported",
            crate::model::grid::MAX_AXES
        )));
    }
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

/// The receptive fields of a world on `disc`: the neurons one receptive field touches (every
/// coding visits them) must be within `limits`.
pub fn coder(
    world: &proto::WorldSpec,
    disc: &Lattice,
    limits: &Limits,
) -> Result<CoarseCoder, ServiceError> {
    let coder = if world.receptive_field == 0.0 {
        CoarseCoder::default()
    } else {
        CoarseCoder::new(world.receptive_field, DEFAULT_CUTOFF)?
    };
    let touched = coder.support_neurons(disc.cells());
    if touched > limits.max_receptive_field_neurons {
        return Err(ServiceError::Limit(format!(
            "world.receptive_field = {} touches {touched} neurons per coding; this server allows {}",
            world.receptive_field, limits.max_receptive_field_neurons
        )));
    }
    Ok(coder)
}

/// Checks a name against the server's length limit (`what` names the field).
pub fn check_name_length(what: &str, name: &str, limits: &Limits) -> Result<(), ServiceError> {
    if name.chars().count() > limits.max_name_length {
        return Err(ServiceError::invalid(format!(
            "{what} is {} characters long; this server allows {}",
            name.chars().count(),
            limits.max_name_length
        )));
    }
    Ok(())
}

/// The obstacle tests of one neuron's coverage of an occupancy grid of `shape` on `disc` with
/// `clearance` (resolved: `None` = half a spacing): the grid cells its widest window spans, or
/// the `4^n` prefix counts that replace them when that is fewer
/// ([`crate::model::obstacles::OccupancyGrid::covered`]), for each of the world build's three
/// passes (the cells, the cells widened by the clearance, the tubes of partly covered cells).
pub fn grid_tests_per_neuron(
    disc: &dyn Discretization,
    shape: &[usize],
    clearance: Option<f64>,
) -> u64 {
    let n = disc.dim();
    let mut window_cells: u64 = 1;
    for a in 0..n.min(shape.len()) {
        let h = disc.spacing()[a];
        let widen = clearance.unwrap_or(0.5 * h).max(0.0);
        let gh = (disc.upper()[a] - disc.lower()[a]) / shape[a].max(1) as f64;
        let span = ((h + 2.0 * widen) / gh).ceil();
        let cells = if span.is_finite() {
            (span as u64).saturating_add(1).min(shape[a] as u64)
        } else {
            shape[a] as u64
        };
        window_cells = window_cells.saturating_mul(cells.max(1));
    }
    let prefix = 1u64 << (2 * n.min(31));
    3 * window_cells.min(prefix)
}

/// The obstacles of a world on `disc`'s box, within `limits` ([`obstacle_work`]).
pub fn obstacles(
    world: &proto::WorldSpec,
    disc: &dyn Discretization,
    clearance: Option<f64>,
    limits: &Limits,
) -> Result<Obstacles, ServiceError> {
    obstacle_work(world, disc, clearance, limits)?;
    build_obstacles(world, disc)
}

/// The obstacles' number and the obstacle tests of building the world with `clearance`
/// (resolved) against `limits`: obstacles × neurons, a grid counted by
/// [`grid_tests_per_neuron`].
pub fn obstacle_work(
    world: &proto::WorldSpec,
    disc: &dyn Discretization,
    clearance: Option<f64>,
    limits: &Limits,
) -> Result<(), ServiceError> {
    let count = world.obstacles.len();
    if count > limits.max_obstacles {
        return Err(ServiceError::Limit(format!(
            "world.obstacles has {count} obstacles; this server allows {}",
            limits.max_obstacles
        )));
    }
    let grid = grid_shape(world)
        .map(|shape| {
            let shape: Vec<usize> = shape.iter().map(|&k| k as usize).collect();
            grid_tests_per_neuron(disc, &shape, clearance)
        })
        .unwrap_or(0);
    let checks = (count as u64)
        .saturating_add(grid)
        .saturating_mul(disc.len() as u64);
    if checks > limits.max_obstacle_checks {
        return Err(ServiceError::Limit(format!(
            "world.obstacles: {count} obstacles{} on {} neurons are {checks} obstacle tests; \
             this server allows {} (limits.max_obstacle_checks; use an occupancy grid for many \
             obstacles)",
            if grid > 0 {
                format!(" and an occupancy grid ({grid} tests per neuron)")
            } else {
                String::new()
            },
            disc.len(),
            limits.max_obstacle_checks
        )));
    }
    Ok(())
}

fn build_obstacles(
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

/// The plant of a session; its dimension must be the world's, its controls within `limits`.
pub fn plant(
    spec: Option<&proto::PlantSpec>,
    dim: usize,
    limits: &Limits,
) -> Result<Arc<dyn Plant>, ServiceError> {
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
                if m > limits.max_controls || l.f.len() / dim.max(1) > limits.max_controls {
                    return Err(ServiceError::Limit(format!(
                        "plant.linear has {} controls ({} gain entries); this server allows {}",
                        m.max(l.f.len() / dim.max(1)),
                        l.f.len(),
                        limits.max_controls
                    )));
                }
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

/// The plant's radius (`plant.radius`, state units), checked: finite, not negative, and less
/// than half the box's narrowest side (a robot that fits nowhere is a mistake).
pub fn radius(
    spec: Option<&proto::PlantSpec>,
    disc: &dyn Discretization,
) -> Result<f64, ServiceError> {
    let r = spec.map_or(0.0, |p| p.radius);
    let narrowest = disc
        .lower()
        .iter()
        .zip(disc.upper())
        .map(|(l, u)| u - l)
        .fold(f64::INFINITY, f64::min);
    if !(r.is_finite() && r >= 0.0 && r < 0.5 * narrowest) {
        return Err(ModelError::invalid(
            "plant.radius",
            format!("{r} (must be 0 for a point, or positive and below half the box's narrowest side, {})", 0.5 * narrowest),
        )
        .into());
    }
    Ok(r)
}

/// A world's clearance (resolved: `None` = half a spacing) widened by a plant's radius: the
/// robot's configuration space.
pub fn with_radius(clearance: Option<f64>, radius: f64, disc: &dyn Discretization) -> Option<f64> {
    if radius == 0.0 {
        return clearance;
    }
    let half = 0.5 * disc.spacing().iter().cloned().fold(0.0, f64::max);
    Some(clearance.unwrap_or(half) + radius)
}

/// The fleet a session joins (`controller.fleet`, "" = none), checked: a name within the
/// server's length limit, and the descent field (the one the overlay relaxes).
pub fn fleet(
    spec: Option<&proto::ControllerSpec>,
    field: FieldMode,
    limits: &Limits,
) -> Result<String, ServiceError> {
    let name = spec.map_or("", |c| c.fleet.as_str());
    check_name_length("controller.fleet", name, limits)?;
    if !name.is_empty() && field != FieldMode::Descent {
        return Err(ModelError::invalid(
            "controller.fleet",
            format!(
                "{name:?} needs the descent field (controller.field = \"descent\"); this session's is {:?}",
                field.name()
            ),
        )
        .into());
    }
    Ok(name.to_string())
}

/// The controller settings, with the defaults of [`crate::model::closed_loop::Controller`] and
/// the field of the preset ([`Preset::default_field`]) whatever the world.
pub fn controller(
    spec: Option<&proto::ControllerSpec>,
    disc: &dyn Discretization,
    plant: &Arc<dyn Plant>,
    weights: &dyn WeightsStore,
    config: &ServiceConfig,
) -> Result<ControllerSettings, ServiceError> {
    let default = proto::ControllerSpec::default();
    let spec = spec.unwrap_or(&default);
    check_name_length("controller.preset", &spec.preset, &config.limits)?;
    let preset = Preset::from_name(&spec.preset).map_err(|_| {
        ModelError::invalid(
            "controller.preset",
            format!("{:?} (\"\" or \"engineered\", or \"paper\")", spec.preset),
        )
    })?;
    let mut follow = None;
    let mut source = "prewired".to_string();
    let commands: Arc<dyn CommandConnections> = match proto::CommandSource::try_from(spec.commands)
    {
        Ok(proto::CommandSource::Unspecified) | Ok(proto::CommandSource::Prewired) => {
            Arc::new(PrewiredCommands::new(plant.clone()))
        }
        Ok(proto::CommandSource::Learned) => {
            check_name_length("controller.weights", &spec.weights, &config.limits)?;
            if spec.weights.is_empty() {
                return Err(ServiceError::NoWeights(
                    "LEARNED commands need ControllerSpec.weights to name the learned weights"
                        .into(),
                ));
            }
            // weights learned with one receptive field may drive sessions with another
            let need = SessionSpec {
                lattice: LatticeSpec::from_discretization(disc),
                controls: plant.controls(),
                receptive_field: None,
            };
            let c = weights.load(&spec.weights, &need)?;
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
        "" => preset.default_field(),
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
            max_work: config.limits.max_relax_work,
        },
        preset,
    })
}

/// The limits of `req` that its sizes alone decide — neurons, receptive fields, obstacles and
/// their tests, a lower bound of the memory — checked in microseconds on the caller's thread,
/// so that a request past one is refused before it waits for a compute thread. [`plan`] checks
/// them all again, exactly (this one assumes the least the request could cost: no clearance
/// beyond what it sets, one control).
pub fn screen(
    req: &proto::CreateSessionRequest,
    config: &ServiceConfig,
) -> Result<(), ServiceError> {
    let Some(world) = req.world.as_ref() else {
        return Ok(()); // plan says what is missing
    };
    let limits = &config.limits;
    let lattice = self::lattice(world, limits)?;
    self::coder(world, &lattice, limits)?;
    let clearance = self::clearance(world)?.or(Some(0.0));
    obstacle_work(world, &lattice, clearance, limits)?;
    let spec = req.controller.clone().unwrap_or_default();
    let bytes = estimate_session_bytes(lattice.len(), lattice.max_neighbours()).saturating_add(
        estimate_tables_bytes(
            &lattice,
            1,
            spec.commands == proto::CommandSource::Learned as i32,
            spec.adapt,
        ),
    );
    if bytes > limits.max_total_memory_bytes {
        return Err(ServiceError::Limit(format!(
            "this session needs at least {bytes} bytes ({} neurons); this server allows {} in \
             all (limits.max_total_memory_bytes)",
            lattice.len(),
            limits.max_total_memory_bytes
        )));
    }
    Ok(())
}

/// Checks and builds the parts of `req` (the lattice first, so that a world too large for
/// `config`'s limits is refused before anything else is made): what the service makes a session
/// from, and what `neuropilot scenarios` makes its library controller from.
pub fn plan(
    req: &proto::CreateSessionRequest,
    weights: &dyn WeightsStore,
    config: &ServiceConfig,
) -> Result<SessionPlan, ServiceError> {
    let world = req
        .world
        .as_ref()
        .ok_or_else(|| ServiceError::invalid("world is required"))?;
    let lattice = self::lattice(world, &config.limits)?;
    let coder = self::coder(world, &lattice, &config.limits)?;
    let plant = self::plant(req.plant.as_ref(), lattice.dim(), &config.limits)?;
    // the memory the session's tables need, before any is allocated (weights loading included)
    let spec = req.controller.clone().unwrap_or_default();
    let bytes = estimate_session_bytes(lattice.len(), lattice.max_neighbours())
        .saturating_add(estimate_tables_bytes(
            &lattice,
            plant.controls(),
            spec.commands == proto::CommandSource::Learned as i32,
            spec.adapt,
        ))
        .saturating_add(grid_shape(world).map_or(0, |shape| {
            let shape: Vec<usize> = shape.iter().map(|&k| k as usize).collect();
            OccupancyGrid::bytes_for(&shape)
        }));
    if bytes > config.limits.max_total_memory_bytes {
        return Err(ServiceError::Limit(format!(
            "this session needs about {bytes} bytes ({} neurons, {} controls{}); this server \
             allows {} in all",
            lattice.len(),
            plant.controls(),
            if spec.adapt { ", adapting" } else { "" },
            config.limits.max_total_memory_bytes
        )));
    }
    let settings = self::controller(req.controller.as_ref(), &lattice, &plant, weights, config)?;
    let radius = self::radius(req.plant.as_ref(), &lattice)?;
    let fleet = self::fleet(req.controller.as_ref(), settings.field, &config.limits)?;
    // a world that leaves its clearance unset gets the preset's; the plant's radius inflates it
    let clearance = with_radius(
        self::clearance(world)?.or(settings.preset.default_clearance()),
        radius,
        &lattice,
    );
    let obstacles = self::obstacles(world, &lattice, clearance, &config.limits)?;
    Ok(SessionPlan {
        lattice,
        coder,
        plant,
        settings,
        clearance,
        obstacles,
        radius,
        fleet,
    })
}
/// Checks a `LearnRequest` (INVALID_ARGUMENT naming the field otherwise); the session's own
/// limits are fitted by [`LearnPlan::fit`].
pub fn learn_plan(
    req: &proto::LearnRequest,
    preset: Preset,
    limits: &Limits,
) -> Result<LearnPlan, ServiceError> {
    if req.samples == 0 || req.samples > MAX_SAMPLES {
        return Err(ServiceError::invalid(format!(
            "samples = {} (must be in 1..={MAX_SAMPLES})",
            req.samples
        )));
    }
    let finite = |what: &str, v: f64| {
        if v.is_finite() && v >= 0.0 {
            Ok(v)
        } else {
            Err(ServiceError::from(ModelError::invalid(
                what,
                format!("{v} (0 = default, or positive)"),
            )))
        }
    };
    let rate = finite("rate", req.rate)?;
    let n0 = finite("n0", req.n0)?;
    let amplitude = finite("amplitude", req.amplitude)?;
    let schedule = match req.schedule.as_str() {
        "" => Schedule::RobbinsMonro { n0 },
        name => {
            crate::model::learning::parse_schedule(name, if rate == 0.0 { 0.05 } else { rate }, n0)?
        }
    };
    if let Schedule::Constant { alpha } = schedule {
        if !(alpha > 0.0 && alpha < 1.0) {
            return Err(ModelError::invalid("rate", format!("{alpha} (must be in (0, 1))")).into());
        }
    }
    let rule = match req.rule.as_str() {
        "" => preset.rule(),
        name => crate::model::learning::parse_rule(name)?,
    };
    check_name_length("save_as", &req.save_as, limits)?;
    check_name_length("shm_plant", &req.shm_plant, limits)?;
    if !req.save_as.is_empty() {
        crate::formats::weights::check_name(&req.save_as)
            .map_err(|e| ServiceError::invalid(format!("save_as: {e}")))?;
    }
    let samples = req.samples as usize;
    let report_every = match req.report_every {
        0 => (samples / 20).max(50).min(samples),
        k => (k as usize).min(samples),
    };
    Ok(LearnPlan {
        samples,
        report_every,
        config: LearnConfig {
            rule,
            schedule,
            amplitude: if amplitude == 0.0 { 1.0 } else { amplitude },
            babble_dt: 0.0,
            seed: req.seed,
        },
        save_as: (!req.save_as.is_empty()).then(|| req.save_as.clone()),
        overwrite: req.overwrite,
        shm_plant: (!req.shm_plant.is_empty()).then(|| req.shm_plant.clone()),
        report_every_asked: req.report_every != 0,
        speed_field: true,
    })
}

/// Checks an `UpdateWorld` world against `session` (same box and lattice, a grid of the session's
/// grid shape) and builds its obstacles and clearance (the session's unless the update sets one).
pub fn update(
    world: &proto::WorldSpec,
    session: &Session,
    limits: &Limits,
) -> Result<(Obstacles, Option<f64>), ServiceError> {
    let disc = session.net.disc.as_ref();
    let same = |a: &[f64], b: &[f64]| a.is_empty() || a == b;
    let cells: Vec<usize> = world.cells.iter().map(|&c| c as usize).collect();
    if !same(&world.lower, disc.lower())
        || !same(&world.upper, disc.upper())
        || !(cells.is_empty() || cells == disc.cells())
    {
        return Err(ServiceError::invalid(
            "world: UpdateWorld keeps the lattice: lower, upper and cells must be empty or the \
             session's (see SessionInfo)",
        ));
    }
    if let Some(member) = &session.fleet {
        return Err(ServiceError::FleetWorld(format!(
            "session {:?} is a member of fleet {:?}, whose members share one world: UpdateWorld \
             would take it out of that world (create the fleet's sessions anew on the new world)",
            session.id,
            member.fleet()
        )));
    }
    let clearance = match world.clearance {
        Some(_) => with_radius(clearance(world)?, session.radius, disc),
        None => session.clearance,
    };
    let obstacles = obstacles(world, disc, clearance, limits)?;
    let shape = grid_shape_of(&obstacles);
    if let (Some(new), Some(old)) = (&shape, &session.grid_shape) {
        if new != old {
            return Err(ServiceError::invalid(format!(
                "world.occupancy.shape {new:?}: UpdateWorld takes a grid of the session's shape {old:?}"
            )));
        }
    }
    Ok((obstacles, clearance))
}
