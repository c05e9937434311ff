//! Learning workflows on top of [`crate::model::learning`]: babbling into a weights
//! file (`neuropilot learn`), the learning-curve bench (`neuropilot bench learn`), and online
//! adaptation of the command connections from movements observed while driving.

use crate::formats::weights::{self, LatticeSpec, PendingSave, Weights, WeightsError, WeightsMeta};
use crate::model::closed_loop::{Controller, ControllerConfig, FieldMode};
use crate::model::coding::CoarseCoder;
use crate::model::control::CommandConnections;
use crate::model::field::ExternalFlow;
use crate::model::freespace::FreeSpace;
use crate::model::grid::{Discretization, Lattice};
use crate::model::interneuron::InterneuronOutputs;
use crate::model::learning::{
    command_error, Babbler, CommandError, LearnConfig, Learner, Movement, Rule, Schedule,
};
use crate::model::obstacles::Obstacles;
use crate::model::plant::{rk4_step, LinearPlant, Plant, RotationPlant};
use crate::model::relax::{ConjugateGradient, RelaxOptions};
use crate::model::rng::Rng;
use crate::model::ModelError;
use serde_json::{json, Value};
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Instant;

/// A failure of a learning workflow.
#[derive(Debug, thiserror::Error)]
pub enum LearnError {
    /// The model refused something.
    #[error(transparent)]
    Model(#[from] ModelError),
    /// Saving the weights failed.
    #[error(transparent)]
    Weights(#[from] WeightsError),
}

/// The plant to babble against.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum PlantChoice {
    /// The paper's linear plant f0.
    Linear,
    /// The rotation plant of Eq. 17 with this α_max.
    Rotation {
        /// α_max.
        alpha_max: f64,
    },
}

impl PlantChoice {
    /// Parses `linear` or `rotation` (with `alpha_max` for the latter).
    pub fn parse(name: &str, alpha_max: f64) -> Result<Self, ModelError> {
        match name {
            "linear" => Ok(PlantChoice::Linear),
            "rotation" => Ok(PlantChoice::Rotation { alpha_max }),
            other => Err(ModelError::invalid(
                "plant",
                format!("{other:?} (linear or rotation)"),
            )),
        }
    }

    /// The plant.
    pub fn build(&self) -> Result<Arc<dyn Plant>, ModelError> {
        Ok(match *self {
            PlantChoice::Linear => Arc::new(LinearPlant::paper()),
            PlantChoice::Rotation { alpha_max } => Arc::new(RotationPlant::new(alpha_max)?),
        })
    }
}

/// Settings of `neuropilot learn`.
#[derive(Debug, Clone)]
pub struct LearnOptions {
    /// The plant babbled against.
    pub plant: PlantChoice,
    /// The lattice.
    pub lattice: LatticeSpec,
    /// Receptive fields.
    pub coder: CoarseCoder,
    /// Samples to learn from.
    pub samples: usize,
    /// Rule, schedule and seed (amplitude and babbling time as in [`LearnConfig`]).
    pub learn: LearnConfig,
    /// The weights file written.
    pub out: PathBuf,
    /// Save (atomically) every this many samples as well as at the end (0 = only at the end),
    /// so that an interrupted run leaves the last consistent weights.
    pub checkpoint_every: usize,
    /// Testing aid: write the final save's temporary file, then abort the process before the
    /// rename (a crash mid-save).
    pub abort_before_commit: bool,
}

/// What `neuropilot learn` reports.
#[derive(Debug, Clone, serde::Serialize)]
pub struct LearnSummary {
    /// The plant.
    pub plant: String,
    /// Neurons per axis.
    pub cells: Vec<usize>,
    /// Directed connection ids (rows of the `commands` tensor).
    pub connection_ids: usize,
    /// Control neurons (columns).
    pub controls: usize,
    /// Samples learned from.
    pub samples: u64,
    /// Wall-clock seconds of babbling (without saving).
    pub seconds: f64,
    /// Samples per second.
    pub samples_per_second: f64,
    /// Error of the learned inverse dynamics against the true plant (Fig. 8/9 measures).
    pub command_error: CommandError,
    /// The file written.
    pub out: String,
    /// Saves done (checkpoints + final).
    pub saves: usize,
}

fn relax() -> RelaxOptions {
    RelaxOptions {
        tolerance: 1e-6,
        max_iterations: 100_000,
        max_work: 0,
    }
}

/// Babbles against the model plant and saves the weights atomically (with checkpoints).
/// `progress(done)` is called every few hundred samples.
pub fn learn_to_file(
    opts: &LearnOptions,
    progress: &mut dyn FnMut(usize),
) -> Result<LearnSummary, LearnError> {
    let plant = opts.plant.build()?;
    let lattice = opts.lattice.lattice()?;
    if lattice.dim() != plant.dim() {
        return Err(ModelError::Dimension {
            what: "cells (lattice axes)".into(),
            expected: plant.dim(),
            got: lattice.dim(),
        }
        .into());
    }
    let space = FreeSpace::all(&lattice)?;
    let obstacles = Obstacles::none(&lattice);
    let mut solver = ConjugateGradient::default();
    let mut babbler = Babbler::new(&lattice, &space, &obstacles, plant.as_ref(), &mut solver)
        .coding(opts.coder)
        .relaxing(relax());
    let cfg = opts.learn;
    let mut learner = Learner::new(&lattice, plant.controls(), cfg.rule, cfg.schedule)?;
    let mut rng = Rng::new(cfg.seed);
    let chunk = if opts.checkpoint_every == 0 {
        opts.samples.max(1)
    } else {
        opts.checkpoint_every
    };
    let describe = plant.describe();
    let snapshot = |learner: &Learner| Weights {
        meta: WeightsMeta::for_learner(
            &lattice,
            &opts.coder,
            learner,
            plant.controls(),
            &describe,
            cfg.seed,
        ),
        commands: Arc::new(learner.commands(&lattice)),
        mass: Some(learner.mass().to_vec()),
    };
    let mut done = 0;
    let mut saves = 0;
    let mut seconds = 0.0;
    while done < opts.samples {
        let n = chunk.min(opts.samples - done);
        let t0 = Instant::now();
        babbler.babble(
            &mut learner,
            n,
            &cfg,
            &mut rng,
            &mut |k| progress(done + k),
            &|| false,
        )?;
        seconds += t0.elapsed().as_secs_f64();
        done += n;
        let w = snapshot(&learner);
        if done >= opts.samples && opts.abort_before_commit {
            let pending = PendingSave::write(&opts.out, &w)?;
            eprintln!(
                "aborting before renaming {} (testing aid)",
                pending.temp_path().display()
            );
            std::process::abort();
        }
        weights::save(&opts.out, &w)?;
        saves += 1;
    }
    let table = learner.commands(&lattice);
    let err = command_error(&lattice, &space, plant.as_ref(), &table);
    Ok(LearnSummary {
        plant: describe,
        cells: lattice.cells().to_vec(),
        connection_ids: lattice.connection_ids(),
        controls: plant.controls(),
        samples: learner.samples(),
        seconds,
        samples_per_second: learner.samples() as f64 / seconds.max(1e-9),
        command_error: err,
        out: opts.out.display().to_string(),
        saves,
    })
}

/// The learning-curve bench: for each α_max in {0, π/4, π/2} (the rotation plant; α_max = 0 is
/// f0), babbling speed and the command error at `checkpoints` points up to `samples`.
pub fn bench_learn(
    cells: usize,
    samples: usize,
    checkpoints: usize,
    seed: u64,
) -> Result<Value, LearnError> {
    use std::f64::consts::{FRAC_PI_2, FRAC_PI_4};
    let lattice = Lattice::unit(2, cells)?;
    let space = FreeSpace::all(&lattice)?;
    let obstacles = Obstacles::none(&lattice);
    let mut runs = vec![];
    for (label, alpha) in [("0", 0.0), ("pi/4", FRAC_PI_4), ("pi/2", FRAC_PI_2)] {
        let plant = RotationPlant::new(alpha)?;
        let mut solver = ConjugateGradient::default();
        let mut babbler =
            Babbler::new(&lattice, &space, &obstacles, &plant, &mut solver).relaxing(relax());
        let cfg = LearnConfig {
            seed,
            ..LearnConfig::default()
        };
        let mut learner = Learner::new(&lattice, plant.controls(), cfg.rule, cfg.schedule)?;
        let mut rng = Rng::new(seed);
        let chunk = samples.div_ceil(checkpoints.max(1));
        let (mut done, mut seconds, mut curve) = (0, 0.0, vec![]);
        while done < samples {
            let n = chunk.min(samples - done);
            let t0 = Instant::now();
            babbler.babble(&mut learner, n, &cfg, &mut rng, &mut |_| {}, &|| false)?;
            seconds += t0.elapsed().as_secs_f64();
            done += n;
            let e = command_error(&lattice, &space, &plant, &learner.commands(&lattice));
            curve.push(
                json!({"samples": done, "mean": e.mean, "max": e.max, "p90": e.p90,
                              "mean_angle_deg": e.mean_angle_deg}),
            );
        }
        runs.push(json!({
            "alpha_max": label,
            "alpha_max_rad": alpha,
            "samples": samples,
            "babbling_seconds": seconds,
            "samples_per_second": samples as f64 / seconds.max(1e-9),
            "curve": curve,
        }));
    }
    Ok(json!({
        "bench": "learn",
        "lattice": {"cells": [cells, cells], "lower": [0.0, 0.0], "upper": [1.0, 1.0]},
        "plant": "rotation (Eq. 17), model plant in-process",
        "rule": "regression",
        "schedule": "robbins_monro n0=0",
        "seed": seed,
        "error": "relative deviation |v_ij - g_ij| / |g_ij| over all connections (Fig. 8)",
        "runs": runs,
        "online_adaptation": adaptation_json(&AdaptOptions { seed, ..AdaptOptions::default() })?,
    }))
}

/// The online-adaptation experiment as JSON (for the bench).
pub fn adaptation_json(opts: &AdaptOptions) -> Result<Value, LearnError> {
    let t0 = Instant::now();
    let r = adapt_linear_to_rotation(opts)?;
    Ok(json!({
        "what": "learn on the linear plant f0 (constant rate), switch to the rotation plant, keep learning from the movements observed while driving between random targets",
        "cells": [opts.cells, opts.cells],
        "pre_samples": opts.pre_samples,
        "ticks": opts.ticks,
        "alpha": opts.alpha,
        "exploration": opts.exploration,
        "alpha_max": opts.alpha_max,
        "linear_error_mean": r.linear_error.mean,
        "curve": r.curve.iter().map(|(t, e)| json!({"ticks": t, "mean": e.mean, "max": e.max})).collect::<Vec<_>>(),
        "targets_reached": r.targets_reached,
        "targets_abandoned": r.targets_abandoned,
        "seconds": t0.elapsed().as_secs_f64(),
    }))
}

/// Keeps updating a [`Learner`] from movements observed while controlling, and refreshes the
/// controller's command connections from it every `refresh_every` movements (the paper's
/// connections "trained ... during control").
pub struct OnlineAdapter {
    /// The learner (use a constant-rate schedule, so that old movements are forgotten).
    pub learner: Learner,
    /// Movements between refreshes of the controller's commands.
    pub refresh_every: usize,
    flow: ExternalFlow,
    sigma: Vec<f64>,
    inter: InterneuronOutputs,
    since_refresh: usize,
}

impl OnlineAdapter {
    /// An adapter around `learner`.
    pub fn new(learner: Learner, refresh_every: usize) -> Self {
        OnlineAdapter {
            learner,
            refresh_every: refresh_every.max(1),
            flow: ExternalFlow::default(),
            sigma: vec![],
            inter: InterneuronOutputs::default(),
            since_refresh: 0,
        }
    }

    /// Learns from one observed movement; every `refresh_every` used movements, installs the
    /// learner's commands in `controller`. Returns whether the commands were refreshed.
    pub fn observe(
        &mut self,
        babbler: &mut Babbler<'_>,
        controller: &mut Controller,
        mv: &Movement,
    ) -> Result<bool, ModelError> {
        if babbler.learn_from(
            &mut self.learner,
            mv,
            &mut self.flow,
            &mut self.sigma,
            &mut self.inter,
        )? {
            self.since_refresh += 1;
        }
        if self.since_refresh >= self.refresh_every {
            self.since_refresh = 0;
            let disc = controller.discretization().clone();
            controller.set_commands(Arc::new(self.learner.commands(disc.as_ref())))?;
            return Ok(true);
        }
        Ok(false)
    }
}

/// Settings of the online-adaptation experiment.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AdaptOptions {
    /// Neurons per axis (unit square).
    pub cells: usize,
    /// Babbling samples on the linear plant before the switch.
    pub pre_samples: usize,
    /// Control ticks driven on the rotation plant after the switch.
    pub ticks: usize,
    /// Constant learning rate (both phases).
    pub alpha: f64,
    /// Exploration: uniform noise of this amplitude added to each control component.
    pub exploration: f64,
    /// Movements between refreshes of the controller's commands (and error measurements).
    pub refresh_every: usize,
    /// Ticks before a new random target is chosen when one is not reached.
    pub patience: usize,
    /// α_max of the rotation plant switched to.
    pub alpha_max: f64,
    /// Seed.
    pub seed: u64,
}

impl Default for AdaptOptions {
    fn default() -> Self {
        AdaptOptions {
            cells: 12,
            pre_samples: 2000,
            ticks: 6000,
            alpha: 0.1,
            exploration: 0.5,
            refresh_every: 250,
            patience: 400,
            alpha_max: std::f64::consts::FRAC_PI_2,
            seed: 1,
        }
    }
}

/// What the online-adaptation experiment measured.
#[derive(Debug, Clone, serde::Serialize)]
pub struct AdaptReport {
    /// Error of the commands learned on the linear plant, against the linear plant.
    pub linear_error: CommandError,
    /// (ticks driven on the rotation plant, error of the controller's commands against it); the
    /// first entry (0 ticks) is right after the switch.
    pub curve: Vec<(usize, CommandError)>,
    /// Targets reached while driving.
    pub targets_reached: usize,
    /// Targets given up on (patience exhausted, or the plant left the box).
    pub targets_abandoned: usize,
}

/// Online adaptation: learn on the linear plant f0, switch the plant to the rotation plant, and
/// keep learning from the movements observed while driving it between random targets (with
/// exploration noise on the controls); the command error against the rotation plant is measured
/// at every refresh.
pub fn adapt_linear_to_rotation(opts: &AdaptOptions) -> Result<AdaptReport, LearnError> {
    let lattice = Arc::new(Lattice::unit(2, opts.cells)?);
    let space = FreeSpace::all(lattice.as_ref())?;
    let obstacles = Obstacles::none(lattice.as_ref());
    let linear = LinearPlant::paper();
    let rotation = RotationPlant::new(opts.alpha_max)?;
    let schedule = Schedule::Constant { alpha: opts.alpha };
    let mut learner = Learner::new(
        lattice.as_ref(),
        linear.controls(),
        Rule::Regression,
        schedule,
    )?;
    let cfg = LearnConfig {
        schedule,
        seed: opts.seed,
        ..LearnConfig::default()
    };
    let mut rng = Rng::new(opts.seed);
    let mut solver = ConjugateGradient::default();
    {
        let mut b = Babbler::new(lattice.as_ref(), &space, &obstacles, &linear, &mut solver)
            .relaxing(relax());
        b.babble(
            &mut learner,
            opts.pre_samples,
            &cfg,
            &mut rng,
            &mut |_| {},
            &|| false,
        )?;
    }
    let table = Arc::new(learner.commands(lattice.as_ref()));
    let linear_error = command_error(lattice.as_ref(), &space, &linear, table.as_ref());
    let config = ControllerConfig {
        field: FieldMode::Target,
        ..ControllerConfig::default()
    };
    let mut ctl = Controller::new(lattice.clone(), obstacles.clone(), table, config)?;
    let mut b = Babbler::new(lattice.as_ref(), &space, &obstacles, &rotation, &mut solver)
        .relaxing(relax());
    let mut adapter = OnlineAdapter::new(learner, opts.refresh_every);
    let err_now = |ctl: &Controller| {
        command_error(
            lattice.as_ref(),
            &space,
            &rotation,
            ctl.commands().as_ref() as &dyn CommandConnections,
        )
    };
    let mut curve = vec![(0, err_now(&ctl))];
    let h = 1.0 / opts.cells as f64;
    let dt = 0.25 * h / ctl.speed().speed;
    let random_point = |rng: &mut Rng| [rng.range(h, 1.0 - h), rng.range(h, 1.0 - h)];
    let mut q = random_point(&mut rng).to_vec();
    let mut target = random_point(&mut rng);
    ctl.set_target(&target)?;
    let (mut reached, mut abandoned, mut on_target) = (0, 0, 0);
    let mut after = vec![0.0; 2];
    for t in 1..=opts.ticks {
        let tick = ctl.tick(&q, None)?;
        on_target += 1;
        if tick.reached || on_target > opts.patience {
            if tick.reached {
                reached += 1;
            } else {
                abandoned += 1;
            }
            target = random_point(&mut rng);
            ctl.set_target(&target)?;
            on_target = 0;
            continue;
        }
        let u: Vec<f64> = tick
            .control
            .iter()
            .map(|x| x + rng.range(-opts.exploration, opts.exploration))
            .collect();
        rk4_step(&rotation, &q, &u, dt, &mut after);
        if lattice.check_point("state", &after).is_err() {
            // left the box: restart from a random point (a real robot would be put back)
            abandoned += 1;
            q = random_point(&mut rng).to_vec();
            on_target = 0;
            continue;
        }
        let mv = Movement {
            before: q.clone(),
            control: u,
            after: after.clone(),
            dt,
        };
        if adapter.observe(&mut b, &mut ctl, &mv)? {
            curve.push((t, err_now(&ctl)));
        }
        q.copy_from_slice(&after);
    }
    Ok(AdaptReport {
        linear_error,
        curve,
        targets_reached: reached,
        targets_abandoned: abandoned,
    })
}

/// The points `(x, mean error)` of a curve in a [`bench_learn`] result, `x` read from key `x`
/// (missing numbers read as 0).
fn curve_points(curve: &Value, x: &str) -> Vec<(f64, f64)> {
    curve
        .as_array()
        .into_iter()
        .flatten()
        .map(|c| {
            (
                c[x].as_f64().unwrap_or(0.0),
                c["mean"].as_f64().unwrap_or(0.0),
            )
        })
        .collect()
}

/// Draws the learning curves of a [`bench_learn`] result (mean relative error vs samples, one
/// line per α_max, and the online-adaptation curve against ticks) into a PNG.
pub fn plot_bench(
    bench: &Value,
    path: &std::path::Path,
) -> Result<(), crate::apps::plot::PlotError> {
    let mut series: Vec<crate::apps::plot::Series> = bench["runs"]
        .as_array()
        .into_iter()
        .flatten()
        .map(|r| crate::apps::plot::Series {
            name: format!(
                "babbling, alpha_max = {}",
                r["alpha_max"].as_str().unwrap_or("?")
            ),
            points: curve_points(&r["curve"], "samples"),
            markers: false,
        })
        .collect();
    series.push(crate::apps::plot::Series {
        name: "online adaptation f0 -> pi/2 (x = ticks driven)".into(),
        points: curve_points(&bench["online_adaptation"]["curve"], "ticks"),
        markers: true,
    });
    crate::apps::plot::line_chart(
        path,
        "Learned inverse dynamics: mean relative error",
        "samples (babbling) / ticks (adaptation)",
        "mean |f u_ij - g_ij| / |g_ij|",
        &series,
    )
}
