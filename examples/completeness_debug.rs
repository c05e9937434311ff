//! The completeness trials of `reproduce` alone, on as many maps as asked, one line per trial (the
//! obstacles, the free-space mask and the path of every failure are printed or written to /tmp).
//! `cargo run --release --example completeness_debug -- CELLS SAMPLES CHECKPOINTS TRIALS SEED [learned] [paper]`
//! (`reproduce` is `20 20000 20 20 1`, `--quick` is `12 3000 6 4 1`). The trials are
//! `reproduce::completeness_trials` itself, so the maps are the same for the same seed.

use neuropilot::apps::reproduce::completeness_trials;
use neuropilot::model::control::{CommandConnections, PrewiredCommands};
use neuropilot::model::freespace::FreeSpace;
use neuropilot::model::grid::Lattice;
use neuropilot::model::learning::{Babbler, Learner};
use neuropilot::model::obstacles::Obstacles;
use neuropilot::model::plant::{Plant, RotationPlant};
use neuropilot::model::preset::Preset;
use neuropilot::model::relax::{ConjugateGradient, RelaxOptions};
use neuropilot::model::rng::Rng;
use std::f64::consts::PI;
use std::fmt::Write as _;
use std::sync::Arc;

fn main() {
    let a: Vec<String> = std::env::args().collect();
    let number = |i: usize| -> u64 {
        a.get(i).and_then(|s| s.parse().ok()).unwrap_or_else(|| {
            eprintln!("usage: CELLS SAMPLES CHECKPOINTS TRIALS SEED [learned] [paper]");
            std::process::exit(2)
        })
    };
    let (cells, samples, checkpoints) = (number(1) as usize, number(2) as usize, number(3));
    let (trials, seed) = (number(4) as usize, number(5));
    let learned = a.iter().skip(6).any(|s| s == "learned");
    let preset = if a.iter().skip(6).any(|s| s == "paper") {
        Preset::Paper
    } else {
        Preset::Engineered
    };
    let lattice = Lattice::unit(2, cells).unwrap();
    let plant: Arc<dyn Plant> = Arc::new(RotationPlant::new(PI / 2.0).unwrap());
    let commands: Arc<dyn CommandConnections> = if learned {
        let space = FreeSpace::all(&lattice).unwrap();
        let obstacles = Obstacles::none(&lattice);
        let mut solver = ConjugateGradient::default();
        let relax = RelaxOptions {
            tolerance: 1e-6,
            max_iterations: 100_000,
            max_work: 0,
        };
        let mut babbler =
            Babbler::new(&lattice, &space, &obstacles, plant.as_ref(), &mut solver).relaxing(relax);
        let cfg = preset.learn_config(seed);
        let mut learner = Learner::new(&lattice, 4, cfg.rule, cfg.schedule).unwrap();
        let mut rng = Rng::new(seed);
        let chunk = samples.div_ceil(checkpoints.max(1) as usize);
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
    let mut reached = 0;
    let each = &mut |trial: neuropilot::apps::reproduce::Trial<'_>| {
        let traj = trial.trajectory;
        if traj.reached() {
            reached += 1;
        }
        let t = trial.number;
        println!(
            "trial {t}: {:?} steps {} start {:?} target {:?}",
            traj.outcome,
            traj.steps(),
            trial.start,
            trial.target
        );
        if traj.reached() {
            return;
        }
        for o in trial.obstacles {
            println!("  {o:?}");
        }
        for y in (0..cells).rev() {
            let line: String = (0..cells)
                .map(|x| {
                    let free = trial.controller.free_space().slot(lattice.index(&[x, y]));
                    if free.is_some() {
                        '.'
                    } else {
                        '#'
                    }
                })
                .collect();
            println!("  {line}");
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
    };
    completeness_trials(
        &lattice,
        seed,
        trials,
        plant.as_ref(),
        &commands,
        preset,
        each,
    )
    .unwrap();
    println!("reached {reached}/{trials}");
}
