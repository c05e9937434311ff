//! What a session is made of, checked and built: the lattice, the receptive fields, the plant,
//! the controller's settings, the clearance and the obstacles. The gRPC adapter makes a plan from
//! a `CreateSessionRequest` ([`crate::grpc::spec::plan`]); the registry makes a session from it.

use crate::layers::adaptation::AdaptSettings;
use crate::layers::commands::SharedCommands;
use crate::model::closed_loop::{FieldMode, SpeedProfile};
use crate::model::coding::CoarseCoder;
use crate::model::control::CommandConnections;
use crate::model::grid::{Discretization, Lattice};
use crate::model::learning::{Learner, Rule};
use crate::model::obstacles::{Obstacle, Obstacles};
use crate::model::plant::Plant;
use crate::model::preset::Preset;
use crate::model::relax::RelaxOptions;
use std::sync::Arc;

/// Estimated bytes a session holds for a lattice of `neurons` with `max_neighbours` each: the free
/// space (slots, CSR adjacency, components), the field and the solver's vectors, the obstacle mask.
/// The solver's own set-up (a factorization) is measured once it is made and added then.
pub fn estimate_session_bytes(neurons: usize, max_neighbours: usize) -> u64 {
    estimate_own_bytes(neurons).saturating_add(estimate_world_bytes(neurons, max_neighbours))
}

/// Of [`estimate_session_bytes`], what the session's world holds (shared by the sessions of an
/// equal world): the free space (slots, CSR adjacency, components) and the obstacle mask.
pub fn estimate_world_bytes(neurons: usize, max_neighbours: usize) -> u64 {
    let per_neuron = 4 * (4 + max_neighbours as u64) + 1;
    per_neuron.saturating_mul(neurons as u64)
}

/// What the world of `obstacles` on `lattice` holds ([`estimate_world_bytes`] and the occupancy
/// grid's flags and prefix counts), before its solver's set-up.
pub fn estimate_world_of(lattice: &Lattice, obstacles: &Obstacles) -> u64 {
    estimate_world_bytes(lattice.len(), lattice.max_neighbours()).saturating_add(
        grid_shape_of(obstacles)
            .map_or(0, |s| crate::model::obstacles::OccupancyGrid::bytes_for(&s)),
    )
}

/// Of [`estimate_session_bytes`], what a session holds of its own: the field and the solver's
/// vectors.
pub fn estimate_own_bytes(neurons: usize) -> u64 {
    const FIXED: u64 = 64 * 1024;
    FIXED.saturating_add(64u64.saturating_mul(neurons as u64))
}

/// What a session's tables take besides its lattice, for `controls` on `disc`: the plant's gain,
/// a table of learned command connections (one per connection, `learned`), and with online
/// adaptation its learner and the table it refreshes.
pub fn estimate_tables_bytes(
    disc: &dyn Discretization,
    controls: usize,
    learned: bool,
    adapt: bool,
) -> u64 {
    let table = (disc.connection_ids() as u64)
        .saturating_mul(controls as u64)
        .saturating_mul(8);
    let gain = (disc.dim() as u64 * controls as u64).saturating_mul(8);
    let mut bytes = gain;
    if learned {
        bytes = bytes.saturating_add(table);
    }
    if adapt {
        bytes = bytes
            .saturating_add(Learner::bytes_for(disc, controls, Rule::Regression))
            .saturating_add(table.saturating_mul(2));
    }
    bytes
}

/// The shape of the occupancy grid among `obstacles`, if there is one.
pub fn grid_shape_of(obstacles: &Obstacles) -> Option<Vec<usize>> {
    obstacles.items().iter().find_map(|o| match o {
        Obstacle::Grid(g) => Some(g.shape().to_vec()),
        _ => None,
    })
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
    /// The preset the defaults came from (wall guard, clearance, field, learning rule).
    pub preset: Preset,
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
    /// The plant's radius (state units; 0 = a point): in `clearance` already.
    pub radius: f64,
    /// The fleet the session joins ("" = none).
    pub fleet: String,
}

impl SessionPlan {
    /// Estimated bytes of the session this plan makes (its occupancy grid included; everything
    /// but the solver's set-up).
    pub fn estimated_bytes(&self) -> u64 {
        self.estimated_own_bytes()
            .saturating_add(self.estimated_world_bytes())
    }

    /// Of [`SessionPlan::estimated_bytes`], what the world holds: its free space, obstacle mask
    /// and occupancy grid (once for all sessions of an equal world).
    pub fn estimated_world_bytes(&self) -> u64 {
        estimate_world_of(&self.lattice, &self.obstacles)
    }

    /// Of [`SessionPlan::estimated_bytes`], what the session holds of its own: its field and
    /// solver vectors and its tables.
    pub fn estimated_own_bytes(&self) -> u64 {
        estimate_own_bytes(self.lattice.len()).saturating_add(estimate_tables_bytes(
            &self.lattice,
            self.plant.controls(),
            self.settings.commands.table_ids().is_some(),
            self.settings.adapt.is_some(),
        ))
    }

    /// The library controller's configuration for this plan (its preset's wall guard, signed
    /// flows, no per-neuron normalisation).
    pub fn controller_config(&self) -> crate::model::closed_loop::ControllerConfig {
        crate::model::closed_loop::ControllerConfig {
            wall_guard: self.settings.preset.wall_guard(),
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

impl SessionPlan {
    /// A plan with prewired commands and the library controller's defaults (the dipole field,
    /// the `auto` solver, cruise speed 1, half a spacing of tolerance and of clearance): for
    /// embedding the service without the gRPC adapter, and for tests.
    pub fn prewired(
        lattice: Lattice,
        plant: Arc<dyn Plant>,
        obstacles: Obstacles,
    ) -> Result<Self, crate::model::ModelError> {
        let (speed, tolerance) =
            crate::model::closed_loop::speed_and_tolerance(&lattice, None, None)?;
        Ok(SessionPlan {
            settings: ControllerSettings {
                commands: Arc::new(crate::model::control::PrewiredCommands::new(plant.clone())),
                source: "prewired".into(),
                follow: None,
                adapt: None,
                speed,
                tolerance,
                solver: "auto".into(),
                relax: RelaxOptions::default(),
                field: FieldMode::Dipole,
                preset: Preset::Engineered,
            },
            lattice,
            coder: CoarseCoder::default(),
            plant,
            clearance: None,
            obstacles,
            radius: 0.0,
            fleet: String::new(),
        })
    }
}
