//! The completeness trials of `reproduce` alone, on as many maps as asked, one line per trial (the
//! obstacles, the free-space mask and the path of every failure are printed or written to /tmp).
//! `cargo run --release --example completeness_debug -- CELLS SAMPLES CHECKPOINTS TRIALS SEED [learned]`
//! (`reproduce` is `20 20000 20 20 1`, `--quick` is `12 3000 6 4 1`). It copies the trial loop of
//! `reproduce::completeness`, so the maps and the learned commands are the same for the same seed.

use neuropilot::model::closed_loop::{dist, drive, Controller, ControllerConfig, DriveOptions};
use neuropilot::model::coding::CoarseCoder;
use neuropilot::model::control::{CommandConnections, PrewiredCommands};
use neuropilot::model::freespace::FreeSpace;
use neuropilot::model::grid::{Discretization, Lattice};
use neuropilot::model::learning::{Babbler, LearnConfig, Learner};
use neuropilot::model::obstacles::Obstacles;
use neuropilot::model::plant::{Plant, RotationPlant};
use neuropilot::model::relax::{ConjugateGradient, RelaxOptions};
use neuropilot::model::rng::Rng;
use neuropilot::model::ModelError;
use std::f64::consts::PI;
use std::fmt::Write as _;
use std::sync::Arc;

fn main() {
    let a: Vec<String> = std::env::args().collect();
    let cells: usize = a[1].parse().unwrap();
    let samples: usize = a[2].parse().unwrap();
    let checkpoints: usize = a[3].parse().unwrap();
    let trials: usize = a[4].parse().unwrap();
    let seed: u64 = a[5].parse().unwrap();
    let learned = a.get(6).map(|s| s == "learned").unwrap_or(false);
    let lattice = Lattice::unit(2, cells).unwrap();
    let plant: Arc<dyn Plant> = Arc::new(RotationPlant::new(PI / 2.0).unwrap());
    let commands: Arc<dyn CommandConnections> = if learned {
        let space = FreeSpace::all(&lattice).unwrap();
        let obstacles = Obstacles::none(&lattice);
        let mut solver = ConjugateGradient::default();
        let mut babbler = Babbler {
            disc: &lattice,
            space: &space,
            obstacles: &obstacles,
            coder: CoarseCoder::default(),
            plant: plant.as_ref(),
            solver: &mut solver,
            relax: RelaxOptions {
                tolerance: 1e-6,
                max_iterations: 100_000,
            },
        };
        let cfg = LearnConfig {
            seed,
            ..LearnConfig::default()
        };
        let mut learner = Learner::new(&lattice, 4, cfg.rule, cfg.schedule).unwrap();
        let mut rng = Rng::new(seed);
        let chunk = samples.div_ceil(checkpoints.max(1));
        let mut done = 0;
        while done < samples {
            let n = chunk.min(samples - done);
            babbler
                .babble(&mut learner, n, &cfg, &mut rng, &mut |_| {}, &|| false)
                .unwrap();
            done += n;
        }
        Arc::new(learner.commands(&lattice))
    } else {
        Arc::new(PrewiredCommands::new(plant.clone()))
    };
    let mut rng = Rng::new(seed ^ 0xC0_FFEE);
    let mut t = 0;
    let mut reached = 0;
    while t < trials {
        let obstacles = neuropilot::apps::reproduce::random_boxes(&mut rng);
        let obs = Obstacles::new(lattice.lower(), lattice.upper(), obstacles.clone()).unwrap();
        let config = ControllerConfig {
            relax: RelaxOptions {
                tolerance: 1e-8,
                max_iterations: 100_000,
            },
            ..ControllerConfig::default()
        };
        let mut ctl =
            Controller::new(Arc::new(lattice.clone()), obs, commands.clone(), config).unwrap();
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
        let traj = match drive(
            &mut ctl,
            plant.as_ref(),
            &start,
            &target,
            &DriveOptions::default(),
        ) {
            Ok(t) => t,
            Err(ModelError::NoPath { .. }) => continue,
            Err(e) => panic!("{e}"),
        };
        t += 1;
        if traj.reached() {
            reached += 1;
        }
        println!(
            "trial {t}: {:?} steps {} start {start:?} target {target:?}",
            traj.outcome,
            traj.steps()
        );
        if !traj.reached() {
            for o in &obstacles {
                println!("  {o:?}");
            }
            // the mask
            let k = cells;
            for y in (0..k).rev() {
                let mut line = String::from("  ");
                for x in 0..k {
                    let i = lattice.index(&[x, y]);
                    line.push(if ctl.free_space().slot(i).is_some() {
                        '.'
                    } else {
                        '#'
                    });
                }
                println!("{line}");
            }
            let mut csv = String::new();
            for (i, q) in traj.states.iter().enumerate() {
                let p = traj.planned.get(i).cloned().unwrap_or_default();
                let _ = writeln!(csv, "{},{},{:?}", q[0], q[1], p);
            }
            let file = format!(
                "/tmp/cdbg-{cells}-{}-{t}.csv",
                if learned { "l" } else { "p" }
            );
            std::fs::write(&file, csv).unwrap();
            println!("  path in {file}");
        }
    }
    println!("reached {reached}/{trials}");
}
