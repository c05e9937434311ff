//! The paper's claims, checked on the library alone (no service): the plant reaches the target from
//! everywhere and around obstacles, the field points at the target, learned commands match the
//! prewired ones, the Fig. 8/9 trends, the no-path case, and every bad input gets a typed error.

mod common;

use neuropilot::model::closed_loop::{
    drive, Controller, ControllerConfig, DriveOptions, FieldMode, Outcome,
};
use neuropilot::model::coding::CoarseCoder;
use neuropilot::model::control::{CommandConnections, CommandTable, PrewiredCommands};
use neuropilot::model::freespace::FreeSpace;
use neuropilot::model::grid::{Discretization, Lattice};
use neuropilot::model::interneuron::Guard;
use neuropilot::model::learning::{
    command_error, Babbler, CommandError, LearnConfig, Learner, Rule, Schedule,
};
use neuropilot::model::obstacles::{Obstacle, Obstacles};
use neuropilot::model::plant::{LinearPlant, Plant, RotationPlant};
use neuropilot::model::preset::Preset;
use neuropilot::model::relax::{ConjugateGradient, RelaxOptions};
use neuropilot::model::rng::Rng;
use neuropilot::model::ModelError;
use std::f64::consts::FRAC_PI_2;
use std::path::Path;
use std::sync::Arc;

fn lattice(k: usize) -> Arc<Lattice> {
    Arc::new(Lattice::unit(2, k).unwrap())
}

/// `list` over the lattice's box.
fn obstacles(l: &Lattice, list: Vec<Obstacle>) -> Obstacles {
    Obstacles::new(l.lower(), l.upper(), list).unwrap()
}

/// A wall at x in [0.45, 0.55] from the bottom of the unit square up to y = `top`.
fn wall(top: f64) -> Obstacle {
    Obstacle::cuboid(&[0.45, 0.0], &[0.55, top])
}

fn controller_with(
    l: &Arc<Lattice>,
    commands: Arc<dyn CommandConnections>,
    list: Vec<Obstacle>,
    config: ControllerConfig,
) -> Controller {
    Controller::new(l.clone(), obstacles(l, list), commands, config).unwrap()
}

fn prewired(l: &Arc<Lattice>, plant: &Arc<dyn Plant>, obstacles: Vec<Obstacle>) -> Controller {
    prewired_with(l, plant, obstacles, ControllerConfig::default())
}

fn prewired_with(
    l: &Arc<Lattice>,
    plant: &Arc<dyn Plant>,
    obstacles: Vec<Obstacle>,
    config: ControllerConfig,
) -> Controller {
    controller_with(
        l,
        Arc::new(PrewiredCommands::new(plant.clone())),
        obstacles,
        config,
    )
}

/// The default controller settings but for the external flow `field`.
fn with_field(field: FieldMode) -> ControllerConfig {
    ControllerConfig {
        field,
        ..ControllerConfig::default()
    }
}

fn plants() -> Vec<Arc<dyn Plant>> {
    vec![
        Arc::new(LinearPlant::paper()),
        Arc::new(RotationPlant::new(FRAC_PI_2).unwrap()),
    ]
}

fn angle_deg(a: &[f64], b: &[f64]) -> f64 {
    let dot = a[0] * b[0] + a[1] * b[1];
    let na = (a[0] * a[0] + a[1] * a[1]).sqrt();
    let nb = (b[0] * b[0] + b[1] * b[1]).sqrt();
    (dot / (na * nb)).clamp(-1.0, 1.0).acos().to_degrees()
}

#[test]
fn reaches_the_target_from_everywhere_in_the_free_square() {
    let l = lattice(16);
    for plant in plants() {
        let mut c = prewired(&l, &plant, vec![]);
        for target in [[0.05, 0.05], [0.5, 0.5], [0.93, 0.2]] {
            for sx in 0..5 {
                for sy in 0..5 {
                    let start = [0.03 + 0.235 * sx as f64, 0.03 + 0.235 * sy as f64];
                    if ((start[0] - target[0]).powi(2) + (start[1] - target[1]).powi(2)).sqrt()
                        < 0.05
                    {
                        continue;
                    }
                    let t = common::drive_library(&mut c, plant.as_ref(), &start, &target);
                    assert_eq!(
                        t.outcome,
                        Some(Outcome::Reached),
                        "{} from {start:?} to {target:?}",
                        plant.describe()
                    );
                    // nearly straight in the free square: no detours
                    let straight =
                        ((start[0] - target[0]).powi(2) + (start[1] - target[1]).powi(2)).sqrt();
                    assert!(
                        t.path_length() < 1.6 * straight + 0.05,
                        "{start:?}: {}",
                        t.path_length()
                    );
                }
            }
        }
    }
}

#[test]
fn goes_around_obstacles_and_out_of_a_u_shaped_trap() {
    let l = lattice(24);
    // a U open to the left, the plant inside it, the target behind it to the right: a potential
    // field with local minima would trap it, the harmonic equilibrium has none
    let u = vec![
        Obstacle::cuboid(&[0.35, 0.25], &[0.65, 0.32]),
        Obstacle::cuboid(&[0.35, 0.68], &[0.65, 0.75]),
        Obstacle::cuboid(&[0.58, 0.25], &[0.65, 0.75]),
        Obstacle::ball(&[0.2, 0.85], 0.07),
    ];
    for plant in plants() {
        for field in [FieldMode::Dipole, FieldMode::Target] {
            let mut c = prewired_with(&l, &plant, u.clone(), with_field(field));
            let t = common::drive_library(&mut c, plant.as_ref(), &[0.5, 0.5], &[0.9, 0.5]);
            assert_eq!(
                t.outcome,
                Some(Outcome::Reached),
                "{} {field:?}",
                plant.describe()
            );
            let obs = c.obstacles();
            assert!(t.states.iter().all(|q| !obs.contains(q)));
            // it had to leave the U through its opening on the left
            assert!(t.states.iter().any(|q| q[0] < 0.35));
        }
    }
}

#[test]
fn completeness_on_random_box_maps() {
    let l = lattice(20);
    let plant: Arc<dyn Plant> = Arc::new(RotationPlant::new(FRAC_PI_2).unwrap());
    let mut rng = Rng::new(11);
    let mut runs = 0;
    while runs < 8 {
        let boxes: Vec<Obstacle> = (0..3 + rng.below(3))
            .map(|_| {
                let (w, h) = (rng.range(0.1, 0.3), rng.range(0.1, 0.3));
                let (x, y) = (rng.range(0.0, 1.0 - w), rng.range(0.0, 1.0 - h));
                Obstacle::cuboid(&[x, y], &[x + w, y + h])
            })
            .collect();
        let mut c = prewired(&l, &plant, boxes);
        let mut free = || loop {
            let q = [rng.range(0.03, 0.97), rng.range(0.03, 0.97)];
            if !c.obstacles().contains(&q) && c.free_space().slot(l.nearest(&q)).is_some() {
                return q;
            }
        };
        let (s, t) = (free(), free());
        match drive(&mut c, plant.as_ref(), &s, &t, &DriveOptions::default()) {
            Err(ModelError::NoPath { .. }) => continue,
            Ok(traj) => {
                runs += 1;
                assert_eq!(traj.outcome, Some(Outcome::Reached), "{s:?} -> {t:?}");
                assert!(traj.states.iter().all(|q| !c.obstacles().contains(q)));
            }
            Err(e) => panic!("{e}"),
        }
    }
}

/// The map of `reproduce`'s completeness trial that failed before the guard withdrew: the only way
/// to the target is a corridor one neuron wide along the box's left border.
fn border_corridor() -> (Vec<Obstacle>, [f64; 2], [f64; 2]) {
    let b = |lower: [f64; 2], upper: [f64; 2]| Obstacle::cuboid(&lower, &upper);
    (
        vec![
            b([0.1844, 0.0680], [0.3090, 0.3223]),
            b([0.2296, 0.1636], [0.5061, 0.4313]),
            b([0.0912, 0.3962], [0.2809, 0.7248]),
            b([0.5835, 0.6643], [0.7939, 0.7600]),
        ],
        [0.7122, 0.5741],
        [0.0604, 0.1317],
    )
}

#[test]
fn guard_withdraws_a_plant_past_the_centre_of_a_wall_neuron() {
    let l = lattice(20);
    let plant: Arc<dyn Plant> = Arc::new(RotationPlant::new(FRAC_PI_2).unwrap());
    let (obstacles, _, target) = border_corridor();
    let mut c = prewired(&l, &plant, obstacles);
    // the corridor is column 0 (centre x = 0.025) at y ≈ 0.42; column 1 is silent
    let tick = |c: &mut Controller, x: f64| {
        let q = [x, 0.4223];
        let g = Guard::at(l.as_ref(), c.free_space(), &q);
        (g, c.tick(&q, Some(&target)).unwrap())
    };
    // on the centre line: nothing to withdraw from, the plant runs down the corridor
    let (g, t) = tick(&mut c, 0.025);
    assert!(g.withdrawals.is_empty(), "{g:?}");
    assert!(t.planned_velocity[1] < 0.0 && t.planned_velocity[0].abs() < 1e-9);
    // past the centre towards the box's border: pushed back (+x), still running down
    let (g, t) = tick(&mut c, 0.01);
    assert_eq!(g.withdrawals.len(), 1, "{g:?}");
    assert!((g.withdrawals[0].fraction - 0.6).abs() < 1e-9);
    assert!(t.planned_velocity[0] > 0.0 && t.planned_velocity[1] < 0.0);
    // drifted into the silent column: every flow is silenced (all three probes hit silent
    // neurons), and the withdrawal alone brings the plant back at the tracked speed
    let (g, t) = tick(&mut c, 0.0508);
    assert_eq!(g.withdrawals.len(), 1, "{g:?}");
    assert!(t.planned_velocity[0] < 0.0, "{:?}", t.planned_velocity);
    assert!(t.control.iter().any(|u| u.abs() > 0.1), "{:?}", t.control);
}

#[test]
fn one_neuron_corridor_along_the_border_is_passed_despite_command_errors() {
    let l = lattice(20);
    let (obstacles, start, target) = border_corridor();
    let model: Arc<dyn Plant> = Arc::new(LinearPlant::paper());
    // the plant as the commands assume it, and one whose gain is rotated by 0.1 rad (about a
    // learned command's error): along a wall the guard alone let such a plant drift out of the box
    for eps in [0.0, 0.1, -0.1f64] {
        let (s, co) = eps.sin_cos();
        let rot = nalgebra::DMatrix::from_row_slice(2, 2, &[co, -s, s, co]);
        let plant = LinearPlant::new(rot * neuropilot::model::plant::f0()).unwrap();
        let mut c = prewired(&l, &model, obstacles.clone());
        let t = common::drive_library(&mut c, &plant, &start, &target);
        assert_eq!(t.outcome, Some(Outcome::Reached), "rotation {eps}");
        for q in &t.states {
            assert!(!c.obstacles().contains(q) && q.iter().all(|x| (0.0..=1.0).contains(x)));
        }
    }
}

#[test]
fn moving_ai_scenarios_are_reached_without_entering_blocked_cells() {
    use neuropilot::apps::scenarios::{
        parse_scen, run_scenarios, spread, summary, MapWorld, ScenarioSetup,
    };
    use neuropilot::grpc::proto;
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/maps");
    let paper_f0 = proto::PlantSpec {
        kind: Some(proto::plant_spec::Kind::Linear(
            proto::LinearPlant::default(),
        )),
        ..Default::default()
    };
    // the service's defaults (one neuron per cell, descent field), and the blob reading of the
    // target field on a refined lattice with a clearance (3 neurons per cell, narrow fields)
    let setups = [
        (
            ScenarioSetup {
                plant: paper_f0.clone(),
                refine: None,
                field: String::new(),
                width: 0.0,
                solver: String::new(),
                clearance: None,
            },
            1.25,
        ),
        (
            ScenarioSetup {
                plant: paper_f0,
                refine: Some(3),
                field: "target".into(),
                width: 0.6,
                solver: String::new(),
                clearance: Some(1.0 / 6.0),
            },
            1.8,
        ),
    ];
    for (setup, worst) in &setups {
        for name in ["room-32-32-4", "maze-32-32-2", "random-32-32-20"] {
            let world = MapWorld::load(&dir.join(format!("{name}.map")), setup).unwrap();
            let obstacles = world.plan().unwrap().obstacles;
            let text = std::fs::read_to_string(dir.join(format!("{name}-random-1.scen"))).unwrap();
            let list = spread(parse_scen(name, &text).unwrap(), 6);
            let results = run_scenarios(&world, &list, &mut |_| {}).unwrap();
            for r in &results {
                assert_eq!(
                    r.outcome,
                    Some(Outcome::Reached),
                    "{name} {setup:?}: {:?}",
                    r.scenario
                );
                // continuous paths may cut the 8-connected optimum, but not by much, and no detours
                assert!(
                    r.ratio > 0.85 && r.ratio < *worst,
                    "{name}: ratio {}",
                    r.ratio
                );
                for q in &r.path {
                    assert!(!obstacles.contains(q), "{name}: {q:?} is in a blocked cell");
                }
            }
            let s = summary(name, &results);
            assert_eq!(s["collisions"], 0);
        }
    }
}

#[test]
fn the_field_points_at_the_target_away_from_the_edges() {
    // Fig. 4's claim, measured: the planned speed at points at least 3 spacings from the border,
    // with the target in the middle of the square (so the Neumann edge effect is small there).
    let l = lattice(24);
    let plant: Arc<dyn Plant> = Arc::new(LinearPlant::paper());
    let mut c = prewired(&l, &plant, vec![]);
    let target = [0.5, 0.5];
    let mut worst: f64 = 0.0;
    let mut sum = 0.0;
    let mut n = 0;
    for k in 0..100 {
        let q = [
            0.14 + 0.72 * (k % 10) as f64 / 9.0,
            0.14 + 0.72 * (k / 10) as f64 / 9.0,
        ];
        let d = ((q[0] - 0.5f64).powi(2) + (q[1] - 0.5f64).powi(2)).sqrt();
        if d < 0.1 {
            continue;
        }
        let tick = c.tick(&q, Some(&target)).unwrap();
        let a = angle_deg(
            &tick.planned_velocity,
            &[target[0] - q[0], target[1] - q[1]],
        );
        worst = worst.max(a);
        sum += a;
        n += 1;
    }
    let mean = sum / n as f64;
    assert!(mean < 6.0, "mean angle {mean}");
    assert!(worst < 25.0, "worst angle {worst}");
}

/// The Robbins–Monro schedule without a prior: the exact running average.
const AVERAGE: Schedule = Schedule::RobbinsMonro { n0: 0.0 };

/// Babbles `samples` times on `plant` with the given rule on a k×k lattice.
fn learn(
    k: usize,
    plant: &dyn Plant,
    samples: usize,
    rule: Rule,
    schedule: Schedule,
    seed: u64,
) -> (CommandTable, CommandError) {
    let l = Lattice::unit(2, k).unwrap();
    let space = FreeSpace::all(&l).unwrap();
    let obstacles = Obstacles::none(&l);
    let mut solver = ConjugateGradient::default();
    let mut b = Babbler::new(&l, &space, &obstacles, plant, &mut solver).relaxing(RelaxOptions {
        tolerance: 1e-6,
        max_iterations: 10_000,
        max_work: 0,
    });
    let cfg = LearnConfig {
        rule,
        schedule,
        seed,
        ..LearnConfig::default()
    };
    let mut learner = Learner::new(&l, plant.controls(), rule, schedule).unwrap();
    b.babble(
        &mut learner,
        samples,
        &cfg,
        &mut Rng::new(seed),
        &mut |_| {},
        &|| false,
    )
    .unwrap();
    let table = learner.commands(&l);
    let e = command_error(&l, &space, plant, &table);
    (table, e)
}

#[test]
fn learned_commands_match_the_prewired_ones() {
    let k = 12;
    let l = lattice(k);
    for (plant, tol_mean, tol_angle) in [
        (Arc::new(LinearPlant::paper()) as Arc<dyn Plant>, 1e-4, 0.5),
        (Arc::new(RotationPlant::new(FRAC_PI_2).unwrap()), 0.15, 6.0),
    ] {
        let (table, err) = learn(k, plant.as_ref(), 2500, Rule::Regression, AVERAGE, 5);
        assert!(err.mean < tol_mean, "{}: {err:?}", plant.describe());
        // the speed fields of learned and prewired controllers agree
        let mut learned = controller_with(&l, Arc::new(table), vec![], ControllerConfig::default());
        let mut wired = prewired(&l, &plant, vec![]);
        let target = [0.05, 0.05];
        let mean =
            common::mean_speed_field_angle(plant.as_ref(), &mut learned, &mut wired, &target);
        assert!(
            mean < tol_angle,
            "{}: mean speed-field difference {mean} deg",
            plant.describe()
        );
        // and the learned controller drives the plant home
        let t = common::drive_library(&mut learned, plant.as_ref(), &[0.95, 0.95], &target);
        assert_eq!(t.outcome, Some(Outcome::Reached));
    }
}

#[test]
fn hebbian_commands_point_along_their_connections_for_both_plants() {
    // Under the paper's rule the learned direction comes from the field of the observed
    // movement, not from an identity: checked in task space against the true gain f(c_i).
    let k = 12;
    let l = lattice(k);
    for plant in plants() {
        let (table, err) = learn(k, plant.as_ref(), 3000, Rule::Hebbian, AVERAGE, 5);
        assert!(
            err.mean_angle_deg > 0.5 && err.mean_angle_deg < 9.0,
            "{}: {err:?}",
            plant.describe()
        );
        assert!((err.median_scale - 1.0).abs() < 0.05, "{err:?}");
        // in control space, against the prewired minimum-norm commands: symmetric babbling puts
        // no component in f's null space, so the averages point where f⁺ g_ij does
        let prewired = PrewiredCommands::new(plant.clone());
        let (mut a, mut b) = (vec![0.0; 4], vec![0.0; 4]);
        let mut angles = vec![];
        for i in 0..l.len() {
            l.for_each_connection(i, &mut |j, id| {
                table.command(l.as_ref(), i, j, id, &mut a);
                prewired.command(l.as_ref(), i, j, id, &mut b);
                let dot: f64 = a.iter().zip(&b).map(|(x, y)| x * y).sum();
                let na = a.iter().map(|x| x * x).sum::<f64>().sqrt();
                let nb = b.iter().map(|x| x * x).sum::<f64>().sqrt();
                angles.push((dot / (na * nb)).clamp(-1.0, 1.0).acos().to_degrees());
            });
        }
        let control_angle = angles.iter().sum::<f64>() / angles.len() as f64;
        assert!(
            control_angle < 15.0,
            "{}: {control_angle}",
            plant.describe()
        );
        // and the learned controller drives the plant home under the paper preset
        let mut c = controller_with(
            &l,
            Arc::new(table),
            vec![],
            Preset::Paper.controller_config(),
        );
        let t = common::drive_library(&mut c, plant.as_ref(), &[0.95, 0.95], &[0.05, 0.05]);
        assert_eq!(t.outcome, Some(Outcome::Reached), "{}", plant.describe());
    }
}

#[test]
fn the_speed_field_points_at_a_corner_target_as_in_fig_4() {
    // Fig. 4's set-up: the target at the lower-left corner neuron of a 20 × 20 lattice, the
    // plant's speed sampled over the square. No speed may point away from the target, and the
    // mean deviation from the straight direction stays small, border band included.
    let k = 20;
    let l = lattice(k);
    let h = 1.0 / k as f64;
    let target = [h / 2.0, h / 2.0];
    for preset in [Preset::Engineered, Preset::Paper] {
        for plant in plants() {
            let mut c = prewired_with(&l, &plant, vec![], preset.controller_config());
            let (mut interior, mut whole) = (vec![], vec![]);
            let mut v = [0.0; 2];
            for p in 0..15 * 15 {
                let q = [
                    h / 2.0 + (p % 15) as f64 * (1.0 - h) / 14.0,
                    h / 2.0 + (p / 15) as f64 * (1.0 - h) / 14.0,
                ];
                let to = [target[0] - q[0], target[1] - q[1]];
                if (to[0] * to[0] + to[1] * to[1]).sqrt() <= h {
                    continue;
                }
                let tick = c.tick(&q, Some(&target)).unwrap();
                plant.velocity(&q, &tick.control, &mut v);
                let a = angle_deg(&v, &to);
                whole.push(a);
                if q.iter().all(|&x| x >= 2.0 * h && x <= 1.0 - 2.0 * h) {
                    interior.push(a);
                }
            }
            let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
            let worst = whole.iter().cloned().fold(0.0, f64::max);
            let what = format!("{preset:?} {}", plant.describe());
            assert!(worst < 90.0, "{what}: a speed points away ({worst}°)");
            assert!(mean(&interior) < 22.0, "{what}: {}", mean(&interior));
            assert!(mean(&whole) < 26.0, "{what}: {}", mean(&whole));
        }
    }
}

#[test]
fn the_printed_rule_shrinks_commands_and_the_gated_rules_do_not() {
    let plant = LinearPlant::paper();
    // the same babbling under each rule
    let [printed, gated, regression] = [
        (Rule::Printed, Schedule::Constant { alpha: 0.01 }),
        (Rule::Gated, AVERAGE),
        (Rule::Regression, Schedule::Constant { alpha: 0.02 }),
    ]
    .map(|(rule, schedule)| learn(10, &plant, 1500, rule, schedule, 2).1);
    // as printed, commands are pulled towards s_i I_ij u: short (a few per cent of |g_ij|) but
    // pointing roughly along the connection (an all-zero or random table would be 90° off)
    assert!(printed.mean > 0.8, "{printed:?}");
    assert!(
        printed.median_scale > 1e-3 && printed.median_scale < 0.2,
        "{printed:?}"
    );
    assert!(printed.mean_angle_deg < 40.0, "{printed:?}");
    assert!(gated.mean < 0.3 && gated.mean_angle_deg < 15.0, "{gated:?}");
    assert!(regression.mean < 1e-3, "{regression:?}");
}

#[test]
fn learning_curves_fall_and_error_grows_with_nonlinearity() {
    // Fig. 8: more samples, less error; Fig. 9: after identical training the error grows with
    // alpha_max, close to linearly.
    // The curve is measured past the point where every connection has been trained (an
    // untrained connection's zero command alone would make any curve fall), under the paper's
    // Hebbian rule, whose Robbins–Monro average sheds its noise like 1/√n.
    let rotation = |a: f64| RotationPlant::new(a).unwrap();
    let (early_table, early) = learn(10, &rotation(FRAC_PI_2), 1000, Rule::Hebbian, AVERAGE, 3);
    let (_, late) = learn(10, &rotation(FRAC_PI_2), 6000, Rule::Hebbian, AVERAGE, 3);
    let l = Lattice::unit(2, 10).unwrap();
    let mut untrained = 0;
    for i in 0..l.len() {
        l.for_each_connection(i, &mut |_, id| {
            if early_table.get(id).iter().all(|&x| x == 0.0) {
                untrained += 1;
            }
        });
    }
    assert_eq!(untrained, 0, "every connection is trained by 1000 samples");
    assert!(
        late.mean_angle_deg < 0.8 * early.mean_angle_deg && late.mean < early.mean,
        "{early:?} -> {late:?}"
    );
    let alphas = [0.0, FRAC_PI_2 / 2.0, FRAC_PI_2, 1.5 * FRAC_PI_2];
    let errors: Vec<f64> = alphas
        .iter()
        .map(|a| {
            learn(10, &rotation(*a), 1200, Rule::Regression, AVERAGE, 4)
                .1
                .mean
        })
        .collect();
    assert!(errors.windows(2).all(|w| w[1] > w[0]), "{errors:?}");
    let (_, slope, r2) = neuropilot::apps::reproduce::linear_fit(&alphas, &errors);
    assert!(slope > 0.0 && r2 > 0.95, "slope {slope} r2 {r2}");
}

#[test]
fn no_path_is_an_error_not_a_hang() {
    let l = lattice(16);
    let plant: Arc<dyn Plant> = Arc::new(LinearPlant::paper());
    let wall = vec![wall(1.0)];
    for field in [FieldMode::Dipole, FieldMode::Target] {
        let mut c = prewired_with(&l, &plant, wall.clone(), with_field(field));
        let e = c.tick(&[0.2, 0.5], Some(&[0.8, 0.5])).unwrap_err();
        assert!(matches!(e, ModelError::NoPath { .. }), "{e}");
        assert!(e.to_string().contains("no path"));
    }
}

#[test]
fn obstacles_replaced_at_run_time_are_used_from_the_next_tick() {
    let l = lattice(16);
    let plant: Arc<dyn Plant> = Arc::new(LinearPlant::paper());
    let mut c = prewired(&l, &plant, vec![]);
    assert!(c.tick(&[0.2, 0.5], Some(&[0.8, 0.5])).is_ok());
    c.set_obstacles(obstacles(&l, vec![wall(1.0)])).unwrap();
    assert!(matches!(
        c.tick(&[0.2, 0.5], None),
        Err(ModelError::NoPath { .. })
    ));
    // a gap opens: the plant must go through it (up to y ≈ 0.85)
    c.set_obstacles(obstacles(&l, vec![wall(0.75)])).unwrap();
    let t = common::drive_library(&mut c, plant.as_ref(), &[0.2, 0.3], &[0.8, 0.3]);
    assert_eq!(t.outcome, Some(Outcome::Reached));
    assert!(t.states.iter().any(|q| q[1] > 0.75));
}

#[test]
fn a_controller_without_commands_is_reported_stalled() {
    let l = lattice(12);
    let plant: Arc<dyn Plant> = Arc::new(LinearPlant::paper());
    let zero = CommandTable::zeros(l.connection_ids(), 4);
    let mut c = controller_with(&l, Arc::new(zero), vec![], ControllerConfig::default());
    let t = common::drive_library(&mut c, plant.as_ref(), &[0.9, 0.9], &[0.1, 0.1]);
    assert_eq!(t.outcome, Some(Outcome::Stalled));
    assert!(t.steps() < 1000, "stall noticed after {} steps", t.steps());
}

#[test]
fn bad_input_gets_a_typed_error() {
    let l = lattice(8);
    let plant: Arc<dyn Plant> = Arc::new(LinearPlant::paper());
    let ball = vec![Obstacle::ball(&[0.5, 0.5], 0.15)];
    let mut c = prewired(&l, &plant, ball);
    let cases: Vec<(&str, Vec<f64>, Vec<f64>)> = vec![
        ("nan", vec![f64::NAN, 0.2], vec![0.8, 0.8]),
        ("inf target", vec![0.2, 0.2], vec![f64::INFINITY, 0.8]),
        ("dimension", vec![0.2, 0.2, 0.2], vec![0.8, 0.8]),
        ("outside", vec![1.2, 0.2], vec![0.8, 0.8]),
        ("inside obstacle", vec![0.5, 0.52], vec![0.8, 0.8]),
        ("target inside obstacle", vec![0.2, 0.2], vec![0.5, 0.5]),
    ];
    for (what, s, t) in cases {
        let e = c.tick(&s, Some(&t)).unwrap_err();
        let ok = match what {
            "nan" | "inf target" => matches!(e, ModelError::NotFinite { .. }),
            "dimension" => matches!(e, ModelError::Dimension { .. }),
            "outside" => matches!(e, ModelError::OutsideBox { .. }),
            _ => matches!(e, ModelError::InObstacle { .. }),
        };
        assert!(ok, "{what}: {e}");
    }
    assert!(Lattice::new(&[0.0], &[1.0], &[0], false).is_err());
    assert!(Lattice::new(&[0.0; 2], &[1.0; 2], &[1 << 20, 1 << 20], false).is_err());
    assert!(CoarseCoder::new(-0.5, 2.0).is_err());
    assert!(RotationPlant::new(f64::NAN).is_err());
    let bad = ControllerConfig {
        obstacle_threshold: f64::NAN,
        ..ControllerConfig::default()
    };
    let obs = Obstacles::none(l.as_ref());
    assert!(Controller::new(l.clone(), obs, Arc::new(PrewiredCommands::new(plant)), bad).is_err());
    let e = neuropilot::formats::maps::parse_movingai(
        "broken.map",
        "type octile\nheight 2\nwidth 2\nmap\n..\n.",
    )
    .unwrap_err();
    assert!(
        matches!(e, neuropilot::formats::maps::MapError::Malformed { .. })
            && e.to_string().contains("broken.map"),
        "{e}"
    );
    assert!(neuropilot::formats::maps::read_movingai(Path::new("/nonexistent.map")).is_err());
    assert!(
        neuropilot::apps::scenarios::parse_scen("x.scen", "version 1\n1\tm\t32\t32\t1\t2\n")
            .is_err()
    );
}

#[test]
fn reproduce_quick_writes_every_figure_and_the_summary() {
    let out =
        std::env::temp_dir().join(format!("neuropilot-reproduce-test-{}", std::process::id()));
    neuropilot::apps::reproduce::run(
        &out,
        &neuropilot::apps::reproduce::ReproduceConfig::quick(1),
        false,
    )
    .unwrap();
    for k in 2..=9 {
        for ext in ["png", "csv"] {
            let f = out.join(format!("fig{k}.{ext}"));
            assert!(
                std::fs::metadata(&f)
                    .map(|m| m.len() > 100)
                    .unwrap_or(false),
                "{}",
                f.display()
            );
        }
    }
    let text = std::fs::read_to_string(out.join("summary.json")).unwrap();
    let s: serde_json::Value = serde_json::from_str(&text).unwrap();
    // the paper preset's run: its own figures, every key of the engineered run, its settings
    for k in 2..=9 {
        assert!(out.join("paper").join(format!("fig{k}.png")).exists());
    }
    let keys = |v: &serde_json::Value| -> Vec<String> {
        let mut k: Vec<String> = v.as_object().unwrap().keys().cloned().collect();
        k.retain(|k| k != "paper");
        k.sort();
        k
    };
    let paper = &s["paper"];
    assert_eq!(keys(paper), keys(&s));
    assert_eq!(keys(&paper["fig4"]), keys(&s["fig4"]));
    assert_eq!(paper["config"]["preset"], "paper");
    assert_eq!(paper["config"]["rule"], "hebbian");
    assert_eq!(paper["config"]["wall_guard"], false);
    assert_eq!(s["config"]["rule"], "regression");
    // the paper's learned commands are not the prewired ones by construction
    assert!(
        paper["fig4"]["linear_learned_vs_prewired_deg"]
            .as_f64()
            .unwrap()
            > 0.1
    );
    // the Hebbian curve falls at every checkpoint, its commands at the length of Eq. 14
    let curve = &s["fig8"]["hebbian_curve"];
    let angles: Vec<f64> = curve["mean_angle_deg"]
        .as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap())
        .collect();
    assert_eq!(angles.len(), curve["samples"].as_array().unwrap().len());
    assert!(angles.windows(2).all(|w| w[1] < w[0]), "{angles:?}");
    for x in curve["scale"].as_array().unwrap() {
        assert!((x.as_f64().unwrap() - 1.0).abs() < 0.1, "{curve}");
    }
    // a constant rate twice as large: a noise floor √2 as high (within 25 %)
    let floor = &s["fig8"]["hebbian_noise_floor"];
    for key in ["ratio", "vs_average_ratio"] {
        let r = floor[key].as_f64().unwrap();
        assert!(
            (r / std::f64::consts::SQRT_2 - 1.0).abs() < 0.25,
            "{key} {floor}"
        );
    }
    for key in [
        "linear_prewired",
        "linear_learned",
        "nonlinear_prewired",
        "nonlinear_learned",
    ] {
        let w = s["fig4"][key]["whole_square_mean_angle_deg"]
            .as_f64()
            .unwrap();
        assert!(w >= s["fig4"][key]["mean_angle_deg"].as_f64().unwrap() && w < 30.0);
    }
    for key in [
        "linear_prewired",
        "linear_learned",
        "nonlinear_prewired",
        "nonlinear_learned",
    ] {
        assert!(
            s["fig4"][key]["mean_angle_deg"].as_f64().unwrap() < 30.0,
            "{key}"
        );
        assert!(s["fig4"][key]["p90_angle_deg"].is_number());
    }
    assert!(
        s["fig4"]["linear_learned_vs_prewired_deg"]
            .as_f64()
            .unwrap()
            < 1.0
    );
    assert!(
        s["fig4"]["nonlinear_learned_vs_prewired_deg"]
            .as_f64()
            .unwrap()
            < 6.0
    );
    assert_eq!(s["fig5"]["reached"], true);
    for key in ["steps", "path_length", "straight_line", "max_control_jump"] {
        assert!(s["fig5"][key].is_number(), "{key}");
    }
    assert_eq!(
        s["fig8"]["alpha_max"].as_array().unwrap().len(),
        s["fig8"]["final_error"].as_array().unwrap().len()
    );
    assert!(s["fig9"]["linear_fit_r2"].as_f64().unwrap() > 0.9);
    assert_eq!(s["completeness"]["collisions"], 0);
    assert_eq!(s["completeness"]["reached"], s["completeness"]["trials"]);
    let _ = std::fs::remove_dir_all(out);
}

/// `reproduce`'s completeness run as `neuropilot reproduce` makes it (20 × 20 lattice, seed 1,
/// 20 random box maps, the nonlinear plant with α_max = π/2 and prewired commands), with the
/// engineered preset: every trial reached, none stalled or out of steps, and no step (the
/// straight segment between two consecutive states, checked exactly) entering a box. With the
/// dipole field it reached 19 of 20 (one trial oscillated).
#[test]
fn reproduce_completeness_reaches_every_target_with_the_engineered_preset() {
    use neuropilot::apps::bench::worlds::segment_hits;
    use neuropilot::apps::reproduce::{completeness_trials, ReproduceConfig};
    let cfg = ReproduceConfig::full(1);
    let l = Lattice::unit(2, cfg.cells).unwrap();
    let plant: Arc<dyn Plant> = Arc::new(RotationPlant::new(FRAC_PI_2).unwrap());
    let commands: Arc<dyn CommandConnections> = Arc::new(PrewiredCommands::new(plant.clone()));
    let mut outcomes = Vec::new();
    completeness_trials(
        &l,
        cfg.seed,
        cfg.trials,
        plant.as_ref(),
        &commands,
        Preset::Engineered,
        &mut |trial| {
            let hits = trial
                .trajectory
                .states
                .windows(2)
                .any(|w| segment_hits(trial.obstacles, &w[0], &w[1]));
            outcomes.push((trial.number, trial.trajectory.outcome, hits));
        },
    )
    .unwrap();
    assert_eq!(outcomes.len(), 20);
    for (number, outcome, hits) in &outcomes {
        assert_eq!(*outcome, Some(Outcome::Reached), "trial {number}");
        assert!(!hits, "trial {number} cut through a box");
    }
}
