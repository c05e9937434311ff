//! Weights files (issue 7): round trip, checksum, spec mismatch, crash mid-save, the registry,
//! learned weights driving the rotation plant, and online adaptation. Fixed seeds throughout.

use neuropilot::learn::{
    adapt_linear_to_rotation, learn_to_file, AdaptOptions, LearnOptions, PlantChoice,
};
use neuropilot::model::closed_loop::{drive, Controller, ControllerConfig, DriveOptions, Outcome};
use neuropilot::model::coding::CoarseCoder;
use neuropilot::model::control::{CommandConnections, PrewiredCommands};
use neuropilot::model::grid::Lattice;
use neuropilot::model::learning::LearnConfig;
use neuropilot::model::obstacles::Obstacles;
use neuropilot::model::plant::{Plant, RotationPlant};
use neuropilot::weights::{self, LatticeSpec, PendingSave, SessionSpec, WeightsDir, WeightsError};
use std::f64::consts::FRAC_PI_2;
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// A fresh directory under the target's temporary directory.
fn scratch(name: &str) -> PathBuf {
    let d = Path::new(env!("CARGO_TARGET_TMPDIR")).join(format!("weights-{name}"));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn options(out: &Path, k: usize, samples: usize, seed: u64) -> LearnOptions {
    LearnOptions {
        plant: PlantChoice::Rotation {
            alpha_max: FRAC_PI_2,
        },
        lattice: LatticeSpec {
            lower: vec![0.0, 0.0],
            upper: vec![1.0, 1.0],
            cells: vec![k, k],
            diagonal: false,
        },
        coder: CoarseCoder::default(),
        samples,
        learn: LearnConfig {
            seed,
            ..LearnConfig::default()
        },
        out: out.to_path_buf(),
        checkpoint_every: 0,
        abort_before_commit: false,
    }
}

fn spec(k: usize) -> SessionSpec {
    SessionSpec::new(&Lattice::unit(2, k).unwrap(), &CoarseCoder::default(), 4)
}

#[test]
fn round_trip_checksum_and_mismatch() {
    let dir = scratch("roundtrip");
    let path = dir.join("w.safetensors");
    learn_to_file(&options(&path, 8, 300, 3), &mut |_| {}).unwrap();
    let w = weights::load(&path, &spec(8)).unwrap();
    assert_eq!(w.meta.samples, 300);
    assert_eq!(w.meta.seed, 3);
    assert_eq!(w.meta.rule, "regression");
    assert!(w.meta.plant.starts_with("rotation"));
    // save again and read back: equal, byte for byte
    let again = dir.join("again.safetensors");
    weights::save(&again, &w).unwrap();
    assert_eq!(weights::read(&again).unwrap(), w);
    assert_eq!(
        std::fs::read(&again).unwrap(),
        std::fs::read(&path).unwrap()
    );

    // one corrupted byte in the tensor data, and one in a metadata value: the checksum says so
    let bytes = std::fs::read(&path).unwrap();
    let mut bad = bytes.clone();
    let last = bad.len() - 3;
    bad[last] ^= 0x10;
    let e = weights::from_bytes("bad", &bad).unwrap_err();
    assert!(matches!(e, WeightsError::Checksum { .. }), "{e}");
    assert!(e.to_string().contains("checksum"), "{e}");
    let text = String::from_utf8_lossy(&bytes).to_string();
    let at = text.find("\"samples\":\"300\"").unwrap() + 12;
    let mut bad = bytes.clone();
    bad[at] = b'9';
    let e = weights::from_bytes("bad", &bad).unwrap_err();
    assert!(matches!(e, WeightsError::Checksum { .. }), "{e}");

    // spec mismatches are named
    let field = |e: WeightsError| match e {
        WeightsError::Mismatch { field, .. } => field,
        other => panic!("expected a mismatch, got {other}"),
    };
    assert_eq!(field(weights::load(&path, &spec(10)).unwrap_err()), "cells");
    let mut s = spec(8);
    s.controls = 3;
    assert_eq!(field(weights::load(&path, &s).unwrap_err()), "controls");
    let mut s = spec(8);
    s.receptive_field = Some((0.6, 2.5));
    let e = weights::load(&path, &s).unwrap_err();
    assert!(e.to_string().contains("rf_width"), "{e}");
    let mut s = spec(8);
    s.lattice.upper = vec![2.0, 1.0];
    assert_eq!(field(weights::load(&path, &s).unwrap_err()), "upper");
}

#[test]
fn a_crash_mid_save_leaves_the_previous_file() {
    let dir = scratch("crash");
    let path = dir.join("w.safetensors");
    learn_to_file(&options(&path, 8, 200, 1), &mut |_| {}).unwrap();
    let before = std::fs::read(&path).unwrap();

    // in process: the new file is written and synced, then "the process dies" before the rename
    let mut newer = weights::read(&path).unwrap();
    newer.meta.samples = 999;
    let pending = PendingSave::write(&path, &newer).unwrap();
    let tmp = pending.temp_path().to_path_buf();
    std::mem::forget(pending);
    assert!(tmp.exists());
    assert_eq!(std::fs::read(&path).unwrap(), before);
    assert_eq!(weights::load(&path, &spec(8)).unwrap().meta.samples, 200);
    // the leftover temporary is not served as weights
    let wd = WeightsDir::open(&dir).unwrap();
    assert_eq!(wd.names(), vec!["w".to_string()]);

    // a real process aborting (SIGABRT) after writing its temporary file, before the rename
    let status = std::process::Command::new(env!("CARGO_BIN_EXE_neuropilot"))
        .args([
            "learn",
            "--plant",
            "rotation",
            "--cells",
            "8,8",
            "--samples",
            "50",
        ])
        .arg("--out")
        .arg(&path)
        .arg("--abort-before-commit")
        .stderr(std::process::Stdio::null())
        .stdout(std::process::Stdio::null())
        .status()
        .unwrap();
    assert!(!status.success());
    assert_eq!(std::fs::read(&path).unwrap(), before);
    assert_eq!(weights::load(&path, &spec(8)).unwrap().meta.samples, 200);
}

#[test]
fn the_registry_shares_and_publishes() {
    let dir = scratch("registry");
    learn_to_file(
        &options(&dir.join("robot.safetensors"), 8, 200, 1),
        &mut |_| {},
    )
    .unwrap();
    let wd = WeightsDir::open(&dir).unwrap();
    let a = wd.commands("robot", &spec(8)).unwrap();
    let b = wd.commands("robot", &spec(8)).unwrap();
    assert!(Arc::ptr_eq(&a, &b), "two sessions share one table");
    assert!(matches!(
        wd.commands("nope", &spec(8)),
        Err(WeightsError::NotFound { .. })
    ));
    assert!(matches!(
        wd.commands("../robot", &spec(8)),
        Err(WeightsError::BadName { .. })
    ));
    let slot = wd.slot("robot").unwrap();
    let (v1, _) = slot.current();
    let mut newer = weights::read(&dir.join("robot.safetensors")).unwrap();
    newer.meta.samples = 12345;
    let v2 = wd.publish("robot", newer).unwrap();
    assert_eq!(v2, v1 + 1);
    let (v, now) = slot.current();
    assert_eq!((v, now.meta.samples), (v2, 12345));
    // the old snapshot is intact for whoever still holds it; the file was replaced atomically
    assert_eq!(a.ids(), now.commands.ids());
    assert_eq!(
        weights::read(&wd.path_of("robot")).unwrap().meta.samples,
        12345
    );
}

#[test]
fn learned_weights_from_a_file_drive_the_rotation_plant_like_the_prewired_ones() {
    let k = 12;
    let dir = scratch("drive");
    learn_to_file(
        &options(&dir.join("rot.safetensors"), k, 2500, 5),
        &mut |_| {},
    )
    .unwrap();
    let wd = WeightsDir::open(&dir).unwrap();
    let table = wd.commands("rot", &spec(k)).unwrap();
    let lattice = Arc::new(Lattice::unit(2, k).unwrap());
    let plant: Arc<dyn Plant> = Arc::new(RotationPlant::new(FRAC_PI_2).unwrap());
    let make = |c: Arc<dyn CommandConnections>| {
        Controller::new(
            lattice.clone(),
            Obstacles::none(lattice.as_ref()),
            c,
            ControllerConfig::default(),
        )
        .unwrap()
    };
    let mut learned = make(table);
    let mut wired = make(Arc::new(PrewiredCommands::new(plant.clone())));
    let target = [0.05, 0.05];
    let (mut v1, mut v2) = ([0.0; 2], [0.0; 2]);
    let mut sum = 0.0;
    for p in 0..64 {
        let q = [
            0.2 + 0.6 * (p % 8) as f64 / 7.0,
            0.2 + 0.6 * (p / 8) as f64 / 7.0,
        ];
        let a = learned.tick(&q, Some(&target)).unwrap();
        let b = wired.tick(&q, Some(&target)).unwrap();
        plant.velocity(&q, &a.control, &mut v1);
        plant.velocity(&q, &b.control, &mut v2);
        let cos = (v1[0] * v2[0] + v1[1] * v2[1])
            / ((v1[0].hypot(v1[1])) * (v2[0].hypot(v2[1]))).max(1e-300);
        sum += cos.clamp(-1.0, 1.0).acos().to_degrees();
    }
    let mean = sum / 64.0;
    // tolerance: 6 degrees mean speed-field difference (as for in-memory learned weights)
    assert!(mean < 6.0, "mean speed-field difference {mean} deg");
    let t = drive(
        &mut learned,
        plant.as_ref(),
        &[0.95, 0.95],
        &target,
        &DriveOptions::default(),
    )
    .unwrap();
    assert_eq!(t.outcome, Some(Outcome::Reached));
}

#[test]
fn online_adaptation_follows_a_plant_switch() {
    let r = adapt_linear_to_rotation(&AdaptOptions::default()).unwrap();
    let first = r.curve.first().unwrap().1.mean;
    let last = r.curve.last().unwrap().1.mean;
    eprintln!(
        "linear {:.3}; rotation after switch {first:.3} -> {last:.3}; curve {:?}",
        r.linear_error.mean,
        r.curve
            .iter()
            .map(|(t, e)| (*t, e.mean))
            .collect::<Vec<_>>()
    );
    assert!(r.linear_error.mean < 0.05, "{:?}", r.linear_error);
    assert!(last < 0.5 * first, "error {first} -> {last}");
    assert!(r.targets_reached > 0, "{r:?}");
}

#[test]
fn cancelling_a_reporting_run_keeps_the_last_consistent_weights() {
    use neuropilot::learn::{babble_reporting, Truth};
    use neuropilot::model::freespace::FreeSpace;
    use neuropilot::model::learning::{Babbler, Learner};
    use neuropilot::model::relax::{ConjugateGradient, RelaxOptions};
    use neuropilot::model::rng::Rng;
    use std::ops::ControlFlow;
    let k = 10;
    let lattice = Arc::new(Lattice::unit(2, k).unwrap());
    let space = Arc::new(FreeSpace::all(lattice.as_ref()).unwrap());
    let obstacles = Obstacles::none(lattice.as_ref());
    let plant: Arc<dyn Plant> = Arc::new(RotationPlant::new(FRAC_PI_2).unwrap());
    let mut solver = ConjugateGradient::default();
    let mut b = Babbler {
        disc: lattice.as_ref(),
        space: &space,
        obstacles: &obstacles,
        coder: CoarseCoder::default(),
        plant: plant.as_ref(),
        solver: &mut solver,
        relax: RelaxOptions::default(),
    };
    let cfg = LearnConfig::default();
    let mut learner = Learner::new(lattice.as_ref(), 4, cfg.rule, cfg.schedule).unwrap();
    let truth = Truth {
        disc: lattice.clone(),
        space: space.clone(),
        plant: plant.clone(),
        speed_field: true,
    };
    let mut reports = vec![];
    let finished = babble_reporting(
        &mut b,
        &mut learner,
        10_000,
        400,
        &cfg,
        &mut Rng::new(2),
        Some(&truth),
        &mut |p| {
            reports.push(p.clone());
            if reports.len() == 3 {
                ControlFlow::Break(())
            } else {
                ControlFlow::Continue(())
            }
        },
    )
    .unwrap();
    assert!(!finished);
    assert_eq!(reports.len(), 3);
    assert_eq!(learner.samples(), 1200);
    let errs: Vec<f64> = reports
        .iter()
        .map(|p| p.command_error.unwrap().mean)
        .collect();
    assert!(errs[2] < errs[0], "{errs:?}");
    let deg = reports[2].speed_field_deg.unwrap();
    assert!(deg < 10.0, "speed field differs by {deg} deg");
    assert!(reports[2].samples_per_second > 0.0);
}
