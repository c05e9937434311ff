//! The paper's claims, checked on the library (no service): reaching, field direction, learning.

use neuropilot::model::closed_loop::{drive, Controller, ControllerConfig, DriveOptions, Outcome};
use neuropilot::model::control::PrewiredCommands;
use neuropilot::model::grid::{Discretization, Lattice};
use neuropilot::model::obstacles::{Obstacle, Obstacles};
use neuropilot::model::plant::{LinearPlant, Plant, RotationPlant};
use std::f64::consts::FRAC_PI_2;
use std::sync::Arc;

fn controller(k: usize, plant: Arc<dyn Plant>, obstacles: Vec<Obstacle>) -> Controller {
    let l: Arc<dyn Discretization> = Arc::new(Lattice::unit(2, k).unwrap());
    let obs = Obstacles::new(l.lower(), l.upper(), obstacles).unwrap();
    Controller::new(
        l,
        obs,
        Arc::new(PrewiredCommands::new(plant)),
        ControllerConfig::default(),
    )
    .unwrap()
}

#[test]
fn scratch_corner_to_corner() {
    for plant in [
        Arc::new(LinearPlant::paper()) as Arc<dyn Plant>,
        Arc::new(RotationPlant::new(FRAC_PI_2).unwrap()),
    ] {
        let mut c = controller(20, plant.clone(), vec![]);
        let t = drive(
            &mut c,
            plant.as_ref(),
            &[0.95, 0.95],
            &[0.05, 0.05],
            &DriveOptions::default(),
        )
        .unwrap();
        println!(
            "{}: {:?} steps {} len {:.3}",
            plant.describe(),
            t.outcome,
            t.steps(),
            t.path_length()
        );
        assert_eq!(t.outcome, Some(Outcome::Reached));
    }
}

#[test]
fn scratch_learning() {
    use neuropilot::model::coding::CoarseCoder;
    use neuropilot::model::control::CommandTable;
    use neuropilot::model::freespace::FreeSpace;
    use neuropilot::model::learning::*;
    use neuropilot::model::relax::{ConjugateGradient, RelaxOptions};
    use neuropilot::model::rng::Rng;
    let l = Lattice::unit(2, 20).unwrap();
    let space = FreeSpace::all(&l).unwrap();
    let obs = Obstacles::none(&l);
    for alpha in [FRAC_PI_2] {
        let plant = RotationPlant::new(alpha).unwrap();
        for (rule, sched) in [
            (Rule::Regression, Schedule::RobbinsMonro { n0: 0.0 }),
            (Rule::Regression, Schedule::Constant { alpha: 0.01 }),
            (Rule::Gated, Schedule::RobbinsMonro { n0: 0.0 }),
            (Rule::Printed, Schedule::Constant { alpha: 0.01 }),
        ] {
            let mut solver = ConjugateGradient::default();
            let mut b = Babbler {
                disc: &l,
                space: &space,
                obstacles: &obs,
                coder: CoarseCoder::default(),
                plant: &plant,
                solver: &mut solver,
                relax: RelaxOptions { tolerance: 1e-6, max_iterations: 10000 },
            };
            let cfg = LearnConfig { rule, schedule: sched, ..Default::default() };
            let mut learner = Learner::new(&l, 4, rule, sched).unwrap();
            let mut rng = Rng::new(3);
            let t0 = std::time::Instant::now();
            b.babble(&mut learner, 10000, &cfg, &mut rng, &mut |_| {}).unwrap();
            let dt = t0.elapsed();
            let cmds: CommandTable = learner.commands(&l);
            let e = command_error(&l, &space, &plant, &cmds);
            println!("alpha {alpha} {rule:?} {sched:?}: {e:?} in {dt:?}");
        }
    }
}
