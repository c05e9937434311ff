//! The controller and the closed loop (Sec. 3.3, Steps 1–4): code the state, relax, read the
//! interneurons, sum the control neurons, apply the control, integrate, repeat.
//!
//! **Tracked speed** (READING-NOTES question 4): the raw control of Eq. 16 yields a speed whose size
//! follows the field's gradient, large near the plant's own source and tiny far from it. The
//! controller tracks a shaped field instead: the direction of the planned speed d times a speed
//! profile, `v = speed · clamp(distance / slow_radius, min_fraction, 1)`, i.e. the control is scaled
//! by `v / |d|` (a state-dependent κ in Eq. 10). Far from the target the plant moves at `speed`;
//! within `slow_radius` it slows linearly, which removes the overshoot a constant speed would give.

use super::coding::CoarseCoder;
use super::control::{control_vector, CommandConnections};
#[allow(unused_imports)]
use super::discretizing::Coded;
use super::discretizing::{DiscretizingLayer, LayerSettings};
use super::error::{check_vector, ModelError};
use super::freespace::FreeSpace;
use super::grid::Discretization;
#[allow(unused_imports)]
use super::interneuron::Guard;
use super::interneuron::{InterneuronOutputs, ReadSettings, Reading, Rectification};
use super::obstacles::{Coverage, Layout, Obstacles};
use super::plant::{rk4_step, Plant};
use super::relax::{RelaxOptions, SolveStats};
use std::sync::Arc;
use std::time::{Duration, Instant};

/// The tracked speed profile.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SpeedProfile {
    /// Cruise speed (state units per second).
    pub speed: f64,
    /// Distance to the target below which the speed falls linearly.
    pub slow_radius: f64,
    /// Smallest fraction of the cruise speed (keeps the plant from creeping forever).
    pub min_fraction: f64,
}

impl SpeedProfile {
    /// The desired speed at `distance` from the target.
    pub fn at(&self, distance: f64) -> f64 {
        self.speed * (distance / self.slow_radius).clamp(self.min_fraction, 1.0)
    }

    /// The tracked speed at `distance` from the target when the interneuron layer steers the
    /// plant at a point `reach` away ([`InterneuronOutputs::reach`]): never more than a step of a
    /// client that moves at most `tolerance` per step at cruise speed (speed × dt ≤ tolerance)
    /// needs to get there, so no step overshoots it.
    pub fn tracked(&self, distance: f64, reach: Option<f64>, tolerance: f64) -> f64 {
        let v = self.at(distance);
        match reach {
            Some(r) if tolerance > 0.0 => v.min(self.speed * r / tolerance),
            _ => v,
        }
    }
}

pub use super::field::{target_rhs, FieldMode};

/// Settings of a controller.
#[derive(Debug, Clone, PartialEq)]
pub struct ControllerConfig {
    /// Receptive fields.
    pub coder: CoarseCoder,
    /// Interneuron rectification.
    pub rectification: Rectification,
    /// Obstacle activity above which a neuron is inactive.
    pub obstacle_threshold: f64,
    /// Clearance from obstacles in state units: a neuron whose cell widened by it overlaps an
    /// obstacle falls silent unless free space needs it to stay connected
    /// ([`Obstacles::clearance_mask`]). `None` = half a spacing along each axis, which silences
    /// the neurons whose centre is within one spacing of an obstacle: a buffer of silent cells
    /// that the plant may graze without touching the obstacle.
    pub clearance: Option<f64>,
    /// Relaxation residual and budget.
    pub relax: RelaxOptions,
    /// Solver name (see [`super::relax::SOLVER_NAMES`]).
    pub solver: String,
    /// Which external flow the control reads.
    pub field: FieldMode,
    /// Silence interneurons that push the plant out of free space when it touches its edge
    /// (see [`Guard`]; blob readings only).
    pub wall_guard: bool,
    /// Normalise each blob neuron's interneuron outputs to one unit of activity (the paper's
    /// footnote to Eq. 15).
    pub normalise_flows: bool,
    /// Tracked speed; `None` = defaults from the lattice spacing.
    pub speed: Option<SpeedProfile>,
    /// Distance at which the target counts as reached; `None` = half the smallest spacing.
    pub tolerance: Option<f64>,
}

impl Default for ControllerConfig {
    fn default() -> Self {
        ControllerConfig {
            coder: CoarseCoder::default(),
            rectification: Rectification::Signed,
            obstacle_threshold: 0.0,
            clearance: None,
            relax: RelaxOptions::default(),
            solver: "auto".into(),
            field: FieldMode::Dipole,
            wall_guard: true,
            normalise_flows: false,
            speed: None,
            tolerance: None,
        }
    }
}

/// The active mask of `obstacles` on `disc` for an obstacle `threshold` and a `clearance` (state
/// units; `None` = half a spacing along each axis), keeping free space connected, with the
/// prudent coverage (see [`free_layout`]).
pub fn free_mask(
    disc: &dyn Discretization,
    obstacles: &Obstacles,
    threshold: f64,
    clearance: Option<f64>,
) -> Result<Vec<bool>, ModelError> {
    Ok(free_layout(disc, obstacles, threshold, clearance, Coverage::Prudent)?.mask)
}

/// The free space of `obstacles` on `disc` for `field` (its [`FieldMode::coverage`]), an obstacle
/// `threshold` and a `clearance`.
pub fn free_space(
    disc: &dyn Discretization,
    obstacles: &Obstacles,
    threshold: f64,
    clearance: Option<f64>,
    field: FieldMode,
) -> Result<FreeSpace, ModelError> {
    free_space_stoppable(disc, obstacles, threshold, clearance, field, &|| false)
}

/// [`free_space`], stopping with [`ModelError::Cancelled`] at its next check once `stop()` says
/// so.
pub fn free_space_stoppable(
    disc: &dyn Discretization,
    obstacles: &Obstacles,
    threshold: f64,
    clearance: Option<f64>,
    field: FieldMode,
    stop: &dyn Fn() -> bool,
) -> Result<FreeSpace, ModelError> {
    let coverage = field.coverage();
    let layout = free_layout_stoppable(disc, obstacles, threshold, clearance, coverage, stop)?;
    FreeSpace::with_layout(disc, &layout)
}

/// How the neurons of `disc` cover `obstacles` ([`Obstacles::layout`]) for an obstacle
/// `threshold` and a `clearance` (state units; `None` = half a spacing along each axis).
pub fn free_layout(
    disc: &dyn Discretization,
    obstacles: &Obstacles,
    threshold: f64,
    clearance: Option<f64>,
    coverage: Coverage,
) -> Result<Layout, ModelError> {
    free_layout_stoppable(disc, obstacles, threshold, clearance, coverage, &|| false)
}

/// [`free_layout`], stopping with [`ModelError::Cancelled`] at its next check once `stop()` says
/// so ([`Obstacles::layout_stoppable`]).
pub fn free_layout_stoppable(
    disc: &dyn Discretization,
    obstacles: &Obstacles,
    threshold: f64,
    clearance: Option<f64>,
    coverage: Coverage,
    stop: &dyn Fn() -> bool,
) -> Result<Layout, ModelError> {
    if !(threshold.is_finite() && (0.0..1.0).contains(&threshold)) {
        return Err(ModelError::invalid(
            "obstacle threshold",
            format!("{threshold} (must be in [0, 1))"),
        ));
    }
    let widen: Vec<f64> = match clearance {
        None => disc.spacing().iter().map(|h| 0.5 * h).collect(),
        Some(c) => {
            let h_max = disc.spacing().iter().cloned().fold(0.0, f64::max);
            if !(c.is_finite() && c >= 0.0 && c <= 8.0 * h_max) {
                return Err(ModelError::invalid(
                    "clearance",
                    format!("{c} (must be in [0, 8 spacings])"),
                ));
            }
            vec![c; disc.dim()]
        }
    };
    obstacles.layout_stoppable(disc, threshold, &widen, coverage, stop)
}

/// What one tick produced.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Tick {
    /// The control vector to apply (Eq. 16 scaled to the tracked speed).
    pub control: Vec<f64>,
    /// Eq. 16 as it is, unscaled.
    pub raw_control: Vec<f64>,
    /// Planned speed vector d (Eq. 8) scaled like the control: the velocity the plant should get.
    pub planned_velocity: Vec<f64>,
    /// Distance from the state to the target.
    pub distance: f64,
    /// Distance to go through free space (see [`Coded::distance_to_go`]).
    pub distance_to_go: f64,
    /// True within the tolerance.
    pub reached: bool,
    /// True when the interneuron layer found no way on (see [`InterneuronOutputs::stalled`]).
    pub stalled: bool,
    /// Relaxation statistics.
    pub solve: Option<SolveStats>,
    /// Time spent in the discretizing layer (coding + relaxation).
    pub discretizing: Duration,
    /// Time spent in the interneuron layer.
    pub interneuron: Duration,
    /// Time spent in the control layer.
    pub control_time: Duration,
}

/// A controller: discretizing layer, interneurons and control neurons for one world.
pub struct Controller {
    layer: DiscretizingLayer,
    commands: Arc<dyn CommandConnections>,
    config: ControllerConfig,
    speed: SpeedProfile,
    tolerance: f64,
    inter: InterneuronOutputs,
    target: Option<Vec<f64>>,
}

/// The tracked-speed profile and reach tolerance a controller on `disc` uses: the configured
/// ones, or cruise speed 1 slowing within two spacings and half the smallest spacing.
pub fn speed_and_tolerance(
    disc: &dyn Discretization,
    speed: Option<SpeedProfile>,
    tolerance: Option<f64>,
) -> Result<(SpeedProfile, f64), ModelError> {
    let h_min = disc.spacing().iter().cloned().fold(f64::INFINITY, f64::min);
    let h_max = disc.spacing().iter().cloned().fold(0.0, f64::max);
    let speed = speed.unwrap_or(SpeedProfile {
        speed: 1.0,
        slow_radius: 2.0 * h_max,
        min_fraction: 0.1,
    });
    let positive = |x: f64| x.is_finite() && x > 0.0;
    let valid = positive(speed.speed)
        && positive(speed.slow_radius)
        && speed.min_fraction > 0.0
        && speed.min_fraction <= 1.0;
    if !valid {
        return Err(ModelError::invalid(
            "speed profile",
            format!("{speed:?}: speed and slow radius must be positive, min fraction in (0, 1]"),
        ));
    }
    let tolerance = tolerance.unwrap_or(0.5 * h_min);
    if !(tolerance.is_finite() && tolerance > 0.0) {
        return Err(ModelError::invalid("tolerance", format!("{tolerance}")));
    }
    Ok((speed, tolerance))
}

impl Controller {
    /// A controller on `disc` among `obstacles` with the given command connections.
    pub fn new(
        disc: Arc<dyn Discretization>,
        obstacles: Obstacles,
        commands: Arc<dyn CommandConnections>,
        config: ControllerConfig,
    ) -> Result<Self, ModelError> {
        let space = Arc::new(free_space(
            disc.as_ref(),
            &obstacles,
            config.obstacle_threshold,
            config.clearance,
            config.field,
        )?);
        let (speed, tolerance) =
            speed_and_tolerance(disc.as_ref(), config.speed, config.tolerance)?;
        let layer = DiscretizingLayer::new(
            disc,
            space,
            Arc::new(obstacles),
            LayerSettings {
                coder: config.coder,
                field: config.field,
                wall_guard: config.wall_guard,
                relax: config.relax,
                solver: config.solver.clone(),
            },
            None,
        )?;
        Ok(Controller {
            layer,
            commands,
            config,
            speed,
            tolerance,
            inter: InterneuronOutputs::default(),
            target: None,
        })
    }

    /// The discretization.
    pub fn discretization(&self) -> &Arc<dyn Discretization> {
        self.layer.discretization()
    }
    /// The free space.
    pub fn free_space(&self) -> &Arc<FreeSpace> {
        self.layer.free_space()
    }
    /// The obstacles.
    pub fn obstacles(&self) -> &Obstacles {
        self.layer.obstacles()
    }
    /// The discretizing layer.
    pub fn layer(&self) -> &DiscretizingLayer {
        &self.layer
    }
    /// The configuration.
    pub fn config(&self) -> &ControllerConfig {
        &self.config
    }
    /// The tracked speed profile.
    pub fn speed(&self) -> SpeedProfile {
        self.speed
    }
    /// Reach tolerance.
    pub fn tolerance(&self) -> f64 {
        self.tolerance
    }
    /// The command connections.
    pub fn commands(&self) -> &Arc<dyn CommandConnections> {
        &self.commands
    }
    /// Replaces the command connections (e.g. after learning).
    pub fn set_commands(
        &mut self,
        commands: Arc<dyn CommandConnections>,
    ) -> Result<(), ModelError> {
        if commands.controls() != self.commands.controls() {
            return Err(ModelError::WeightsMismatch(format!(
                "{} controls, the controller has {}",
                commands.controls(),
                self.commands.controls()
            )));
        }
        self.commands = commands;
        Ok(())
    }
    /// The last equilibrium, over the active slots.
    pub fn sigma(&self) -> &[f64] {
        self.layer.sigma()
    }
    /// The last interneuron outputs.
    pub fn interneurons(&self) -> &InterneuronOutputs {
        &self.inter
    }
    /// The current target.
    pub fn target(&self) -> Option<&[f64]> {
        self.target.as_deref()
    }

    /// Replaces the obstacles (nonstationary environments): the next tick uses the new layout.
    pub fn set_obstacles(&mut self, obstacles: Obstacles) -> Result<(), ModelError> {
        let disc = self.layer.discretization().clone();
        let new = free_space(
            disc.as_ref(),
            &obstacles,
            self.config.obstacle_threshold,
            self.config.clearance,
            self.config.field,
        )?;
        let old = self.layer.free_space();
        // the same free space keeps its generation, and so the solver's factor or hierarchy
        let space = if new.same_layout(old) {
            old.clone()
        } else {
            Arc::new(new)
        };
        self.layer.set_world(space, Arc::new(obstacles), None);
        Ok(())
    }

    /// Checks a state or target: dimension, finiteness, inside the box, not inside an obstacle.
    pub fn check_point(&self, what: &str, q: &[f64]) -> Result<(), ModelError> {
        self.layer.check_point(what, q)
    }

    /// Sets the target (checked).
    pub fn set_target(&mut self, target: &[f64]) -> Result<(), ModelError> {
        self.check_point("target", target)?;
        self.target = Some(target.to_vec());
        Ok(())
    }

    /// One tick at `state` (Steps 1–4 of Sec. 3.3). `target` replaces the current one when given.
    pub fn tick(&mut self, state: &[f64], target: Option<&[f64]>) -> Result<Tick, ModelError> {
        let t0 = Instant::now();
        if let Some(t) = target {
            self.set_target(t)?;
        }
        let Some(tgt) = self.target.clone() else {
            return Err(ModelError::invalid("target", "no target has been set"));
        };
        let coded = self.layer.tick(state, &tgt)?;
        let t1 = Instant::now();
        let layer = &self.layer;
        self.inter.read(
            &Reading {
                disc: layer.discretization().as_ref(),
                space: layer.free_space(),
                sigma: layer.sigma(),
                blob: layer.blob(),
                state,
                target: &tgt,
                sink: layer.sink(),
            },
            &ReadSettings {
                rectification: self.config.rectification,
                normalise: self.config.normalise_flows,
                guard: &coded.guard,
            },
        );
        let t2 = Instant::now();
        let speed = self
            .speed
            .tracked(coded.distance, self.inter.reach, self.tolerance);
        let tracked = tracked_control(
            layer.discretization().as_ref(),
            &self.inter,
            self.commands.as_ref(),
            speed,
        );
        let t3 = Instant::now();
        let reached = coded.distance <= self.tolerance;
        Ok(Tick {
            control: tracked.control,
            raw_control: tracked.raw,
            planned_velocity: tracked.planned_velocity,
            distance: coded.distance,
            distance_to_go: coded.distance_to_go,
            reached,
            stalled: !reached && self.inter.stalled,
            solve: Some(coded.solve),
            discretizing: t1 - t0,
            interneuron: t2 - t1,
            control_time: t3 - t2,
        })
    }
}

/// The control layer's output for one tick (Eq. 16 and the tracked speed).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct TrackedControl {
    /// Eq. 16 as it is, unscaled (without the withdrawal reflexes).
    pub raw: Vec<f64>,
    /// The control to apply: Eq. 16 scaled so that the planned speed d has the tracked speed,
    /// plus the guard's withdrawal reflexes at the tracked speed times their fraction.
    pub control: Vec<f64>,
    /// The velocity the plant should get: d scaled like the control, plus the withdrawal.
    pub planned_velocity: Vec<f64>,
}

/// Sums the interneuron outputs through the command connections and scales them to the tracked
/// speed `speed` (the controller's tick and the service's control layer both come here).
pub fn tracked_control(
    disc: &dyn Discretization,
    inter: &InterneuronOutputs,
    commands: &dyn CommandConnections,
    speed: f64,
) -> TrackedControl {
    let mut raw = Vec::new();
    control_vector(disc, inter, commands, &mut raw);
    let dnorm = norm(&inter.planned);
    let gain = if dnorm > 0.0 { speed / dnorm } else { 0.0 };
    let mut control: Vec<f64> = raw.iter().map(|u| u * gain).collect();
    let mut planned_velocity: Vec<f64> = inter.planned.iter().map(|d| d * gain).collect();
    if !inter.withdrawal.is_empty() {
        // the reflexes are flows per unit of tracked speed, added after the scaling so that a
        // small (or fully silenced) d cannot make them dominate or vanish
        let mut reflex = vec![0.0; commands.controls()];
        let mut start = 0;
        let units = &inter.withdrawal;
        while start < units.len() {
            let from = units[start].from;
            let mut end = start;
            while end < units.len() && units[end].from == from {
                end += 1;
            }
            commands.accumulate(disc, from as usize, &units[start..end], &mut reflex);
            start = end;
        }
        for (c, r) in control.iter_mut().zip(&reflex) {
            *c += speed * r;
        }
        for (p, w) in planned_velocity.iter_mut().zip(&inter.withdrawal_velocity) {
            *p += speed * w;
        }
    }
    TrackedControl {
        raw,
        control,
        planned_velocity,
    }
}

/// Dijkstra over the free space from the `sources` slots (distance = that of their centre to
/// `point`), with connection lengths |c_j − c_i|.
pub fn geodesic(
    disc: &dyn Discretization,
    space: &FreeSpace,
    sources: &[u32],
    point: &[f64],
) -> Vec<f64> {
    use std::cmp::{Ordering, Reverse};
    use std::collections::BinaryHeap;
    #[derive(PartialEq)]
    struct Key(f64);
    impl Eq for Key {}
    impl PartialOrd for Key {
        fn partial_cmp(&self, o: &Self) -> Option<Ordering> {
            Some(self.cmp(o))
        }
    }
    impl Ord for Key {
        fn cmp(&self, o: &Self) -> Ordering {
            self.0.total_cmp(&o.0)
        }
    }
    let mut d = vec![f64::INFINITY; space.len()];
    let mut heap = BinaryHeap::new();
    let key = |x: f64| Reverse(Key(x));
    let n = disc.dim();
    let mut ci = vec![0.0; n];
    let mut cj = vec![0.0; n];
    for &a in sources {
        disc.centre(space.neuron(a as usize), &mut ci);
        let x = dist(&ci, point);
        if x < d[a as usize] {
            d[a as usize] = x;
            heap.push((key(x), a));
        }
    }
    while let Some((Reverse(Key(k)), a)) = heap.pop() {
        let a = a as usize;
        if k > d[a] {
            continue; // a stale entry
        }
        disc.centre(space.neuron(a), &mut ci);
        for &b in space.neighbours(a) {
            disc.centre(space.neuron(b as usize), &mut cj);
            let nd = d[a] + dist(&ci, &cj);
            if nd < d[b as usize] {
                d[b as usize] = nd;
                heap.push((key(nd), b));
            }
        }
    }
    d
}

/// True when the straight segment from `a` to `b` enters an obstacle (checked at its end and at
/// three interior points: steps are a fraction of a cell, so a corner cannot hide between them).
pub fn segment_hits(obstacles: &Obstacles, a: &[f64], b: &[f64]) -> bool {
    let mut p = vec![0.0; a.len()];
    [0.25, 0.5, 0.75, 1.0].iter().any(|t| {
        for k in 0..a.len() {
            p[k] = a[k] + t * (b[k] - a[k]);
        }
        obstacles.contains(&p)
    })
}

pub use super::grid::dist;

/// Euclidean norm.
pub fn norm(a: &[f64]) -> f64 {
    a.iter().map(|x| x * x).sum::<f64>().sqrt()
}

/// Options of a closed-loop run.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DriveOptions {
    /// Integration step (seconds); 0 = a quarter of the smallest spacing at cruise speed.
    pub dt: f64,
    /// Step budget.
    pub max_steps: usize,
    /// Steps without progress before the run counts as stalled.
    pub stall_window: usize,
}

impl Default for DriveOptions {
    fn default() -> Self {
        DriveOptions {
            dt: 0.0,
            max_steps: 20_000,
            stall_window: 400,
        }
    }
}

/// How a closed-loop run ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Outcome {
    /// Within the tolerance of the target.
    Reached,
    /// No progress over the stall window, barely moving.
    Stalled,
    /// No progress over the stall window while moving back and forth.
    Oscillating,
    /// The step budget ran out while still making progress.
    OutOfSteps,
    /// The plant entered an obstacle or left the box.
    Collision,
}

/// Watches a run for stalls and oscillation.
#[derive(Debug, Clone)]
pub struct LoopMonitor {
    window: usize,
    min_progress: f64,
    best: f64,
    since_best: usize,
    moved_since_best: f64,
    anchor: Vec<f64>,
}

impl LoopMonitor {
    /// A monitor that wants `min_progress` (distance) within every `window` steps.
    pub fn new(window: usize, min_progress: f64) -> Self {
        LoopMonitor {
            window: window.max(1),
            min_progress,
            best: f64::INFINITY,
            since_best: 0,
            moved_since_best: 0.0,
            anchor: vec![],
        }
    }

    /// Records a step from `prev` to `state` at `distance` from the target; returns the verdict when
    /// the run should stop for lack of progress.
    pub fn observe(&mut self, prev: &[f64], state: &[f64], distance: f64) -> Option<Outcome> {
        if distance < self.best - self.min_progress {
            self.best = distance;
            self.since_best = 0;
            self.moved_since_best = 0.0;
            self.anchor = state.to_vec();
            return None;
        }
        self.since_best += 1;
        self.moved_since_best += dist(prev, state);
        if self.since_best < self.window {
            return None;
        }
        let net = dist(&self.anchor, state);
        // moving a lot while going nowhere is oscillation; barely moving is a stall
        if self.moved_since_best > 4.0 * net.max(self.min_progress) {
            Some(Outcome::Oscillating)
        } else {
            Some(Outcome::Stalled)
        }
    }
}

/// A closed-loop run's record.
#[derive(Debug, Clone, Default)]
pub struct Trajectory {
    /// Times of the states.
    pub times: Vec<f64>,
    /// States, starting with the start.
    pub states: Vec<Vec<f64>>,
    /// Control applied after each state (one fewer than states when the run ended by reaching).
    pub controls: Vec<Vec<f64>>,
    /// Planned velocities after each state.
    pub planned: Vec<Vec<f64>>,
    /// Distances to the target at each state.
    pub distances: Vec<f64>,
    /// Relaxation iterations per tick.
    pub iterations: Vec<usize>,
    /// How it ended.
    pub outcome: Option<Outcome>,
    /// Total time in the discretizing, interneuron and control layers.
    pub layer_time: [Duration; 3],
}

impl Trajectory {
    /// Length of the path travelled.
    pub fn path_length(&self) -> f64 {
        self.states.windows(2).map(|w| dist(&w[0], &w[1])).sum()
    }
    /// Number of control steps taken.
    pub fn steps(&self) -> usize {
        self.states.len().saturating_sub(1)
    }
    /// True when the target was reached.
    pub fn reached(&self) -> bool {
        self.outcome == Some(Outcome::Reached)
    }
}

/// Drives `plant` from `start` to `target` with `controller` (zero-order hold, RK4 with step dt).
pub fn drive(
    controller: &mut Controller,
    plant: &dyn Plant,
    start: &[f64],
    target: &[f64],
    opts: &DriveOptions,
) -> Result<Trajectory, ModelError> {
    let n = controller.discretization().dim();
    check_vector("start", start, n)?;
    if plant.dim() != n || plant.controls() != controller.commands().controls() {
        return Err(ModelError::Dimension {
            what: "plant".into(),
            expected: n,
            got: plant.dim(),
        });
    }
    controller.check_point("start", start)?;
    controller.set_target(target)?;
    let h_min = controller
        .discretization()
        .spacing()
        .iter()
        .cloned()
        .fold(f64::INFINITY, f64::min);
    let dt = if opts.dt > 0.0 && opts.dt.is_finite() {
        opts.dt
    } else {
        0.25 * h_min / controller.speed().speed
    };
    let mut monitor = LoopMonitor::new(opts.stall_window, 0.01 * h_min);
    let mut traj = Trajectory::default();
    let mut q = start.to_vec();
    let mut next = vec![0.0; n];
    let mut t = 0.0;
    traj.times.push(t);
    traj.states.push(q.clone());
    for _ in 0..opts.max_steps {
        let tick = controller.tick(&q, None)?;
        traj.distances.push(tick.distance);
        traj.layer_time[0] += tick.discretizing;
        traj.layer_time[1] += tick.interneuron;
        traj.layer_time[2] += tick.control_time;
        if tick.reached {
            traj.outcome = Some(Outcome::Reached);
            return Ok(traj);
        }
        traj.iterations.push(tick.solve.map_or(0, |s| s.iterations));
        rk4_step(plant, &q, &tick.control, dt, &mut next);
        t += dt;
        traj.controls.push(tick.control);
        traj.planned.push(tick.planned_velocity);
        traj.times.push(t);
        traj.states.push(next.clone());
        let inside = controller
            .discretization()
            .check_point("state", &next)
            .is_ok();
        if !inside || segment_hits(controller.obstacles(), &q, &next) {
            traj.outcome = Some(Outcome::Collision);
            return Ok(traj);
        }
        if let Some(verdict) = monitor.observe(&q, &next, tick.distance_to_go) {
            traj.outcome = Some(verdict);
            return Ok(traj);
        }
        std::mem::swap(&mut q, &mut next);
    }
    traj.outcome = Some(Outcome::OutOfSteps);
    Ok(traj)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::control::CommandTable;
    use crate::model::grid::Lattice;
    use crate::model::interneuron::Interneuron;

    #[test]
    fn the_speed_profile_slows_linearly_near_the_target_and_never_overshoots_the_reach() {
        let p = SpeedProfile {
            speed: 2.0,
            slow_radius: 0.5,
            min_fraction: 0.1,
        };
        assert_eq!(p.at(10.0), 2.0);
        assert!((p.at(0.25) - 1.0).abs() < 1e-12);
        assert!((p.at(0.0) - 0.2).abs() < 1e-12);
        // a step of speed × dt ≤ tolerance at cruise must not pass a point 0.05 away
        assert!((p.tracked(10.0, Some(0.05), 0.1) - 1.0).abs() < 1e-12);
        assert_eq!(p.tracked(10.0, Some(5.0), 0.1), 2.0);
        assert_eq!(p.tracked(10.0, None, 0.1), 2.0);
        assert_eq!(p.tracked(10.0, Some(0.05), 0.0), 2.0);
    }

    #[test]
    fn the_control_is_scaled_so_that_the_planned_speed_has_the_tracked_speed() {
        let l = Lattice::new(&[0.0, 0.0], &[3.0, 3.0], &[3, 3], false).unwrap();
        let mut id = 0;
        l.for_each_connection(4, &mut |j, c| {
            if j == 5 {
                id = c;
            }
        });
        let mut table = CommandTable::zeros(l.connection_ids(), 2);
        table.get_mut(id).copy_from_slice(&[3.0, -1.0]);
        let inter = InterneuronOutputs {
            units: vec![Interneuron {
                from: 4,
                to: 5,
                connection: id as u32,
                flow: 0.5,
                weight: 1.0,
            }],
            planned: vec![0.5, 0.0],
            ..InterneuronOutputs::default()
        };
        let t = tracked_control(&l, &inter, &table, 2.0);
        assert_eq!(t.raw, vec![1.5, -0.5]);
        // |d| = 0.5 scaled to 2: a gain of 4 on the control and on d
        assert_eq!(t.control, vec![6.0, -2.0]);
        assert_eq!(t.planned_velocity, vec![2.0, 0.0]);
        // no planned speed, no control
        let none = tracked_control(&l, &InterneuronOutputs::default(), &table, 2.0);
        assert_eq!(none.control, vec![0.0, 0.0]);
    }

    #[test]
    fn the_loop_monitor_tells_a_stall_from_an_oscillation() {
        let mut m = LoopMonitor::new(3, 0.01);
        assert_eq!(m.observe(&[0.0], &[0.1], 1.0), None);
        // progress resets the window
        assert_eq!(m.observe(&[0.1], &[0.2], 0.9), None);
        // barely moving for a window: a stall
        let mut verdict = None;
        for _ in 0..3 {
            verdict = m.observe(&[0.2], &[0.2001], 0.9);
        }
        assert_eq!(verdict, Some(Outcome::Stalled));
        // moving back and forth for a window: an oscillation
        let mut m = LoopMonitor::new(4, 0.01);
        m.observe(&[0.0], &[0.0], 1.0);
        let mut verdict = None;
        for k in 0..4 {
            let (a, b) = if k % 2 == 0 { (0.0, 0.3) } else { (0.3, 0.0) };
            verdict = m.observe(&[a], &[b], 1.0);
        }
        assert_eq!(verdict, Some(Outcome::Oscillating));
        assert!((dist(&[0.0, 3.0], &[4.0, 0.0]) - 5.0).abs() < 1e-12);
        assert!((norm(&[3.0, 4.0]) - 5.0).abs() < 1e-12);
    }
}
