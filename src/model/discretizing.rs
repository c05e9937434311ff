//! The discretizing layer as one unit (Sec. 3.1 and Steps 1–2 of Sec. 3.3): it holds the neurons'
//! free space, codes the plant's state and the target, relaxes the field the controller follows
//! and says which directions are blocked at the plant.
//!
//! The library's [`Controller`](super::closed_loop::Controller) and the service's discretizing
//! actor both tick through [`DiscretizingLayer::tick`]; there is no second implementation.

use super::coding::{Blob, CoarseCoder};
use super::error::ModelError;
use super::field::{target_rhs, ExternalFlow, FieldMode};
use super::fleet::Overlay;
use super::freespace::FreeSpace;
use super::grid::Discretization;
use super::interneuron::{home, Guard};
use super::obstacles::Obstacles;
use super::relax::screened::Screened;
use super::relax::{auto_solver_name, solver_by_name, RelaxOptions, Relaxation, Setup, SolveStats};
use std::sync::{Arc, Mutex};

/// A memory budget for the parts of a [`Prepared`] made later (an `Err` names what refused).
pub type Budget = Box<dyn Fn(u64) -> Result<(), String> + Send + Sync>;

/// The per-layout work of one world's relaxation, made once and shared read-only by every
/// reader of the world (its ticks, fields, learning runs and adaptation), each solving with
/// scratch of its own: the descent field's screened factor where the layout takes one, else
/// the solver's factor or hierarchy. The solver a reader of a descent world relaxes other fields
/// with (learning) is made on first use, within the world's budget, and then shared too.
pub struct Prepared {
    generation: u64,
    solver: Mutex<Box<dyn Relaxation>>,
    screened: Option<Mutex<Screened>>,
    budget: Budget,
}

impl std::fmt::Debug for Prepared {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Prepared")
            .field("generation", &self.generation)
            .field("bytes", &self.heap_bytes())
            .finish_non_exhaustive()
    }
}

/// True when a layer of `field` on `space` relaxes with the screened solver.
fn takes_screened(field: FieldMode, space: &FreeSpace, dim: usize) -> bool {
    field == FieldMode::Descent && auto_solver_name(space.len(), dim) == "direct"
}

impl Prepared {
    /// Makes the per-layout work of `space` (a lattice of `dim` axes) for a layer of `field`
    /// relaxing with the solver `solver`, within `setup`; `budget` is asked for what is made
    /// later.
    pub fn new(
        space: &FreeSpace,
        dim: usize,
        field: FieldMode,
        solver: &str,
        setup: &Setup<'_>,
        budget: Budget,
    ) -> Result<Self, ModelError> {
        let mut relaxation = solver_by_name(solver, space, dim)?;
        let screened = if takes_screened(field, space, dim) {
            let mut s = Screened::default();
            s.prepare_within(space, setup)?;
            Some(Mutex::new(s))
        } else {
            relaxation.prepare_within(space, setup)?;
            None
        };
        Ok(Prepared {
            generation: space.generation(),
            solver: Mutex::new(relaxation),
            screened,
            budget,
        })
    }

    /// The layout it is made for ([`FreeSpace::generation`]).
    pub fn generation(&self) -> u64 {
        self.generation
    }

    /// A solver sharing the per-layout work, made for `space` now (within the world's budget,
    /// stopping when `cancelled()` says so) if it is not yet.
    pub fn relaxation(
        &self,
        space: &FreeSpace,
        cancelled: &dyn Fn() -> bool,
    ) -> Result<Box<dyn Relaxation>, ModelError> {
        let mut template = self.solver.lock().unwrap_or_else(|e| e.into_inner());
        if !template.is_prepared_for(space) {
            template.prepare_within(space, &Setup::new(cancelled, &*self.budget))?;
        }
        Ok(template.share())
    }

    /// A solver sharing whatever per-layout work is made (what a layer holds: it relaxes with
    /// it only where the layout is prepared for it).
    fn solver_share(&self) -> Box<dyn Relaxation> {
        self.solver
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .share()
    }

    /// A screened solver sharing the factor, where the layout takes one.
    fn screened_share(&self) -> Option<Screened> {
        self.screened
            .as_ref()
            .map(|s| s.lock().unwrap_or_else(|e| e.into_inner()).share())
    }

    /// The identity of the per-layout work a tick relaxes with (see
    /// [`Relaxation::setup_id`]).
    pub fn setup_id(&self) -> Option<usize> {
        match &self.screened {
            Some(s) => s.lock().unwrap_or_else(|e| e.into_inner()).setup_id(),
            None => self
                .solver
                .lock()
                .unwrap_or_else(|e| e.into_inner())
                .setup_id(),
        }
    }

    /// Bytes held by the per-layout work.
    pub fn heap_bytes(&self) -> usize {
        let solver = self
            .solver
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .heap_bytes();
        let screened = self.screened.as_ref().map_or(0, |s| {
            s.lock().unwrap_or_else(|e| e.into_inner()).heap_bytes()
        });
        solver + screened
    }
}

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
    geodesic: Option<Arc<Vec<f64>>>,
    /// Whether the layer's work is still wanted (asked inside its relaxations).
    cancelled: Cancelled,
    /// Where the world's layers share the fields they relax for a target.
    fields: Option<Arc<dyn TargetFields>>,
    /// The leak of the current target's field equation (the screened field's λ; 0 otherwise).
    lambda: f64,
    /// A fleet member's overlay of the other members (descent field only).
    overlay: Option<Overlay>,
    /// This tick's field with the overlay's holes (None: the target's field as it is).
    overlaid: Option<Arc<Vec<f64>>>,
}

/// A target's relaxed field and shortest-path distances, shared by the layers of one world that
/// code the same target the same way (see [`TargetFields`]).
#[derive(Debug)]
pub struct TargetField {
    /// The equilibrium, for the target and descent fields (`None` for the dipole field, whose
    /// equilibrium depends on the state and is relaxed every tick).
    pub sigma: Option<Arc<Vec<f64>>>,
    /// How it was relaxed.
    pub stats: Option<SolveStats>,
    /// Descent field: the slot of the target's home neuron.
    pub sink: Option<usize>,
    /// Free-space path distances to the target, per slot (stall detection's progress).
    pub geodesic: Arc<Vec<f64>>,
    /// The leak of the field's equation (the screened field's λ; 0 otherwise).
    pub lambda: f64,
}

impl TargetField {
    /// Bytes it holds.
    pub fn heap_bytes(&self) -> usize {
        8 * (self.sigma.as_ref().map_or(0, |s| s.len()) + self.geodesic.len()) + 128
    }
}

/// Everything a target's field depends on besides the target: the layout (its generation),
/// the field, the receptive fields, the relaxation settings and the solver.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct FieldKey {
    generation: u64,
    field: &'static str,
    coder: [u64; 2],
    relax: [u64; 3],
    solver: String,
    target: Vec<u64>,
}

impl FieldKey {
    /// The layout it is for ([`FreeSpace::generation`]).
    pub fn generation(&self) -> u64 {
        self.generation
    }

    /// Bytes of the key.
    pub fn heap_bytes(&self) -> usize {
        8 * self.target.len() + self.solver.len() + 96
    }
}

/// Where a layer finds the field another layer of its world relaxed for the same target, and
/// leaves the fields it relaxes (a cache the service bounds by memory).
pub trait TargetFields: Send + Sync {
    /// The field of `key`, when some layer left it.
    fn get(&self, key: &FieldKey) -> Option<Arc<TargetField>>;
    /// Leaves `field` under `key`.
    fn put(&self, key: FieldKey, field: Arc<TargetField>);
}

/// A question whether some work is still wanted, asked inside long loops.
pub type Cancelled = Arc<dyn Fn() -> bool + Send + Sync>;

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
    /// A layer over `space` among `obstacles`; `prepared` is the world's per-layout work, made
    /// for `space` with the settings' field and solver (None = the layer makes its own on its
    /// first tick).
    pub fn new(
        disc: Arc<dyn Discretization>,
        space: Arc<FreeSpace>,
        obstacles: Arc<Obstacles>,
        settings: LayerSettings,
        prepared: Option<&Prepared>,
    ) -> Result<Self, ModelError> {
        let solver = match prepared {
            Some(p) => p.solver_share(),
            None => solver_by_name(&settings.solver, &space, disc.dim())?,
        };
        let screened = prepared.and_then(|p| p.screened_share());
        let layer = DiscretizingLayer {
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
            cancelled: Arc::new(|| false),
            fields: None,
            lambda: 0.0,
            overlay: None,
            overlaid: None,
        };
        let mut layer = layer;
        layer.set_screened(screened);
        Ok(layer)
    }

    /// The descent field's screened solver (`shared`, or a new one), when the layout is one the
    /// direct solver takes.
    fn set_screened(&mut self, shared: Option<Screened>) {
        self.screened = takes_screened(self.field, &self.space, self.disc.dim())
            .then(|| shared.unwrap_or_default());
    }

    /// Shares the fields relaxed for a target through `fields` from now on: a target another
    /// layer of the same world relaxed already is not relaxed again.
    pub fn set_target_fields(&mut self, fields: Arc<dyn TargetFields>) {
        self.fields = Some(fields);
    }

    /// Makes this layer a fleet member's: from now on every tick records its state with the
    /// fleet and relaxes the other members near it into its field as holes
    /// ([`super::fleet`]; the descent field only, the others ignore it).
    pub fn set_overlay(&mut self, overlay: Overlay) {
        self.overlay = Some(overlay);
    }

    /// Asks `cancelled` inside every relaxation from now on: a relaxation it stops ends its tick
    /// with [`ModelError::Cancelled`].
    pub fn set_cancelled(&mut self, cancelled: Cancelled) {
        self.cancelled = cancelled;
    }

    /// Makes the per-layout work (the solver's, or the screened factor) now.
    pub fn prepare(&mut self) -> Result<(), ModelError> {
        match self.screened.as_mut() {
            Some(s) => s.prepare(&self.space),
            None => self.solver.prepare(&self.space),
        }
    }

    /// The identity of the per-layout work the layer's ticks relax with (see
    /// [`Relaxation::setup_id`]).
    pub fn setup_id(&self) -> Option<usize> {
        match &self.screened {
            Some(s) => s.setup_id(),
            None => self.solver.setup_id(),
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
    /// same from tick to tick, so readers may keep it), with a fleet member's overlay of this
    /// tick when it has one.
    pub fn sigma(&self) -> &Arc<Vec<f64>> {
        self.overlaid.as_ref().unwrap_or(&self.sigma)
    }

    /// The target's field without this tick's overlay.
    pub fn target_sigma(&self) -> &Arc<Vec<f64>> {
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

    /// Replaces obstacles and free space (same neurons), with the world's per-layout work made
    /// for `space` (`None`: the layer makes its own on its next tick); the next tick codes and
    /// relaxes anew.
    pub fn set_world(
        &mut self,
        space: Arc<FreeSpace>,
        obstacles: Arc<Obstacles>,
        prepared: Option<&Prepared>,
    ) {
        let new_layout = space.generation() != self.space.generation();
        if new_layout {
            self.solver = match prepared {
                Some(p) => p.solver_share(),
                // the name was checked when the layer was made; `auto` may choose anew
                None => solver_by_name(&self.solver_name, &space, self.disc.dim())
                    .unwrap_or_else(|_| self.solver.share()),
            };
            self.sigma = Arc::new(Vec::new()); // the warm start lives on other slots
        }
        self.space = space;
        self.obstacles = obstacles;
        self.overlaid = None;
        self.forget_target();
        if new_layout {
            self.set_screened(prepared.and_then(|p| p.screened_share()));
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
        self.overlaid = None;
        let mut result = self.code_and_relax(state, target, new_target);
        if result.is_ok() && self.field == FieldMode::Descent {
            if let Some(overlay) = self.overlay.as_mut() {
                match overlay.apply(
                    self.disc.as_ref(),
                    &self.space,
                    &self.sigma,
                    self.lambda,
                    state,
                ) {
                    Ok(o) => self.overlaid = o,
                    Err(e) => result = Err(e),
                }
            }
        }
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
        let mut hit = false;
        let coded = self.code_and_relax_once(state, target, new_target, &mut hit)?;
        if new_target && !hit {
            self.remember_target(target);
        }
        Ok(coded)
    }

    /// The key of the field this layer relaxes for `target` in [`TargetFields`].
    fn field_key(&self, target: &[f64]) -> FieldKey {
        FieldKey {
            generation: self.space.generation(),
            field: self.field.name(),
            coder: [self.coder.width().to_bits(), self.coder.radius().to_bits()],
            relax: [
                self.relax.tolerance.to_bits(),
                self.relax.max_iterations as u64,
                self.relax.max_work,
            ],
            solver: self.solver_name.clone(),
            target: target.iter().map(|x| x.to_bits()).collect(),
        }
    }

    /// Leaves the field just relaxed for `target` where other layers of the world find it.
    fn remember_target(&self, target: &[f64]) {
        let (Some(fields), Some(geodesic)) = (&self.fields, &self.geodesic) else {
            return;
        };
        let fixed = self.field != FieldMode::Dipole;
        fields.put(
            self.field_key(target),
            Arc::new(TargetField {
                sigma: fixed.then(|| self.sigma.clone()),
                stats: if fixed { self.fixed } else { None },
                sink: self.sink,
                geodesic: geodesic.clone(),
                lambda: self.lambda,
            }),
        );
    }

    fn code_and_relax_once(
        &mut self,
        state: &[f64],
        target: &[f64],
        new_target: bool,
        hit: &mut bool,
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
            // another layer of this world may have relaxed this target's field already
            let found = self
                .fields
                .as_ref()
                .and_then(|f| f.get(&self.field_key(target)));
            if let Some(found) = found {
                *hit = true;
                self.geodesic = Some(found.geodesic.clone());
                if let (Some(sigma), Some(stats)) = (&found.sigma, found.stats) {
                    self.sigma = sigma.clone();
                    self.fixed = Some(stats);
                    self.sink = found.sink;
                    self.lambda = found.lambda;
                    return self.finish(
                        state,
                        target,
                        SolveStats {
                            iterations: 0,
                            ..stats
                        },
                    );
                }
            }
        }
        let n_active = self.space.len();
        let solve = match self.field {
            FieldMode::Dipole => {
                let sigma = Arc::make_mut(&mut self.sigma);
                if sigma.len() != n_active {
                    sigma.clear();
                    sigma.resize(n_active, 0.0);
                }
                let cancelled = self.cancelled.clone();
                self.solver.relax_cancellable(
                    &self.space,
                    &self.flow.rhs,
                    sigma,
                    &self.relax,
                    &*cancelled,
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
                            self.lambda = screened.lambda();
                            self.sigma = Arc::new(sigma);
                            self.fixed = Some(st);
                            return self.finish(state, target, st);
                        }
                        point_sink_rhs(&self.space, sink)
                    };
                    let mut sigma = vec![0.0; n_active];
                    let cancelled = self.cancelled.clone();
                    self.lambda = 0.0;
                    let s = self.solver.relax_cancellable(
                        &self.space,
                        &rhs,
                        &mut sigma,
                        &self.relax,
                        &*cancelled,
                    )?;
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
            Arc::new(super::closed_loop::geodesic(
                disc,
                &self.space,
                &self.flow.target.slots,
                target,
            ))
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::closed_loop::free_space;
    use crate::model::coding::CoarseCoder;
    use crate::model::grid::Lattice;
    use crate::model::obstacles::Obstacle;
    use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};

    /// A 40² lattice with a box across part of the middle.
    fn world(field: FieldMode) -> (Arc<Lattice>, Arc<FreeSpace>, Arc<Obstacles>) {
        let l = Lattice::unit(2, 40).unwrap();
        let obstacles = Obstacles::new(
            l.lower(),
            l.upper(),
            vec![Obstacle::cuboid(&[0.0, 0.45], &[0.7, 0.55])],
        )
        .unwrap();
        let space = free_space(&l, &obstacles, 0.0, None, field).unwrap();
        (Arc::new(l), Arc::new(space), Arc::new(obstacles))
    }

    fn settings(field: FieldMode, solver: &str) -> LayerSettings {
        LayerSettings {
            coder: CoarseCoder::default(),
            field,
            wall_guard: false,
            relax: RelaxOptions::default(),
            solver: solver.into(),
        }
    }

    fn prepared(space: &FreeSpace, field: FieldMode, solver: &str) -> Prepared {
        crate::model::relax::unlimited(|setup| {
            Prepared::new(space, 2, field, solver, setup, Box::new(|_| Ok(())))
        })
        .unwrap()
    }

    /// Layers made from one world's prepared work relax with it (one factor or hierarchy, no
    /// set-up of their own) and get the field a layer with its own set-up gets.
    #[test]
    fn layers_of_one_world_share_its_prepared_solver() {
        let (state, target) = ([0.2, 0.9], [0.2, 0.1]);
        for (field, solver) in [
            (FieldMode::Dipole, "direct"),
            (FieldMode::Dipole, "multigrid"),
            (FieldMode::Target, "direct"),
            (FieldMode::Descent, "auto"),
        ] {
            let (l, space, obstacles) = world(field);
            let p = prepared(&space, field, solver);
            let id = p.setup_id();
            assert!(id.is_some(), "{field:?} {solver}: prepared");
            let layer = |prepared: Option<&Prepared>| {
                DiscretizingLayer::new(
                    l.clone(),
                    space.clone(),
                    obstacles.clone(),
                    settings(field, solver),
                    prepared,
                )
                .unwrap()
            };
            let (mut a, mut b, mut own) = (layer(Some(&p)), layer(Some(&p)), layer(None));
            for x in [&mut a, &mut b, &mut own] {
                x.tick(&state, &target).unwrap();
            }
            assert_eq!(a.setup_id(), id, "{field:?} {solver}");
            assert_eq!(b.setup_id(), id, "{field:?} {solver}");
            assert!(own.setup_id().is_some() && own.setup_id() != id);
            let d = crate::model::relax::tests::max_diff(a.sigma(), own.sigma());
            let range = crate::model::relax::tests::range(own.sigma());
            assert!(d <= 1e-8 * range, "{field:?} {solver}: {d} / {range}");
            // a learning run's solver shares it too (made on first use for a descent world)
            let r = p.relaxation(&space, &|| false).unwrap();
            if field != FieldMode::Descent {
                assert_eq!(r.setup_id(), id);
            }
            assert_eq!(
                p.relaxation(&space, &|| false).unwrap().setup_id(),
                r.setup_id()
            );
        }
    }

    /// The memory a set-up asks for covers what it then holds, and it is asked before the
    /// numeric work: a budget that refuses ends the set-up with `SetupMemory`.
    #[test]
    fn a_set_up_asks_for_its_memory_before_making_it() {
        for (field, solver) in [
            (FieldMode::Dipole, "direct"),
            (FieldMode::Dipole, "multigrid"),
            (FieldMode::Descent, "auto"),
        ] {
            let (_, space, _) = world(field);
            let asked = AtomicU64::new(0);
            let reserve = |b: u64| {
                asked.fetch_add(b, Ordering::Relaxed);
                Ok(())
            };
            let p = Prepared::new(
                &space,
                2,
                field,
                solver,
                &Setup::new(&|| false, &reserve),
                Box::new(|_| Ok(())),
            )
            .unwrap();
            let asked = asked.load(Ordering::Relaxed);
            let held = p.heap_bytes() as u64;
            assert!(
                asked >= held && held > 0,
                "{field:?} {solver}: asked {asked}, holds {held}"
            );
            let refuse = |_: u64| Err("no room".to_string());
            let e = Prepared::new(
                &space,
                2,
                field,
                solver,
                &Setup::new(&|| false, &refuse),
                Box::new(|_| Ok(())),
            )
            .unwrap_err();
            assert!(matches!(e, ModelError::SetupMemory { .. }), "{e:?}");
        }
    }

    /// A relaxation that is no longer wanted stops inside its loop, and a set-up between its
    /// steps.
    #[test]
    fn cancelled_work_stops_inside_its_loops() {
        let (l, space, obstacles) = world(FieldMode::Dipole);
        for solver in ["cg", "recurrent", "multigrid"] {
            let mut layer = DiscretizingLayer::new(
                l.clone(),
                space.clone(),
                obstacles.clone(),
                settings(FieldMode::Dipole, solver),
                None,
            )
            .unwrap();
            let asked = Arc::new(AtomicUsize::new(0));
            let seen = asked.clone();
            // wanted for the first few questions only
            layer.set_cancelled(Arc::new(move || seen.fetch_add(1, Ordering::Relaxed) >= 2));
            let e = layer.tick(&[0.2, 0.9], &[0.2, 0.1]).unwrap_err();
            assert!(matches!(e, ModelError::Cancelled(_)), "{solver}: {e:?}");
            assert!(asked.load(Ordering::Relaxed) >= 3, "{solver}");
        }
        let e = Prepared::new(
            &space,
            2,
            FieldMode::Dipole,
            "direct",
            &Setup::new(&|| true, &|_| Ok(())),
            Box::new(|_| Ok(())),
        )
        .unwrap_err();
        assert!(matches!(e, ModelError::Cancelled(_)), "{e:?}");
    }
}
