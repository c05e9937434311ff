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
