//! The discretizing layer as one unit (Sec. 3.1 and Steps 1–2 of Sec. 3.3): it holds the neurons'
//! free space, codes the plant's state and the target, relaxes the field the controller follows
//! and says which directions are blocked at the plant.
//!
//! The library's [`Controller`](super::closed_loop::Controller) and the service's discretizing
//! actor both tick through [`DiscretizingLayer::tick`]; there is no second implementation.

use super::coding::{Blob, CoarseCoder};
use super::error::ModelError;
use super::field::{equilibrium, target_rhs, ExternalFlow, FieldMode};
use super::freespace::FreeSpace;
use super::grid::Discretization;
use super::interneuron::{home, Guard};
use super::obstacles::Obstacles;
use super::relax::screened::Screened;
use super::relax::{auto_solver_name, solver_by_name, RelaxOptions, Relaxation, SolveStats};
use std::sync::Arc;

/// What one tick of the discretizing layer passes on besides the blob and the field.
#[derive(Debug, Clone, PartialEq)]
pub struct Coded {
    /// Blocked directions at the plant (empty without the wall guard and in the descent field).
    pub guard: Guard,
    /// Straight-line distance from the state to the target.
    pub distance: f64,
    /// Distance to go through free space (shortest path on the neighbour graph from the plant's
    /// blob to the target): the progress measure of stall detection, which a straight-line
    /// distance is not in a maze. Diagnostics only: nothing steers by it.
    pub distance_to_go: f64,
    /// What the relaxation did this tick (0 iterations when the field was already relaxed).
    pub solve: SolveStats,
}

/// The discretizing layer of one controller.
pub struct DiscretizingLayer {
    disc: Arc<dyn Discretization>,
    space: Arc<FreeSpace>,
    obstacles: Arc<Obstacles>,
    coder: CoarseCoder,
    field: FieldMode,
    wall_guard: bool,
    relax: RelaxOptions,
    solver_name: String,
    solver: Box<dyn Relaxation>,
    flow: ExternalFlow,
    sigma: Arc<Vec<f64>>,
    /// The target the layer has coded (None = none yet, or it must be coded again).
    target: Option<Vec<f64>>,
    /// Target and descent fields: the solve of the current target's field (None = to do).
    fixed: Option<SolveStats>,
    /// Descent field: the slot of the target's home neuron.
    sink: Option<usize>,
    /// Descent field: the screened solver, where the layout takes a factorization.
    screened: Option<Screened>,
    geodesic: Option<Vec<f64>>,
}

impl std::fmt::Debug for DiscretizingLayer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("DiscretizingLayer")
            .field("active", &self.space.len())
            .field("field", &self.field)
            .finish_non_exhaustive()
    }
}

/// How a discretizing layer is set up.
#[derive(Debug, Clone, PartialEq)]
pub struct LayerSettings {
    /// Receptive fields.
    pub coder: CoarseCoder,
    /// Which equilibrium the controller follows.
    pub field: FieldMode,
    /// Whether the wall guard is on (blob readings only).
    pub wall_guard: bool,
    /// Relaxation residual and budget.
    pub relax: RelaxOptions,
    /// Solver name (see [`super::relax::SOLVER_NAMES`]).
    pub solver: String,
}

impl DiscretizingLayer {
    /// A layer over `space` among `obstacles`; `prepared` is a solver already set up for `space`
    /// (None = make one from the settings' name).
    pub fn new(
        disc: Arc<dyn Discretization>,
        space: Arc<FreeSpace>,
        obstacles: Arc<Obstacles>,
        settings: LayerSettings,
        prepared: Option<Box<dyn Relaxation>>,
    ) -> Result<Self, ModelError> {
        let solver = match prepared {
            Some(s) => s,
            None => solver_by_name(&settings.solver, &space, disc.dim())?,
        };
        Ok(DiscretizingLayer {
            disc,
            space,
            obstacles,
            coder: settings.coder,
            field: settings.field,
            wall_guard: settings.wall_guard,
            relax: settings.relax,
            solver_name: settings.solver,
            solver,
            flow: ExternalFlow::default(),
            sigma: Arc::new(Vec::new()),
            target: None,
            fixed: None,
            sink: None,
            screened: None,
            geodesic: None,
        }
        .with_screened())
    }

    /// The descent field's screened solver, when the layout is one the direct solver takes.
    fn with_screened(mut self) -> Self {
        self.screened = (self.field == FieldMode::Descent
            && auto_solver_name(self.space.len(), self.disc.dim()) == "direct")
            .then(Screened::default);
        self
    }

    /// Makes the per-layout work (the solver's, or the screened factor) now.
    pub fn prepare(&mut self) -> Result<(), ModelError> {
        match self.screened.as_mut() {
            Some(s) => s.prepare(&self.space),
            None => self.solver.prepare(&self.space),
        }
    }

    /// Bytes held by the per-layout work.
    pub fn solver_bytes(&self) -> usize {
        match &self.screened {
            Some(s) => s.heap_bytes(),
            None => self.solver.heap_bytes(),
        }
    }

    /// The discretization.
    pub fn discretization(&self) -> &Arc<dyn Discretization> {
        &self.disc
    }
    /// The free space.
    pub fn free_space(&self) -> &Arc<FreeSpace> {
        &self.space
    }
    /// The obstacles.
    pub fn obstacles(&self) -> &Arc<Obstacles> {
        &self.obstacles
    }
    /// Which field the layer relaxes.
    pub fn field(&self) -> FieldMode {
        self.field
    }
    /// The plant's blob of the last tick.
    pub fn blob(&self) -> &Blob {
        &self.flow.start
    }
    /// The target's blob.
    pub fn target_blob(&self) -> &Blob {
        &self.flow.target
    }
    /// The equilibrium over the active slots (shared: the target and descent fields stay the
    /// same from tick to tick, so readers may keep it).
    pub fn sigma(&self) -> &Arc<Vec<f64>> {
        &self.sigma
    }
    /// Descent field: the slot of the target's home neuron.
    pub fn sink(&self) -> Option<usize> {
        self.sink
    }
    /// The target coded last.
    pub fn target(&self) -> Option<&[f64]> {
        self.target.as_deref()
    }

    /// Replaces obstacles and free space (same neurons); the next tick codes and relaxes anew.
    pub fn set_world(&mut self, space: Arc<FreeSpace>, obstacles: Arc<Obstacles>) {
        if space.generation() != self.space.generation() {
            // the name was checked when the layer was made; `auto` may choose anew
            if let Ok(s) = solver_by_name(&self.solver_name, &space, self.disc.dim()) {
                self.solver = s;
            }
            self.sigma = Arc::new(Vec::new()); // the warm start lives on other slots
        }
        self.space = space;
        self.obstacles = obstacles;
        self.forget_target();
        let direct = auto_solver_name(self.space.len(), self.disc.dim()) == "direct";
        if self.field == FieldMode::Descent && direct {
            // it makes the new layout's factor on its next solve
            self.screened.get_or_insert_with(Screened::default);
        } else {
            self.screened = None;
        }
    }

    fn forget_target(&mut self) {
        self.target = None;
        self.fixed = None;
        self.sink = None;
        self.geodesic = None;
    }

    /// Checks a state or target: dimension, finiteness, inside the box, not inside an obstacle.
    pub fn check_point(&self, what: &str, q: &[f64]) -> Result<(), ModelError> {
        self.disc.check_point(what, q)?;
        if self.obstacles.contains(q) {
            return Err(ModelError::InObstacle {
                what: what.into(),
                point: q.to_vec(),
            });
        }
        Ok(())
    }

    /// One tick: codes `state` (and `target`, when it is new), relaxes the field when it must and
    /// reads the guard at the plant.
    pub fn tick(&mut self, state: &[f64], target: &[f64]) -> Result<Coded, ModelError> {
        self.check_point("state", state)?;
        let new_target = self.target.as_deref() != Some(target);
        if new_target {
            self.forget_target();
            self.check_point("target", target)?;
        }
        let result = self.code_and_relax(state, target, new_target);
        if result.is_err() && new_target {
            self.forget_target();
        }
        match result {
            // the world may join them through a passage too narrow for the lattice: say which
            Err(e @ ModelError::NoPath { .. }) if new_target => {
                Err(self.passage(state, target).unwrap_or(e))
            }
            other => other,
        }
    }

    fn code_and_relax(
        &mut self,
        state: &[f64],
        target: &[f64],
        new_target: bool,
    ) -> Result<Coded, ModelError> {
        let disc = self.disc.as_ref();
        self.flow.update(
            disc,
            &self.space,
            &self.coder,
            state,
            new_target.then_some(target),
        )?;
        if new_target {
            self.target = Some(target.to_vec());
        }
        let n_active = self.space.len();
        let solve = match self.field {
            FieldMode::Dipole => {
                let sigma = Arc::make_mut(&mut self.sigma);
                equilibrium(
                    self.solver.as_mut(),
                    &self.space,
                    &self.flow,
                    sigma,
                    &self.relax,
                )?
            }
            FieldMode::Target | FieldMode::Descent => match self.fixed {
                Some(s) => SolveStats { iterations: 0, ..s },
                None => {
                    let rhs = if self.field == FieldMode::Target {
                        target_rhs(&self.space, &self.flow)
                    } else {
                        let sink = home(disc, &self.space, target)
                            .and_then(|i| self.space.slot(i))
                            .ok_or_else(|| ModelError::InObstacle {
                                what: "target (no active neuron next to it)".into(),
                                point: target.to_vec(),
                            })?;
                        self.sink = Some(sink);
                        if self.screened.is_some() {
                            let screened = self.screened.as_mut().expect("checked");
                            let mut sigma = Vec::new();
                            let st = screened.solve(&self.space, sink, &mut sigma)?;
                            self.sigma = Arc::new(sigma);
                            self.fixed = Some(st);
                            return self.finish(state, target, st);
                        }
                        point_sink_rhs(&self.space, sink)
                    };
                    let mut sigma = vec![0.0; n_active];
                    let s = self
                        .solver
                        .relax(&self.space, &rhs, &mut sigma, &self.relax)?;
                    self.sigma = Arc::new(sigma);
                    self.fixed = Some(s);
                    s
                }
            },
        };
        self.finish(state, target, solve)
    }

    /// The passage too narrow for the lattice through which the world joins `state` and
    /// `target`, which lie in different components of the free space
    /// ([`super::passage::diagnose`]); `None` when the world does not join them either.
    pub fn passage(&self, state: &[f64], target: &[f64]) -> Option<ModelError> {
        super::passage::diagnose(
            self.disc.as_ref(),
            &self.obstacles,
            self.field.coverage(),
            state,
            target,
        )
    }

    /// The guard and the distances, after the field is in place.
    fn finish(
        &mut self,
        state: &[f64],
        target: &[f64],
        solve: SolveStats,
    ) -> Result<Coded, ModelError> {
        let disc = self.disc.as_ref();
        let guard = if self.wall_guard && self.field != FieldMode::Descent {
            Guard::at(disc, &self.space, state)
        } else {
            Guard::default()
        };
        let geo = self.geodesic.get_or_insert_with(|| {
            super::closed_loop::geodesic(disc, &self.space, &self.flow.target.slots, target)
        });
        let mut c = vec![0.0; state.len()];
        let distance_to_go = self
            .flow
            .start
            .slots
            .iter()
            .map(|&a| {
                disc.centre(self.space.neuron(a as usize), &mut c);
                geo[a as usize] + super::closed_loop::dist(&c, state)
            })
            .fold(f64::INFINITY, f64::min);
        Ok(Coded {
            guard,
            distance: super::closed_loop::dist(state, target),
            distance_to_go,
            solve,
        })
    }

    /// `(slot, σ)` of the plant's blob neurons and their active neighbours: all that the blob
    /// reading of the interneuron layer looks at.
    pub fn patch(&self) -> Vec<(u32, f64)> {
        let blob = &self.flow.start;
        let mut patch = Vec::with_capacity(blob.len() * (1 + self.disc.max_neighbours()));
        for &a in &blob.slots {
            patch.push((a, self.sigma[a as usize]));
            for &b in self.space.neighbours(a as usize) {
                patch.push((b, self.sigma[b as usize]));
            }
        }
        patch
    }
}

/// The right-hand side of [`FieldMode::Descent`]: a unit sink at one slot and a uniform source over
/// its component, so that every other active neuron has a lower neighbour (the discrete minimum
/// principle: with a positive source a neuron cannot be lower than all its neighbours).
pub fn point_sink_rhs(space: &FreeSpace, sink: usize) -> Vec<f64> {
    let comp = space.component(sink);
    let size = space.component_sizes()[comp] as f64;
    let mut rhs: Vec<f64> = (0..space.len())
        .map(|a| {
            if space.component(a) == comp {
                1.0 / size
            } else {
                0.0
            }
        })
        .collect();
    rhs[sink] -= 1.0;
    rhs
}
