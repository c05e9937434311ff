//! The experiments of Sec. 4, figure by figure: `neuropilot reproduce --out DIR`.
//!
//! State space the unit square, the paper's redundant plants (f0, and Eq. 17 with α_max = π/2),
//! a lattice of `cells × cells` discretizing neurons. What each figure is made of:
//!
//! - **fig2**: the external flow `I = s/s − t/t` with the plant in the upper-right and the target in
//!   the lower-left corner neuron (our sign: source at the plant, see `model::field`; the paper's
//!   Fig. 2 shows the opposite sign, the same machine).
//! - **fig3**: its relaxed equilibrium.
//! - **fig4**: the plant's speed vector `g(q) + f(q) u(q)` (u as the controller applies it) at a
//!   15 × 15 grid of points at least two lattice spacings from the border, target at the lower-left
//!   corner neuron: linear/nonlinear × prewired/learned. Angles are against the straight direction to
//!   the target; `*_vs_prewired_deg` is the mean angle between learned and prewired speed vectors.
//! - **fig5/fig6**: the learned controller on the nonlinear plant from the upper-right to the
//!   lower-left corner: distance to go, speed and its components; the control neurons' outputs.
//! - **fig7**: the speed `f(c_i) u_ij` each learned command produces, drawn from the interneuron.
//! - **fig8**: error of the learned inverse dynamics over babbling samples for several α_max. The
//!   error is the paper's "maximum deviation": `max_ij |f(c_i) u_ij − g_ij| / |g_ij|` over all
//!   connections between active neurons; the CSV also has the mean and the 90th percentile.
//! - **fig9**: the mean of that deviation after identical training (same seed, same sample count)
//!   against α_max, with a least-squares line and its R².
//! - **completeness**: seeded random box-obstacle maps on which a path exists; the nonlinear plant
//!   with prewired and with learned commands must reach the target without entering an obstacle.

use crate::apps::plot::{self, Heat, Panel, Series};
use crate::formats::table::Table;
use crate::formats::weights::rule_name;
use crate::model::closed_loop::{
    dist, drive, Controller, ControllerConfig, DriveOptions, FieldMode, Outcome, Trajectory,
};
use crate::model::coding::CoarseCoder;
use crate::model::control::{CommandConnections, CommandTable, PrewiredCommands};
use crate::model::field::{equilibrium, full_field, ExternalFlow};
use crate::model::freespace::FreeSpace;
use crate::model::grid::{Discretization, Lattice};
use crate::model::learning::{
    command_error, Babbler, CommandError, LearnConfig, Learner, Rule, Schedule,
};
use crate::model::obstacles::{Obstacle, Obstacles};
use crate::model::plant::{LinearPlant, Plant, RotationPlant};
use crate::model::preset::Preset;
use crate::model::relax::{ConjugateGradient, RelaxOptions};
use crate::model::rng::Rng;
use crate::model::ModelError;
use indicatif::{ProgressBar, ProgressStyle};
use nalgebra::DMatrix;
use serde_json::{json, Value};
use std::f64::consts::PI;
use std::path::Path;
use std::sync::Arc;

/// Sizes and seeds of a reproduction run.
#[derive(Debug, Clone)]
pub struct ReproduceConfig {
    /// Seed of every random choice.
    pub seed: u64,
    /// Discretizing neurons per axis.
    pub cells: usize,
    /// Babbling samples for the learned controllers (and the length of the Fig. 8 curves).
    pub samples: usize,
    /// Checkpoints along the Fig. 8 curves.
    pub checkpoints: usize,
    /// α_max values of Fig. 8.
    pub fig8_alphas: Vec<f64>,
    /// α_max values of Fig. 9.
    pub fig9_alphas: Vec<f64>,
    /// Babbling samples per α_max in Fig. 9.
    pub fig9_samples: usize,
    /// Random maps in the completeness trial.
    pub trials: usize,
    /// Checkpoints (samples) of the Hebbian learning curve.
    pub hebbian_checkpoints: Vec<usize>,
    /// The smaller of the two constant rates (a factor 2 apart) whose noise floors are compared.
    pub noise_rate: f64,
}

impl ReproduceConfig {
    /// The full run (a few minutes on 2 cores in a release build).
    pub fn full(seed: u64) -> Self {
        ReproduceConfig {
            seed,
            cells: 20,
            samples: 20_000,
            checkpoints: 20,
            fig8_alphas: vec![0.0, PI / 8.0, PI / 4.0, 3.0 * PI / 8.0, PI / 2.0],
            fig9_alphas: (0..=8).map(|k| k as f64 * PI / 8.0).collect(),
            fig9_samples: 10_000,
            trials: 20,
            hebbian_checkpoints: vec![500, 2_000, 5_000, 20_000],
            noise_rate: 0.02,
        }
    }

    /// A quick run for tests: coarser lattice, fewer samples, the same figures.
    pub fn quick(seed: u64) -> Self {
        ReproduceConfig {
            seed,
            cells: 12,
            samples: 3_000,
            checkpoints: 6,
            fig8_alphas: vec![0.0, PI / 4.0, PI / 2.0],
            fig9_alphas: vec![0.0, PI / 4.0, PI / 2.0, 3.0 * PI / 4.0],
            fig9_samples: 1_500,
            trials: 4,
            hebbian_checkpoints: vec![300, 1_000, 3_000],
            noise_rate: 0.02,
        }
    }
}

/// A failure of the reproduction: the model's, or writing the outputs.
#[derive(Debug, thiserror::Error)]
pub enum ReproduceError {
    /// The model refused something.
    #[error(transparent)]
    Model(#[from] ModelError),
    /// A picture could not be drawn.
    #[error(transparent)]
    Plot(#[from] plot::PlotError),
    /// A file could not be written.
    #[error("writing {path}: {why}")]
    Io {
        /// The file.
        path: String,
        /// Why.
        why: String,
    },
}

fn write(path: &Path, text: &str) -> Result<(), ReproduceError> {
    std::fs::write(path, text).map_err(|e| ReproduceError::Io {
        path: path.display().to_string(),
        why: e.to_string(),
    })
}

fn relax_opts() -> RelaxOptions {
    RelaxOptions {
        tolerance: 1e-8,
        max_iterations: 100_000,
        max_work: 0,
    }
}

/// A learning curve: (samples, error) at each checkpoint.
type Curve = Vec<(usize, CommandError)>;

/// `k` checkpoints evenly spread over `samples`.
fn even(samples: usize, k: usize) -> Vec<usize> {
    let chunk = samples.div_ceil(k.max(1)).max(1);
    (1..)
        .map(|i| (i * chunk).min(samples))
        .take_while(|&n| n < samples)
        .chain([samples])
        .collect()
}

/// Called with the samples so far and the learner at each checkpoint of a training run.
type Checkpoint<'a> = &'a mut dyn FnMut(usize, &Learner);

/// What every training run of the figures shares: the lattice and free space it babbles on and
/// the progress bar it advances.
#[derive(Clone, Copy)]
struct Training<'a> {
    lattice: &'a Lattice,
    space: &'a FreeSpace,
    bar: &'a ProgressBar,
}

impl Training<'_> {
    /// A learner trained on `plant` for `samples`, with its error at each of `checkpoints`
    /// (sample counts) and at the end; `seen(samples, learner)` is called at every checkpoint.
    fn train(
        self,
        plant: &dyn Plant,
        samples: usize,
        checkpoints: &[usize],
        cfg: LearnConfig,
        mut seen: Option<Checkpoint<'_>>,
    ) -> Result<(Learner, Curve), ModelError> {
        let Training {
            lattice,
            space,
            bar,
        } = self;
        let obstacles = Obstacles::none(lattice);
        let mut solver = ConjugateGradient::default();
        let mut babbler =
            Babbler::new(lattice, space, &obstacles, plant, &mut solver).relaxing(RelaxOptions {
                tolerance: 1e-6,
                max_iterations: 100_000,
                max_work: 0,
            });
        let mut learner = Learner::new(lattice, plant.controls(), cfg.rule, cfg.schedule)?;
        let mut rng = Rng::new(cfg.seed);
        let mut curve = Vec::new();
        let mut stops: Vec<usize> = checkpoints
            .iter()
            .copied()
            .filter(|&c| c > 0 && c < samples)
            .chain([samples])
            .collect();
        stops.sort_unstable();
        stops.dedup();
        let mut done = 0;
        for stop in stops {
            let n = stop - done;
            let mut last = 0;
            let mut progress = |k| {
                bar.inc((k - last) as u64);
                last = k;
            };
            babbler.babble(&mut learner, n, &cfg, &mut rng, &mut progress, &|| false)?;
            done += n;
            let table = learner.commands(lattice);
            curve.push((done, command_error(lattice, space, plant, &table)));
            if let Some(seen) = seen.as_mut() {
                seen(done, &learner);
            }
        }
        Ok((learner, curve))
    }
}

/// A controller of `preset` following `field` (Figs. 4–6 show the paper's dipole field under
/// both presets; the completeness trials drive the preset's default field).
fn controller(
    lattice: &Lattice,
    obstacles: Vec<Obstacle>,
    commands: Arc<dyn CommandConnections>,
    preset: Preset,
    field: FieldMode,
) -> Result<Controller, ModelError> {
    let obs = Obstacles::new(lattice.lower(), lattice.upper(), obstacles)?;
    let config = ControllerConfig {
        relax: relax_opts(),
        field,
        ..preset.controller_config()
    };
    Controller::new(Arc::new(lattice.clone()), obs, commands, config)
}

/// Angle in degrees between two 2-vectors (0 when either is zero).
fn angle(a: &[f64], b: &[f64]) -> f64 {
    let (na, nb) = (
        (a[0] * a[0] + a[1] * a[1]).sqrt(),
        (b[0] * b[0] + b[1] * b[1]).sqrt(),
    );
    if na == 0.0 || nb == 0.0 {
        return 180.0;
    }
    ((a[0] * b[0] + a[1] * b[1]) / (na * nb))
        .clamp(-1.0, 1.0)
        .acos()
        .to_degrees()
}

fn mean(v: &[f64]) -> f64 {
    if v.is_empty() {
        0.0
    } else {
        v.iter().sum::<f64>() / v.len() as f64
    }
}

fn percentile(v: &[f64], p: f64) -> f64 {
    if v.is_empty() {
        return 0.0;
    }
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    s[((s.len() - 1) as f64 * p).round() as usize]
}

/// Least squares `y = a + b x`; returns (a, b, R²).
pub fn linear_fit(x: &[f64], y: &[f64]) -> (f64, f64, f64) {
    let (mx, my) = (mean(x), mean(y));
    let sxy: f64 = x.iter().zip(y).map(|(a, b)| (a - mx) * (b - my)).sum();
    let sxx: f64 = x.iter().map(|a| (a - mx).powi(2)).sum();
    let syy: f64 = y.iter().map(|b| (b - my).powi(2)).sum();
    let b = if sxx > 0.0 { sxy / sxx } else { 0.0 };
    let a = my - b * mx;
    let r2 = if syy > 0.0 && sxx > 0.0 {
        sxy * sxy / (sxx * syy)
    } else {
        0.0
    };
    (a, b, r2)
}

/// The speed-vector field of Fig. 4 for one controller: (point, velocity) at the sample points.
fn speed_field(
    ctl: &mut Controller,
    plant: &dyn Plant,
    points: &[[f64; 2]],
    target: &[f64; 2],
) -> Result<Vec<[f64; 2]>, ModelError> {
    ctl.set_target(target)?;
    let mut v = [0.0; 2];
    points
        .iter()
        .map(|q| {
            let tick = ctl.tick(q, None)?;
            plant.velocity(q, &tick.control, &mut v);
            Ok(v)
        })
        .collect()
}

/// Runs every experiment into `out` and returns the summary (also written as `summary.json`):
/// the engineered preset's figures in `out` and at the summary's top level, the paper preset's
/// in `out/paper` and under `paper`, the learning rules side by side, and the Hebbian rule's
/// learning curve and noise floor.
pub fn run(out: &Path, cfg: &ReproduceConfig, progress: bool) -> Result<Value, ReproduceError> {
    let total = 2
        * (cfg.samples * cfg.fig8_alphas.len() + cfg.fig9_samples * cfg.fig9_alphas.len())
        + cfg.fig9_samples * RULES.len()
        + 4 * cfg.samples;
    let bar = if progress {
        let b = ProgressBar::new(total as u64);
        b.set_style(
            ProgressStyle::with_template("{msg:>14} [{bar:40}] {pos}/{len} samples ({eta})")
                .expect("static template")
                .progress_chars("=> "),
        );
        b
    } else {
        ProgressBar::hidden()
    };
    let lattice = Lattice::unit(2, cfg.cells)?;
    let space = FreeSpace::all(&lattice)?;
    let training = Training {
        lattice: &lattice,
        space: &space,
        bar: &bar,
    };
    let nonlinear = RotationPlant::new(PI / 2.0)?;
    bar.set_message("learning rules");
    let rule_errors = parallel_map(&RULES, |(_, rule, schedule)| {
        let c = LearnConfig {
            rule: *rule,
            schedule: *schedule,
            seed: cfg.seed,
            ..LearnConfig::default()
        };
        let (_, curve) = training.train(&nonlinear, cfg.fig9_samples, &[], c, None)?;
        Ok(curve.last().map(|x| x.1).unwrap_or_default())
    })?;
    let rules: serde_json::Map<String, Value> = RULES
        .iter()
        .zip(&rule_errors)
        .map(|((name, _, _), e)| (name.to_string(), json!(e)))
        .collect();
    let hebbian = hebbian_figures(training, &nonlinear, cfg)?;
    let mut summary = experiments(out, cfg, Preset::Engineered, &bar)?;
    let mut paper = experiments(&out.join("paper"), cfg, Preset::Paper, &bar)?;
    bar.finish_and_clear();
    for s in [&mut summary, &mut paper] {
        s["learning_rules"] = Value::Object(rules.clone());
        s["fig8"]["hebbian_curve"] = hebbian["curve"].clone();
        s["fig8"]["hebbian_noise_floor"] = hebbian["noise_floor"].clone();
    }
    summary["paper"] = paper;
    write(
        &out.join("summary.json"),
        &serde_json::to_string_pretty(&summary).expect("json values serialise"),
    )?;
    Ok(summary)
}

/// The Robbins–Monro schedule without a prior weight: the exact running average.
const AVERAGE: Schedule = Schedule::RobbinsMonro { n0: 0.0 };

/// The constant schedule at rate `alpha`.
const fn constant(alpha: f64) -> Schedule {
    Schedule::Constant { alpha }
}

/// The learning rules compared on identical samples of the nonlinear plant.
const RULES: [(&str, Rule, Schedule); 7] = [
    ("hebbian_robbins_monro", Rule::Hebbian, AVERAGE),
    ("hebbian_constant_0.02", Rule::Hebbian, constant(0.02)),
    ("printed_constant_0.01", Rule::Printed, constant(0.01)),
    ("gated_constant_0.05", Rule::Gated, constant(0.05)),
    ("gated_robbins_monro", Rule::Gated, AVERAGE),
    ("regression_constant_0.01", Rule::Regression, constant(0.01)),
    ("regression_robbins_monro", Rule::Regression, AVERAGE),
];

/// One preset's figures into `out`; the summary's keys.
fn experiments(
    out: &Path,
    cfg: &ReproduceConfig,
    preset: Preset,
    bar: &ProgressBar,
) -> Result<Value, ReproduceError> {
    std::fs::create_dir_all(out).map_err(|e| ReproduceError::Io {
        path: out.display().to_string(),
        why: e.to_string(),
    })?;
    let k = cfg.cells;
    let lattice = Lattice::unit(2, k)?;
    let h = 1.0 / k as f64;
    let space = FreeSpace::all(&lattice)?;
    let training = Training {
        lattice: &lattice,
        space: &space,
        bar,
    };
    let linear: Arc<dyn Plant> = Arc::new(LinearPlant::paper());
    let nonlinear: Arc<dyn Plant> = Arc::new(RotationPlant::new(PI / 2.0)?);
    let corner_hi = [1.0 - h / 2.0, 1.0 - h / 2.0];
    let corner_lo = [h / 2.0, h / 2.0];

    // --- learning: Fig. 8 curves (α = 0 is f0 itself: the linear plant) and Fig. 9 -------------
    bar.set_message(format!("{} babbling", preset.name()));
    let learn = preset.learn_config(cfg.seed);
    let fig8: Vec<(f64, Learner, Curve)> = parallel_map(&cfg.fig8_alphas, |&a| {
        let plant: Box<dyn Plant> = if a == 0.0 {
            Box::new(LinearPlant::paper())
        } else {
            Box::new(RotationPlant::new(a)?)
        };
        let checkpoints = even(cfg.samples, cfg.checkpoints);
        let (l, c) = training.train(plant.as_ref(), cfg.samples, &checkpoints, learn, None)?;
        Ok((a, l, c))
    })?;
    let fig9: Vec<(f64, CommandError)> = parallel_map(&cfg.fig9_alphas, |&a| {
        let plant = RotationPlant::new(a)?;
        let (_, c) = training.train(&plant, cfg.fig9_samples, &[], learn, None)?;
        Ok((a, c.last().map(|x| x.1).unwrap_or_default()))
    })?;
    let learned_of = |alpha: f64| -> Result<CommandTable, ModelError> {
        fig8.iter()
            .find(|(a, _, _)| (*a - alpha).abs() < 1e-12)
            .map(|(_, l, _)| l.commands(&lattice))
            .ok_or_else(|| ModelError::invalid("fig8_alphas", format!("must include {alpha}")))
    };
    let linear_learned: Arc<dyn CommandConnections> = Arc::new(learned_of(0.0)?);
    let nonlinear_learned: Arc<dyn CommandConnections> = Arc::new(learned_of(PI / 2.0)?);
    bar.set_message(format!("{} figures", preset.name()));

    // --- Fig. 2 and 3: external flow and equilibrium -------------------------------------------
    let coder = CoarseCoder::default();
    let flow = ExternalFlow::build(&lattice, &space, &coder, &corner_hi, &corner_lo)?;
    let mut sigma = Vec::new();
    let stats = equilibrium(
        &mut ConjugateGradient::default(),
        &space,
        &flow,
        &mut sigma,
        &relax_opts(),
    )?;
    let ext = full_field(&space, &flow.rhs);
    let field = full_field(&space, &sigma);
    let mut csv2 = Table::new(&[
        "x",
        "y",
        "start_activity",
        "target_activity",
        "external_flow",
    ]);
    let mut start_full = vec![0.0; lattice.len()];
    let mut target_full = vec![0.0; lattice.len()];
    for (a, s) in flow.start.slots.iter().zip(&flow.start.activity) {
        start_full[space.neuron(*a as usize)] = *s;
    }
    for (a, s) in flow.target.slots.iter().zip(&flow.target.activity) {
        target_full[space.neuron(*a as usize)] = *s;
    }
    let mut csv3 = Table::new(&["x", "y", "equilibrium"]);
    for i in 0..lattice.len() {
        let c = lattice.centre_vec(i);
        csv2.row(&[&c[0], &c[1], &start_full[i], &target_full[i], &ext[i]]);
        csv3.row(&[&c[0], &c[1], &field[i]]);
    }
    write(&out.join("fig2.csv"), &csv2.into_text())?;
    write(&out.join("fig3.csv"), &csv3.into_text())?;
    let unit_panel = |title: &str| Panel {
        title: title.to_string(),
        lower: [0.0, 0.0],
        upper: [1.0, 1.0],
        ..Panel::default()
    };
    plot::panels(
        &out.join("fig2.png"),
        "Fig. 2: external flow I = s_i/s - t_i/t (source at the plant, sink at the target)",
        1,
        1,
        640,
        &[Panel {
            heat: Some(Heat {
                cells: [k, k],
                values: ext.clone(),
            }),
            points: vec![(corner_hi, "plant".into()), (corner_lo, "target".into())],
            ..unit_panel("external flow")
        }],
    )?;
    plot::panels(
        &out.join("fig3.png"),
        &format!(
            "Fig. 3: relaxed equilibrium ({} iterations, residual {:.1e})",
            stats.iterations, stats.residual
        ),
        1,
        1,
        640,
        &[Panel {
            heat: Some(Heat {
                cells: [k, k],
                values: field,
            }),
            points: vec![(corner_hi, "plant".into()), (corner_lo, "target".into())],
            ..unit_panel("equilibrium activity")
        }],
    )?;

    // --- Fig. 4: speed-vector fields ------------------------------------------------------------
    let m = 15;
    let points: Vec<[f64; 2]> = (0..m * m)
        .map(|p| {
            let lo = 2.0 * h;
            let step = (1.0 - 4.0 * h) / (m - 1) as f64;
            [lo + (p % m) as f64 * step, lo + (p / m) as f64 * step]
        })
        .collect();
    let prewired_lin: Arc<dyn CommandConnections> = Arc::new(PrewiredCommands::new(linear.clone()));
    let prewired_non: Arc<dyn CommandConnections> =
        Arc::new(PrewiredCommands::new(nonlinear.clone()));
    type Case<'a> = (&'a str, &'a Arc<dyn Plant>, &'a Arc<dyn CommandConnections>);
    let cases: [Case; 4] = [
        ("linear_prewired", &linear, &prewired_lin),
        ("linear_learned", &linear, &linear_learned),
        ("nonlinear_prewired", &nonlinear, &prewired_non),
        ("nonlinear_learned", &nonlinear, &nonlinear_learned),
    ];
    // the whole square, border band included (the paper discusses the border), but for the
    // points within a spacing of the target, where the direction to it is not defined
    let whole: Vec<[f64; 2]> = (0..m * m)
        .map(|p| {
            let step = (1.0 - h) / (m - 1) as f64;
            [
                h / 2.0 + (p % m) as f64 * step,
                h / 2.0 + (p / m) as f64 * step,
            ]
        })
        .filter(|q| dist(q, &corner_lo) > h)
        .collect();
    // the angle of each point's speed to the direction from it to the target
    let angles_to_target = |points: &[[f64; 2]], v: &[[f64; 2]]| -> Vec<f64> {
        let to_target = |q: &[f64; 2]| [corner_lo[0] - q[0], corner_lo[1] - q[1]];
        points
            .iter()
            .zip(v)
            .map(|(q, v)| angle(v, &to_target(q)))
            .collect()
    };
    let mut fields = Vec::new();
    let mut csv4 = Table::new(&["case", "x", "y", "vx", "vy", "angle_to_target_deg"]);
    let mut fig4 = serde_json::Map::new();
    for (name, plant, cmds) in cases {
        let mut ctl = controller(&lattice, vec![], cmds.clone(), preset, FieldMode::Dipole)?;
        let v = speed_field(&mut ctl, plant.as_ref(), &points, &corner_lo)?;
        let angles = angles_to_target(&points, &v);
        let vw = speed_field(&mut ctl, plant.as_ref(), &whole, &corner_lo)?;
        let whole_angles = angles_to_target(&whole, &vw);
        for ((q, v), a) in points.iter().zip(&v).zip(&angles) {
            csv4.row(&[&name, &q[0], &q[1], &v[0], &v[1], &a]);
        }
        fig4.insert(
            name.to_string(),
            json!({"mean_angle_deg": mean(&angles), "p90_angle_deg": percentile(&angles, 0.9),
                   "max_angle_deg": percentile(&angles, 1.0), "points": points.len(),
                   "whole_square_mean_angle_deg": mean(&whole_angles),
                   "whole_square_p90_angle_deg": percentile(&whole_angles, 0.9),
                   "whole_square_points": whole.len()}),
        );
        fields.push((name, v));
    }
    let vs = |a: usize, b: usize| {
        let d: Vec<f64> = fields[a]
            .1
            .iter()
            .zip(&fields[b].1)
            .map(|(x, y)| angle(x, y))
            .collect();
        mean(&d)
    };
    fig4.insert("linear_learned_vs_prewired_deg".into(), json!(vs(1, 0)));
    fig4.insert("nonlinear_learned_vs_prewired_deg".into(), json!(vs(3, 2)));
    write(&out.join("fig4.csv"), &csv4.into_text())?;
    let arrow_scale = 0.8 * (1.0 - 4.0 * h) / (m - 1) as f64;
    let fig4_panels: Vec<Panel> = fields
        .iter()
        .map(|(name, v)| {
            // one scale for all arrows of a panel: the longest is a grid step, the others keep
            // their lengths (a slow-down shows)
            let top = v
                .iter()
                .map(|v| (v[0] * v[0] + v[1] * v[1]).sqrt())
                .fold(1e-300, f64::max);
            let arrows = points
                .iter()
                .zip(v)
                .map(|(q, v)| (*q, [v[0] / top * arrow_scale, v[1] / top * arrow_scale]))
                .collect();
            Panel {
                arrows,
                points: vec![(corner_lo, "target".into())],
                ..unit_panel(&name.replace('_', " "))
            }
        })
        .collect();
    plot::panels(
        &out.join("fig4.png"),
        "Fig. 4: speed-vector fields, target at the lower-left corner",
        2,
        2,
        520,
        &[
            fig4_panels[0].clone(),
            fig4_panels[1].clone(),
            fig4_panels[2].clone(),
            fig4_panels[3].clone(),
        ],
    )?;

    // --- Fig. 5 and 6: the learned controller on the nonlinear plant, corner to corner ----------
    let mut ctl = controller(
        &lattice,
        vec![],
        nonlinear_learned.clone(),
        preset,
        FieldMode::Dipole,
    )?;
    let traj = drive(
        &mut ctl,
        nonlinear.as_ref(),
        &corner_hi,
        &corner_lo,
        &DriveOptions::default(),
    )?;
    let (csv5, csv6, fig5) = trajectory_figures(&traj, nonlinear.as_ref(), &corner_hi, &corner_lo);
    write(&out.join("fig5.csv"), &csv5)?;
    write(&out.join("fig6.csv"), &csv6)?;
    let tcol: Vec<f64> = traj.times.clone();
    let mut speed = Vec::new();
    let mut vx = Vec::new();
    let mut vy = Vec::new();
    let mut vel = [0.0; 2];
    for (q, u) in traj.states.iter().zip(&traj.controls) {
        nonlinear.velocity(q, u, &mut vel);
        speed.push(((vel[0] * vel[0] + vel[1] * vel[1]).sqrt(), vel));
        vx.push(vel[0]);
        vy.push(vel[1]);
    }
    let dist_series: Vec<(f64, f64)> = traj
        .states
        .iter()
        .zip(&tcol)
        .map(|(q, t)| (*t, 10.0 * dist(q, &corner_lo)))
        .collect();
    plot::line_chart(
        &out.join("fig5.png"),
        "Fig. 5: distance to go (x10) and speed vector, learned controller, nonlinear plant",
        "time (s)",
        "value",
        &[
            Series {
                name: "distance to go x10".into(),
                points: dist_series,
                markers: false,
            },
            Series {
                name: "speed".into(),
                points: tcol.iter().zip(&speed).map(|(t, s)| (*t, s.0)).collect(),
                markers: false,
            },
            Series {
                name: "v1".into(),
                points: tcol.iter().cloned().zip(vx).collect(),
                markers: false,
            },
            Series {
                name: "v2".into(),
                points: tcol.iter().cloned().zip(vy).collect(),
                markers: false,
            },
        ],
    )?;
    let controls_series: Vec<Series> = (0..4)
        .map(|c| Series {
            name: format!("control neuron {}", c + 1),
            points: tcol
                .iter()
                .zip(&traj.controls)
                .map(|(t, u)| (*t, u[c]))
                .collect(),
            markers: false,
        })
        .collect();
    plot::line_chart(
        &out.join("fig6.png"),
        "Fig. 6: control neuron outputs, learned controller, nonlinear plant",
        "time (s)",
        "control",
        &controls_series,
    )?;

    // --- Fig. 7: speed vectors of individual learned commands -----------------------------------
    let mut csv7 = Table::new(&["plant", "from_x", "from_y", "to_x", "to_y", "vx", "vy"]);
    let mut fig7_panels = Vec::new();
    for (name, plant, cmds) in [
        ("linear", &linear, &linear_learned),
        ("nonlinear", &nonlinear, &nonlinear_learned),
    ] {
        let mut arrows = Vec::new();
        let mut f = DMatrix::zeros(2, 4);
        let mut u = vec![0.0; 4];
        for i in 0..lattice.len() {
            let ci = lattice.centre_vec(i);
            plant.gain(&ci, &mut f);
            lattice.for_each_connection(i, &mut |j, id| {
                let cj = lattice.centre_vec(j);
                cmds.command(&lattice, i, j, id, &mut u);
                let v = [
                    (0..4).map(|c| f[(0, c)] * u[c]).sum::<f64>(),
                    (0..4).map(|c| f[(1, c)] * u[c]).sum::<f64>(),
                ];
                csv7.row(&[&name, &ci[0], &ci[1], &cj[0], &cj[1], &v[0], &v[1]]);
                // drawn from a point a quarter of the way along the connection, at 40% length
                let from = [
                    ci[0] + 0.25 * (cj[0] - ci[0]),
                    ci[1] + 0.25 * (cj[1] - ci[1]),
                ];
                arrows.push((from, [0.4 * v[0], 0.4 * v[1]]));
            });
        }
        fig7_panels.push(Panel {
            arrows,
            ..unit_panel(&format!("learned {name}"))
        });
    }
    write(&out.join("fig7.csv"), &csv7.into_text())?;
    plot::panels(
        &out.join("fig7.png"),
        "Fig. 7: speed vectors f(c_i) u_ij of learned command connections (ideal: along the connection)",
        1,
        2,
        640,
        &fig7_panels,
    )?;

    // --- Fig. 8 and 9 ---------------------------------------------------------------------------
    let mut csv8 = Table::new(&[
        "alpha_max",
        "samples",
        "max_error",
        "mean_error",
        "p90_error",
        "mean_angle_deg",
    ]);
    let mut series8 = Vec::new();
    for (a, _, curve) in &fig8 {
        for (s, e) in curve {
            csv8.row(&[&a, &s, &e.max, &e.mean, &e.p90, &e.mean_angle_deg]);
        }
        series8.push(Series {
            name: format!("alpha_max = {:.3}", a),
            points: curve.iter().map(|(s, e)| (*s as f64, e.max)).collect(),
            markers: false,
        });
    }
    write(&out.join("fig8.csv"), &csv8.into_text())?;
    plot::line_chart(
        &out.join("fig8.png"),
        "Fig. 8: learning curves, max |f u_ij - g_ij| / |g_ij|",
        "babbling samples",
        "max relative deviation",
        &series8,
    )?;
    let xs: Vec<f64> = fig9.iter().map(|x| x.0).collect();
    let ys: Vec<f64> = fig9.iter().map(|x| x.1.mean).collect();
    let (fa, fb, r2) = linear_fit(&xs, &ys);
    let mut csv9 = Table::new(&[
        "alpha_max",
        "mean_error",
        "max_error",
        "p90_error",
        "mean_angle_deg",
    ]);
    for (a, e) in &fig9 {
        csv9.row(&[&a, &e.mean, &e.max, &e.p90, &e.mean_angle_deg]);
    }
    write(&out.join("fig9.csv"), &csv9.into_text())?;
    plot::line_chart(
        &out.join("fig9.png"),
        &format!("Fig. 9: mean error after identical training vs alpha_max (fit R^2 = {r2:.3})"),
        "alpha_max (rad)",
        "mean relative deviation",
        &[
            Series {
                name: "measured".into(),
                points: xs.iter().cloned().zip(ys.iter().cloned()).collect(),
                markers: true,
            },
            Series {
                name: format!("fit {fa:.4} + {fb:.4} alpha"),
                points: xs.iter().map(|x| (*x, fa + fb * x)).collect(),
                markers: false,
            },
        ],
    )?;

    // --- completeness on random obstacle maps ---------------------------------------------------
    bar.set_message(format!("{} completeness", preset.name()));
    let (comp_pre, comp_paths) =
        completeness(&lattice, cfg, nonlinear.as_ref(), &prewired_non, preset)?;
    let (comp_learned, learned_paths) = completeness(
        &lattice,
        cfg,
        nonlinear.as_ref(),
        &nonlinear_learned,
        preset,
    )?;
    for (file, what, paths) in [
        ("completeness.png", "prewired", comp_paths),
        ("completeness_learned.png", "learned", learned_paths),
    ] {
        plot::panels(
            &out.join(file),
            &format!(
                "Completeness: random maps, nonlinear plant, {what} commands (failures first)"
            ),
            2,
            2,
            420,
            &failures_first(paths, 4),
        )?;
    }
    let fig8_json = json!({
        "alpha_max": cfg.fig8_alphas,
        "final_error": fig8.iter().map(|(_, _, c)| c.last().map_or(0.0, |x| x.1.max)).collect::<Vec<_>>(),
        "final_mean_error": fig8.iter().map(|(_, _, c)| c.last().map_or(0.0, |x| x.1.mean)).collect::<Vec<_>>(),
        "samples": cfg.samples,
        "error_definition": "max over connections of |f(c_i) u_ij - g_ij| / |g_ij|",
    });
    let summary = json!({
        "fig4": Value::Object(fig4),
        "fig5": fig5,
        "fig8": fig8_json,
        "fig9": {"alpha_max": xs, "error": ys, "linear_fit_r2": r2, "fit_intercept": fa, "fit_slope": fb,
                 "samples": cfg.fig9_samples, "error_definition": "mean over connections of |f(c_i) u_ij - g_ij| / |g_ij|"},
        "completeness": comp_pre,
        "completeness_learned": comp_learned,
        "config": {"cells": k, "samples": cfg.samples, "seed": cfg.seed, "receptive_field_width": coder.width(),
                   "preset": preset.name(), "rule": rule_name(learn.rule), "schedule": "robbins_monro",
                   "wall_guard": preset.wall_guard(), "clearance": preset.default_clearance()},
    });
    Ok(summary)
}

/// The Hebbian rule of the paper preset on the nonlinear plant: its learning curve (direction,
/// the length of the commands as used and as the rule holds them) and the noise floor of two
/// constant rates a factor 2 apart, against g_ij and against the Robbins–Monro average of the
/// same samples (which takes the bias both share out of the comparison).
fn hebbian_figures(
    training: Training<'_>,
    plant: &dyn Plant,
    cfg: &ReproduceConfig,
) -> Result<Value, ModelError> {
    let Training {
        lattice,
        space,
        bar,
    } = training;
    bar.set_message("hebbian");
    let paper = Preset::Paper.learn_config(cfg.seed);
    let mut raw_scale = Vec::new();
    let mut scale_of = |_, l: &Learner| {
        let raw = l.raw_commands(lattice);
        raw_scale.push(command_error(lattice, space, plant, &raw).median_scale);
    };
    let checkpoints = &cfg.hebbian_checkpoints;
    let (average, curve) =
        training.train(plant, cfg.samples, checkpoints, paper, Some(&mut scale_of))?;
    let reference = average.commands(lattice);
    let rates = [cfg.noise_rate, 2.0 * cfg.noise_rate];
    let floors = parallel_map(&rates, |&alpha| {
        let c = LearnConfig {
            schedule: Schedule::Constant { alpha },
            ..paper
        };
        let (l, curve) = training.train(plant, cfg.samples, &[], c, None)?;
        let e = curve.last().map(|x| x.1).unwrap_or_default();
        let vs = mean_speed_angle(lattice, space, plant, &l.commands(lattice), &reference);
        Ok((e.mean_angle_deg, vs))
    })?;
    Ok(json!({
        "curve": {
            "samples": curve.iter().map(|c| c.0).collect::<Vec<_>>(),
            "mean_angle_deg": curve.iter().map(|c| c.1.mean_angle_deg).collect::<Vec<_>>(),
            "scale": curve.iter().map(|c| c.1.median_scale).collect::<Vec<_>>(),
            "raw_scale": raw_scale,
            "mean_error": curve.iter().map(|c| c.1.mean).collect::<Vec<_>>(),
            "max_error": curve.iter().map(|c| c.1.max).collect::<Vec<_>>(),
            "alpha_max": PI / 2.0,
            "schedule": "robbins_monro per interneuron",
        },
        "noise_floor": {
            "alpha": rates,
            "samples": cfg.samples,
            "mean_angle_deg": floors.iter().map(|f| f.0).collect::<Vec<_>>(),
            "ratio": floors[1].0 / floors[0].0,
            "vs_average_deg": floors.iter().map(|f| f.1).collect::<Vec<_>>(),
            "vs_average_ratio": floors[1].1 / floors[0].1,
            "sqrt_2": std::f64::consts::SQRT_2,
        },
    }))
}

/// Mean angle (degrees) between the speeds `f(c_i) u_ij` of two command tables, over the
/// connections of `space`.
fn mean_speed_angle(
    lattice: &Lattice,
    space: &FreeSpace,
    plant: &dyn Plant,
    a: &dyn CommandConnections,
    b: &dyn CommandConnections,
) -> f64 {
    let m = plant.controls();
    let mut f = DMatrix::zeros(2, m);
    let (mut ua, mut ub) = (vec![0.0; m], vec![0.0; m]);
    let mut angles = Vec::new();
    for s in 0..space.len() {
        let i = space.neuron(s);
        plant.gain(&lattice.centre_vec(i), &mut f);
        lattice.for_each_connection(i, &mut |j, id| {
            if space.slot(j).is_none() {
                return;
            }
            a.command(lattice, i, j, id, &mut ua);
            b.command(lattice, i, j, id, &mut ub);
            let speed = |u: &[f64]| {
                [
                    (0..m).map(|c| f[(0, c)] * u[c]).sum::<f64>(),
                    (0..m).map(|c| f[(1, c)] * u[c]).sum::<f64>(),
                ]
            };
            angles.push(angle(&speed(&ua), &speed(&ub)));
        });
    }
    mean(&angles)
}

fn trajectory_figures(
    traj: &Trajectory,
    plant: &dyn Plant,
    start: &[f64; 2],
    target: &[f64; 2],
) -> (String, String, Value) {
    let mut csv5 = Table::new(&["time", "x", "y", "distance_to_go", "speed", "v1", "v2"]);
    let mut csv6 = Table::new(&["time", "u1", "u2", "u3", "u4"]);
    let mut v = [0.0; 2];
    for (k, q) in traj.states.iter().enumerate() {
        let (speed, v1, v2) = match traj.controls.get(k) {
            Some(u) => {
                plant.velocity(q, u, &mut v);
                ((v[0] * v[0] + v[1] * v[1]).sqrt(), v[0], v[1])
            }
            None => (0.0, 0.0, 0.0),
        };
        csv5.row(&[
            &traj.times[k],
            &q[0],
            &q[1],
            &dist(q, target),
            &speed,
            &v1,
            &v2,
        ]);
        if let Some(u) = traj.controls.get(k) {
            csv6.row(&[&traj.times[k], &u[0], &u[1], &u[2], &u[3]]);
        }
    }
    let max_jump = traj
        .controls
        .windows(2)
        .map(|w| dist(&w[0], &w[1]))
        .fold(0.0, f64::max);
    let mean_control = mean(
        &traj
            .controls
            .iter()
            .map(|u| u.iter().map(|x| x * x).sum::<f64>().sqrt())
            .collect::<Vec<_>>(),
    );
    let summary = json!({
        "reached": traj.reached(),
        "outcome": traj.outcome,
        "steps": traj.steps(),
        "path_length": traj.path_length(),
        "straight_line": dist(start, target),
        "max_control_jump": max_jump,
        "mean_control_norm": mean_control,
        "time": traj.times.last().copied().unwrap_or(0.0),
    });
    (csv5.into_text(), csv6.into_text(), summary)
}

/// Up to `k` panels, those whose run did not reach the target first.
fn failures_first(panels: Vec<Panel>, k: usize) -> Vec<Panel> {
    let (mut bad, good): (Vec<Panel>, Vec<Panel>) = panels
        .into_iter()
        .partition(|p| !p.title.ends_with("Reached"));
    bad.extend(good);
    bad.truncate(k);
    bad
}

/// One random map of the completeness experiment: 2–5 boxes, sides 0.08–0.35, in the unit square.
pub fn random_boxes(rng: &mut Rng) -> Vec<Obstacle> {
    let boxes = 2 + rng.below(4);
    (0..boxes)
        .map(|_| {
            let (w, hgt) = (rng.range(0.08, 0.35), rng.range(0.08, 0.35));
            let (x, y) = (rng.range(0.0, 1.0 - w), rng.range(0.0, 1.0 - hgt));
            Obstacle::cuboid(&[x, y], &[x + w, y + hgt])
        })
        .collect()
}

/// One trial of the completeness experiment, as [`completeness_trials`] hands it on.
pub struct Trial<'a> {
    /// Its number, from 1.
    pub number: usize,
    /// The map's boxes.
    pub obstacles: &'a [Obstacle],
    /// Where the plant started.
    pub start: [f64; 2],
    /// The target.
    pub target: [f64; 2],
    /// The drive.
    pub trajectory: &'a Trajectory,
    /// The controller that drove it (its free space is the map as the lattice sees it).
    pub controller: &'a Controller,
}

/// The completeness experiment's trials: random box maps ([`random_boxes`], drawn from `seed`)
/// with a free start and target at least 0.3 apart and a path between them (maps without one are
/// drawn again), `trials` of them, each driven and handed to `each`.
pub fn completeness_trials(
    lattice: &Lattice,
    seed: u64,
    trials: usize,
    plant: &dyn Plant,
    commands: &Arc<dyn CommandConnections>,
    preset: Preset,
    each: &mut dyn FnMut(Trial<'_>),
) -> Result<(), ModelError> {
    let mut rng = Rng::new(seed ^ 0xC0_FFEE);
    let mut number = 0;
    while number < trials {
        let obstacles = random_boxes(&mut rng);
        let mut ctl = controller(
            lattice,
            obstacles.clone(),
            commands.clone(),
            preset,
            preset.default_field(),
        )?;
        let free = |rng: &mut Rng, ctl: &Controller| loop {
            let q = [rng.range(0.03, 0.97), rng.range(0.03, 0.97)];
            let slot = ctl.free_space().slot(lattice.nearest(&q));
            if slot.is_some() && !ctl.obstacles().contains(&q) {
                return q;
            }
        };
        let start = free(&mut rng, &ctl);
        let target = free(&mut rng, &ctl);
        if dist(&start, &target) < 0.3 {
            continue;
        }
        let trajectory = match drive(&mut ctl, plant, &start, &target, &DriveOptions::default()) {
            Ok(t) => t,
            Err(ModelError::NoPath { .. }) => continue, // the map must have a path
            Err(e) => return Err(e),
        };
        number += 1;
        each(Trial {
            number,
            obstacles: &obstacles,
            start,
            target,
            trajectory: &trajectory,
            controller: &ctl,
        });
    }
    Ok(())
}

/// Random box maps on which start and target are connected; drives each and counts.
fn completeness(
    lattice: &Lattice,
    cfg: &ReproduceConfig,
    plant: &dyn Plant,
    commands: &Arc<dyn CommandConnections>,
    preset: Preset,
) -> Result<(Value, Vec<Panel>), ModelError> {
    let (mut reached, mut collisions) = (0, 0);
    let mut outcomes = Vec::new();
    let mut panels = Vec::new();
    let mut ratios = Vec::new();
    completeness_trials(
        lattice,
        cfg.seed,
        cfg.trials,
        plant,
        commands,
        preset,
        &mut |trial| {
            let traj = trial.trajectory;
            let (start, target) = (trial.start, trial.target);
            if traj.reached() {
                reached += 1;
                ratios.push(traj.path_length() / dist(&start, &target));
            }
            if traj.outcome == Some(Outcome::Collision) {
                collisions += 1;
            }
            outcomes.push(traj.outcome);
            let mut mask_field = vec![0.0; lattice.len()];
            for (i, v) in mask_field.iter_mut().enumerate() {
                if trial.controller.free_space().slot(i).is_none() {
                    *v = f64::NAN;
                }
            }
            panels.push(Panel {
                title: format!(
                    "trial {}: {:?}",
                    trial.number,
                    traj.outcome.unwrap_or(Outcome::OutOfSteps)
                ),
                lower: [0.0, 0.0],
                upper: [1.0, 1.0],
                heat: Some(Heat {
                    cells: [lattice.cells()[0], lattice.cells()[1]],
                    values: mask_field,
                }),
                paths: vec![traj.states.iter().map(|q| [q[0], q[1]]).collect()],
                points: vec![(start, "S".into()), (target, "T".into())],
                arrows: vec![],
            });
        },
    )?;
    Ok((
        json!({"trials": outcomes.len(), "reached": reached, "collisions": collisions,
               "outcomes": outcomes, "mean_path_over_straight": mean(&ratios)}),
        panels,
    ))
}

/// Maps `f` over `items` on two threads (the machine's cores), keeping the order.
fn parallel_map<T: Sync, R: Send>(
    items: &[T],
    f: impl Fn(&T) -> Result<R, ModelError> + Sync,
) -> Result<Vec<R>, ModelError> {
    let threads = std::thread::available_parallelism()
        .map_or(2, |n| n.get())
        .clamp(1, 4);
    let mut slots: Vec<Option<Result<R, ModelError>>> = (0..items.len()).map(|_| None).collect();
    std::thread::scope(|s| {
        let chunks: Vec<_> = slots
            .chunks_mut(items.len().div_ceil(threads).max(1))
            .collect();
        let mut start = 0;
        for chunk in chunks {
            let begin = start;
            start += chunk.len();
            let f = &f;
            s.spawn(move || {
                for (k, slot) in chunk.iter_mut().enumerate() {
                    *slot = Some(f(&items[begin + k]));
                }
            });
        }
    });
    slots
        .into_iter()
        .map(|s| s.expect("every slot is filled"))
        .collect()
}
