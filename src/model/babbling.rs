//! Babbling runs with progress (Sec. 3.4 driven to a sample budget): the core of `neuropilot
//! learn` and of the `Learn` RPC. After each chunk of samples a [`LearnProgress`] reports the
//! error of the learned inverse dynamics against the true plant when it is known ([`Truth`]), so
//! a learning curve (Fig. 8) falls out of any run.

use super::closed_loop::{Controller, ControllerConfig};
use super::coding::CoarseCoder;
use super::control::CommandConnections;
use super::freespace::FreeSpace;
use super::grid::{Discretization, Lattice};
use super::learning::{command_error, Babbler, CommandError, LearnConfig, Learner};
use super::obstacles::Obstacles;
use super::plant::Plant;
use super::relax::{RelaxOptions, Relaxation};
use super::rng::Rng;
use super::ModelError;
use std::sync::Arc;
use std::time::Instant;

/// The fixed parts of one session's network: its discretizing neurons, their receptive fields,
/// the plant model the command connections are for, and the relaxation the spreading activation
/// runs with (solver name and residual). A session and its learners share one.
#[derive(Clone)]
pub struct Network {
    /// The lattice of discretizing neurons.
    pub disc: Arc<Lattice>,
    /// Receptive fields.
    pub coder: CoarseCoder,
    /// The plant model.
    pub plant: Arc<dyn Plant>,
    /// Solver name.
    pub solver: String,
    /// Relaxation options.
    pub relax: RelaxOptions,
}

impl Network {
    /// A babbler of this network in `space` (without `obstacles`), relaxing with `solver`.
    pub fn babbler<'a>(
        &'a self,
        space: &'a FreeSpace,
        obstacles: &'a Obstacles,
        solver: &'a mut dyn Relaxation,
    ) -> Babbler<'a> {
        Babbler::new(
            self.disc.as_ref(),
            space,
            obstacles,
            self.plant.as_ref(),
            solver,
        )
        .coding(self.coder)
        .relaxing(self.relax)
    }
}

/// One progress report of a babbling run (what the `Learn` RPC streams).
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct LearnProgress {
    /// Samples learned from so far.
    pub samples_done: u64,
    /// Samples asked for.
    pub samples_total: u64,
    /// Error of the learned inverse dynamics against the true plant, when it is known (Fig. 8).
    pub command_error: Option<CommandError>,
    /// Mean angle (degrees) between the speed fields of the learned and the prewired controller,
    /// when the true plant is known (see [`speed_field_difference`]).
    pub speed_field_deg: Option<f64>,
    /// Babbling rate so far (samples per second of babbling, reporting excluded).
    pub samples_per_second: f64,
    /// Learning measured on the movements themselves, plant model or not: the mean angle
    /// (degrees) between the control that produced each movement babbled since the previous
    /// report and the control the commands learned until then give for it (prequential, see
    /// [`Learner::record_prediction`]); the previous report's value when no movement was learned
    /// from since, `None` before any.
    pub observed_error_deg: Option<f64>,
}

/// The true plant of a babbling run, for progress measures.
pub struct Truth {
    /// The discretization (shared, for controllers).
    pub disc: Arc<dyn Discretization>,
    /// Free space of the discretization.
    pub space: Arc<FreeSpace>,
    /// The plant.
    pub plant: Arc<dyn Plant>,
    /// Compute the speed-field difference too (two controllers, `8×8` ticks each).
    pub speed_field: bool,
}

/// Most sample points of [`speed_field_difference`].
pub const SPEED_FIELD_POINTS: usize = 64;

/// Mean angle in degrees between the plant velocities that a controller with `learned` commands
/// and one with the prewired commands produce, towards a target near the lower corner (the
/// paper's Fig. 4 comparison), over the middle 60% of the box: at a `k^n` grid of points, `k` the
/// largest (at least 2) with `k^n ≤ points`, or, when even `2^n` is more, at `points` points drawn
/// with a fixed seed. Returns NaN when `stop` says so first (it is asked before every point).
pub fn speed_field_difference(
    disc: Arc<dyn Discretization>,
    plant: Arc<dyn Plant>,
    learned: Arc<dyn CommandConnections>,
    points: usize,
    stop: &dyn Fn() -> bool,
) -> Result<f64, ModelError> {
    let n = disc.dim();
    let (lo, up) = (disc.lower().to_vec(), disc.upper().to_vec());
    let make = |c: Arc<dyn CommandConnections>| {
        Controller::new(
            disc.clone(),
            Obstacles::none(disc.as_ref()),
            c,
            ControllerConfig::default(),
        )
    };
    let mut a = make(learned)?;
    let mut b = make(Arc::new(super::control::PrewiredCommands::new(
        plant.clone(),
    )))?;
    let target: Vec<f64> = (0..n).map(|i| lo[i] + 0.05 * (up[i] - lo[i])).collect();
    let (mut v1, mut v2) = (vec![0.0; n], vec![0.0; n]);
    let points = points.max(1);
    // the grid's k: the largest with k^n <= points (0 when even 2^n is too many)
    let mut k = 0usize;
    while (k + 1).checked_pow(n as u32).is_some_and(|p| p <= points) {
        k += 1;
    }
    let grid = k >= 2;
    let total = if grid { k.pow(n as u32) } else { points };
    let mut rng = Rng::new(0x5eed);
    let mut sum = 0.0;
    for p in 0..total {
        if stop() {
            return Ok(f64::NAN);
        }
        let mut rest = p;
        let q: Vec<f64> = (0..n)
            .map(|i| {
                let c = if grid {
                    let c = rest % k;
                    rest /= k;
                    c as f64 / (k - 1) as f64
                } else {
                    rng.range(0.0, 1.0)
                };
                lo[i] + (0.2 + 0.6 * c) * (up[i] - lo[i])
            })
            .collect();
        let ta = a.tick(&q, Some(&target))?;
        let tb = b.tick(&q, Some(&target))?;
        plant.velocity(&q, &ta.control, &mut v1);
        plant.velocity(&q, &tb.control, &mut v2);
        let dot: f64 = v1.iter().zip(&v2).map(|(x, y)| x * y).sum();
        let den =
            (v1.iter().map(|x| x * x).sum::<f64>() * v2.iter().map(|x| x * x).sum::<f64>()).sqrt();
        let cos = if den > 0.0 { dot / den } else { -1.0 };
        sum += cos.clamp(-1.0, 1.0).acos().to_degrees();
    }
    Ok(sum / total as f64)
}

/// Work of one progress report on `disc` with `controls` (command error over every connection;
/// with the speed field, two relaxations per sample point), in the units of
/// [`sample_work`].
pub fn report_work(disc: &dyn Discretization, controls: usize, speed_field: bool) -> u64 {
    let n = disc.dim() as u64;
    let ids = disc.connection_ids() as u64;
    let errors = ids.saturating_mul(n * controls as u64 + n);
    let field = if speed_field {
        (2 * SPEED_FIELD_POINTS as u64).saturating_mul(sample_work(disc, controls))
    } else {
        0
    };
    errors.saturating_add(field)
}

/// Work of one babbling sample on `disc` with `controls`: neurons × (dimensions + controls + 1),
/// a relaxation and a Hebbian update.
pub fn sample_work(disc: &dyn Discretization, controls: usize) -> u64 {
    (disc.len() as u64).saturating_mul((disc.dim() + controls + 1) as u64)
}

/// Babbles `samples` times in chunks of `report_every`, calling `on_progress` after each chunk;
/// returning [`std::ops::ControlFlow::Break`] stops the run. The learner is updated one whole
/// sample at a time, so when the run stops (cancelled or done) it holds every sample seen so far
/// and `learner.commands(disc)` are the last consistent weights. Returns true when all samples
/// were done, false when cancelled. The movements are drawn from `source` (a real plant) when it is given, else from the
/// babbler's model plant; `stop` is asked before every sample (true: the run ends there, with
/// every sample seen in the learner, and returns false). This is the core of the `Learn` RPC.
#[allow(clippy::too_many_arguments)]
pub fn babble_reporting<E: From<ModelError>>(
    babbler: &mut Babbler<'_>,
    learner: &mut Learner,
    samples: usize,
    report_every: usize,
    cfg: &LearnConfig,
    rng: &mut Rng,
    truth: Option<&Truth>,
    mut source: Option<&mut super::learning::MovementSource<'_, E>>,
    on_progress: &mut dyn FnMut(&LearnProgress) -> std::ops::ControlFlow<()>,
    stop: &dyn Fn() -> bool,
) -> Result<bool, E> {
    let chunk = report_every.max(1);
    let (mut done, mut seconds) = (0usize, 0.0);
    let mut observed = None;
    while done < samples {
        let n = chunk.min(samples - done);
        let t0 = Instant::now();
        let learned = match source.as_mut() {
            Some(src) => babbler.babble_from(learner, n, rng, &mut **src, stop)?,
            None => babbler.babble(learner, n, cfg, rng, &mut |_| {}, stop)?,
        };
        seconds += t0.elapsed().as_secs_f64();
        done += learned;
        observed = learner.take_observed_error_deg().or(observed);
        if learned < n {
            // stopped between samples: every sample seen is in the learner
            return Ok(false);
        }
        let (command_error, speed_field_deg) = match truth {
            Some(t) => {
                let table = Arc::new(learner.commands(t.disc.as_ref()));
                let e = command_error(t.disc.as_ref(), &t.space, t.plant.as_ref(), table.as_ref());
                let s = if t.speed_field {
                    Some(speed_field_difference(
                        t.disc.clone(),
                        t.plant.clone(),
                        table,
                        SPEED_FIELD_POINTS,
                        stop,
                    )?)
                    .filter(|d| !d.is_nan())
                } else {
                    None
                };
                (Some(e), s)
            }
            None => (None, None),
        };
        let p = LearnProgress {
            samples_done: done as u64,
            samples_total: samples as u64,
            command_error,
            speed_field_deg,
            samples_per_second: done as f64 / seconds.max(1e-9),
            observed_error_deg: observed,
        };
        if on_progress(&p).is_break() {
            return Ok(done >= samples);
        }
    }
    Ok(true)
}
