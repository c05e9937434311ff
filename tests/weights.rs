//! Weights files: round trip, checksum, spec mismatch, crash mid-save, the registry,
//! learned weights driving the rotation plant, and online adaptation. Fixed seeds throughout.

mod common;

use neuropilot::apps::learn::{
    adapt_linear_to_rotation, learn_to_file, AdaptOptions, LearnOptions, PlantChoice,
};
use neuropilot::formats::weights::{
    self, LatticeSpec, PendingSave, SessionSpec, WeightsDir, WeightsError,
};
use neuropilot::model::closed_loop::{Controller, ControllerConfig, Outcome};
use neuropilot::model::coding::CoarseCoder;
use neuropilot::model::control::{CommandConnections, PrewiredCommands};
use neuropilot::model::grid::Lattice;
use neuropilot::model::learning::LearnConfig;
use neuropilot::model::obstacles::Obstacles;
use neuropilot::model::plant::{Plant, RotationPlant};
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
fn replicas_sharing_a_directory_serve_each_others_saves() {
    // two stores on one directory, as two replicas of the server
    let dir = scratch("replicas");
    learn_to_file(
        &options(&dir.join("arm.safetensors"), 8, 200, 1),
        &mut |_| {},
    )
    .unwrap();
    let (a, b) = (
        WeightsDir::open(&dir).unwrap(),
        WeightsDir::open(&dir).unwrap(),
    );
    let on_b = b.slot("arm").unwrap();
    let (v1, first) = on_b.current();
    assert_eq!(first.meta.samples, 200);
    // replica A saves new weights under the name: B reads the file again when asked for it
    let mut newer = weights::read(&dir.join("arm.safetensors")).unwrap();
    newer.meta.samples = 777;
    Arc::make_mut(&mut newer.commands)
        .values
        .iter_mut()
        .for_each(|x| *x *= 2.0);
    a.publish("arm", newer).unwrap();
    let again = b.slot("arm").unwrap();
    assert!(
        Arc::ptr_eq(&on_b, &again),
        "the same slot, which B's sessions follow"
    );
    let (v2, now) = again.current();
    assert_eq!((v2, now.meta.samples), (v1 + 1, 777));
    assert_eq!(
        now.commands.values[..],
        weights::read(&a.path_of("arm")).unwrap().commands.values[..]
    );
    // asked again with nothing changed, nothing is read again
    assert_eq!(b.slot("arm").unwrap().current().0, v2);
    // and B's own save is not mistaken for a change by another replica
    let mut own = weights::read(&dir.join("arm.safetensors")).unwrap();
    own.meta.samples = 888;
    let v3 = b.publish("arm", own).unwrap();
    assert_eq!(b.slot("arm").unwrap().current().0, v3);
    // both count the directory's files as the names they hold: a new name one saves counts
    // against the other's limits.max_weights_names
    a.publish(
        "other",
        weights::read(&dir.join("arm.safetensors")).unwrap(),
    )
    .unwrap();
    assert_eq!(a.names(), b.names());
    assert_eq!(b.names(), ["arm", "other"]);
    assert!(matches!(
        b.check_save("third", false, 2),
        Err(weights::WeightsError::TooManyNames { count: 2, max: 2 })
    ));
    assert!(b.check_save("third", false, 3).is_ok());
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
    let mean = common::mean_speed_field_angle(plant.as_ref(), &mut learned, &mut wired, &target);
    // tolerance: 6 degrees mean speed-field difference (as for in-memory learned weights)
    assert!(mean < 6.0, "mean speed-field difference {mean} deg");
    let t = common::drive_library(&mut learned, plant.as_ref(), &[0.95, 0.95], &target);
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
    use neuropilot::model::babbling::{babble_reporting, Truth};
    use neuropilot::model::freespace::FreeSpace;
    use neuropilot::model::learning::{Babbler, Learner};
    use neuropilot::model::relax::ConjugateGradient;
    use neuropilot::model::rng::Rng;
    use std::ops::ControlFlow;
    let k = 10;
    let lattice = Arc::new(Lattice::unit(2, k).unwrap());
    let space = Arc::new(FreeSpace::all(lattice.as_ref()).unwrap());
    let obstacles = Obstacles::none(lattice.as_ref());
    let plant: Arc<dyn Plant> = Arc::new(RotationPlant::new(FRAC_PI_2).unwrap());
    let mut solver = ConjugateGradient::default();
    let mut b = Babbler::new(
        lattice.as_ref(),
        &space,
        &obstacles,
        plant.as_ref(),
        &mut solver,
    );
    let cfg = LearnConfig::default();
    let mut learner = Learner::new(lattice.as_ref(), 4, cfg.rule, cfg.schedule).unwrap();
    let truth = Truth {
        disc: lattice.clone(),
        space: space.clone(),
        plant: plant.clone(),
        speed_field: true,
    };
    let mut reports = vec![];
    let finished = babble_reporting::<neuropilot::model::ModelError>(
        &mut b,
        &mut learner,
        10_000,
        400,
        &cfg,
        &mut Rng::new(2),
        Some(&truth),
        None,
        &mut |p| {
            reports.push(p.clone());
            if reports.len() == 3 {
                ControlFlow::Break(())
            } else {
                ControlFlow::Continue(())
            }
        },
        &|| false,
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

// ---- through the gRPC service: serve --weights DIR, Learn, shared publishes, adaptation ----

mod through_the_service {
    use super::*;
    use common::{info, Client};
    use neuropilot::client::{paper_plant, rotation_plant};
    use neuropilot::grpc::proto;
    use neuropilot::grpc::RunningServer;
    use neuropilot::service::ServiceConfig;
    use tonic::Code;

    fn session(
        cells: u32,
        rotation: bool,
        learned: &str,
        adapt: bool,
    ) -> proto::CreateSessionRequest {
        let plant = if rotation {
            rotation_plant(FRAC_PI_2)
        } else {
            paper_plant()
        };
        let mut req = common::learned(
            learned,
            neuropilot::client::session(common::square(cells), plant),
        );
        let controller = req.controller.as_mut().unwrap();
        if learned.is_empty() {
            controller.commands = proto::CommandSource::Prewired as i32;
        }
        controller.adapt = adapt;
        req
    }

    async fn start(dir: &Path) -> (RunningServer, Client) {
        let store = Arc::new(WeightsDir::open(dir).unwrap());
        common::start(ServiceConfig::default(), store).await
    }

    /// A fresh scratch directory `name` and a server storing its weights there.
    async fn start_in(name: &str) -> (PathBuf, RunningServer, Client) {
        let dir = scratch(name);
        let (server, c) = start(&dir).await;
        (dir, server, c)
    }

    fn learn_request(id: &str, samples: u64, save_as: &str) -> proto::LearnRequest {
        proto::LearnRequest {
            session_id: id.into(),
            samples,
            seed: 5,
            save_as: save_as.into(),
            report_every: samples / 4,
            ..Default::default()
        }
    }

    async fn learn(
        c: &mut Client,
        id: &str,
        samples: u64,
        save_as: &str,
    ) -> Vec<proto::LearnProgress> {
        let mut s = common::learn(c, learn_request(id, samples, save_as)).await;
        common::progress(&mut s).await
    }

    /// [`learn`] replacing the weights saved under `save_as`.
    async fn relearn(
        c: &mut Client,
        id: &str,
        samples: u64,
        save_as: &str,
    ) -> Vec<proto::LearnProgress> {
        let req = proto::LearnRequest {
            overwrite: true,
            ..learn_request(id, samples, save_as)
        };
        let mut s = common::learn(c, req).await;
        common::progress(&mut s).await
    }

    /// Every message of `s` up to its end, and the status it ended with (None: OK), within 60 s.
    async fn messages_and_end(
        s: &mut tonic::Streaming<proto::LearnProgress>,
    ) -> (Vec<proto::LearnProgress>, Option<tonic::Status>) {
        let mut all = vec![];
        let end = tokio::time::timeout(std::time::Duration::from_secs(60), async {
            loop {
                match s.message().await {
                    Ok(Some(p)) => all.push(p),
                    Ok(None) => return None,
                    Err(e) => return Some(e),
                }
            }
        })
        .await
        .expect("the stream ends");
        (all, end)
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn learned_sessions_use_weights_files_and_refuse_bad_ones() {
        let dir = scratch("service-files");
        learn_to_file(
            &options(&dir.join("rot.safetensors"), 10, 300, 1),
            &mut |_| {},
        )
        .unwrap();
        let mut bytes = std::fs::read(dir.join("rot.safetensors")).unwrap();
        let last = bytes.len() - 1;
        bytes[last] ^= 1;
        std::fs::write(dir.join("bad.safetensors"), bytes).unwrap();
        let (server, mut c) = start(&dir).await;
        let info = common::create(&mut c, session(10, true, "rot", false)).await;
        assert_eq!(info.controls, 4);
        assert_eq!(info.commands, "learned:rot");
        for (cells, name, says) in [
            (10, "nope", "no weights"),
            (12, "rot", "cells"),
            (10, "bad", "checksum"),
        ] {
            let e = c
                .create_session(session(cells, true, name, false))
                .await
                .unwrap_err();
            assert_eq!(e.code(), Code::FailedPrecondition, "{e:?}");
            assert!(e.message().contains(says), "{}", e.message());
        }
        server.shutdown().await.unwrap();
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn learn_streams_progress_saves_and_publishes_to_sessions_sharing_the_name() {
        let (dir, server, mut c) = start_in("service-learn").await;
        let a = common::create(&mut c, session(10, true, "", false)).await;
        let p = learn(&mut c, &a.session_id, 2000, "shared").await;
        assert_eq!(p.len(), 5, "4 progress messages and the final one");
        let last = p.last().unwrap();
        assert!(last.done && last.saved_as == "shared" && last.version == 1);
        assert!(p[0].error_mean > last.error_mean, "{p:?}");
        assert!(last.speed_field_deg < 10.0, "{last:?}");
        assert!(last.samples_per_second > 0.0);
        // the file is there, loadable, and a second session reads the same weights by name
        let w = weights::read(&dir.join("shared.safetensors")).unwrap();
        assert_eq!(w.meta.samples, 2000);
        let b = common::create(&mut c, session(10, true, "shared", false)).await;
        assert_eq!(b.commands, "learned:shared");
        let before = info(&mut c, &b.session_id).await;
        // a second learning run on session a publishes version 2: b follows at its next tick
        let p = relearn(&mut c, &a.session_id, 400, "shared").await;
        assert_eq!(p.last().unwrap().version, 2);
        let mut s = common::drive(
            &mut c,
            proto::DriveRequest {
                max_steps: 1,
                ..common::drive_request(&b.session_id, &[0.8, 0.8], &[0.2, 0.2])
            },
        )
        .await;
        while let Ok(Some(_)) = s.message().await {}
        let after = info(&mut c, &b.session_id).await;
        assert_eq!(after.commands_version, before.commands_version + 1);
        assert_ne!(after.command_error, before.command_error);
        // save_as with a bad name is refused up front
        // and so are no samples
        for (samples, save_as) in [(10, "../escape"), (0, "")] {
            let e = c
                .learn(proto::LearnRequest {
                    session_id: a.session_id.clone(),
                    samples,
                    save_as: save_as.into(),
                    ..Default::default()
                })
                .await
                .unwrap_err();
            assert_eq!(
                e.code(),
                Code::InvalidArgument,
                "{save_as:?}, {samples}: {e:?}"
            );
        }
        server.shutdown().await.unwrap();
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn cancelling_learn_keeps_the_weights_learned_so_far() {
        let (dir, server, mut c) = start_in("service-cancel").await;
        let a = common::create(&mut c, session(10, true, "", false)).await;
        let mut s = common::learn(
            &mut c,
            proto::LearnRequest {
                session_id: a.session_id.clone(),
                samples: 1_000_000,
                seed: 1,
                save_as: "partial".into(),
                report_every: 200,
                ..Default::default()
            },
        )
        .await;
        let first = s.message().await.unwrap().unwrap();
        assert_eq!(first.samples_done, 200);
        drop(s); // cancel
                 // the run stops at a sample boundary and saves; wait for the file (bounded)
        let path = dir.join("partial.safetensors");
        let deadline = std::time::Instant::now() + std::time::Duration::from_secs(60);
        let w = loop {
            if let Ok(w) = weights::read(&path) {
                break w;
            }
            assert!(std::time::Instant::now() < deadline, "no weights saved");
            tokio::task::yield_now().await;
            tokio::time::sleep(std::time::Duration::from_millis(20)).await;
        };
        assert!(
            w.meta.samples >= 200 && w.meta.samples < 1_000_000,
            "{}",
            w.meta.samples
        );
        let i = info(&mut c, &a.session_id).await;
        assert_eq!(i.commands, "learned:partial");
        server.shutdown().await.unwrap();
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn closing_a_session_saves_its_running_learn() {
        let (dir, server, mut c) = start_in("service-close-save").await;
        let a = common::create(&mut c, session(10, true, "", false)).await;
        let mut s = common::learn(
            &mut c,
            proto::LearnRequest {
                session_id: a.session_id.clone(),
                samples: 1_000_000,
                seed: 1,
                save_as: "at-close".into(),
                report_every: 200,
                ..Default::default()
            },
        )
        .await;
        let first = s.message().await.unwrap().unwrap();
        assert_eq!(first.samples_done, 200);
        c.close_session(proto::SessionRef {
            session_id: a.session_id.clone(),
        })
        .await
        .unwrap();
        // the run stops at a sample boundary, saves, says so, and the stream ends ABORTED
        let (messages, end) = messages_and_end(&mut s).await;
        let last = messages.last().expect("a final message");
        assert!(last.done && last.saved_as == "at-close", "{last:?}");
        assert!(last.save_error.is_empty(), "{last:?}");
        assert_eq!(end.map(|e| e.code()), Some(Code::Aborted));
        let w = weights::read(&dir.join("at-close.safetensors")).unwrap();
        assert!(
            w.meta.samples >= 200 && w.meta.samples < 1_000_000,
            "{}",
            w.meta.samples
        );
        // the saved weights serve a new session by name
        let b = common::create(&mut c, session(10, true, "at-close", false)).await;
        assert_eq!(b.commands, "learned:at-close");
        server.shutdown().await.unwrap();
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn save_as_keeps_existing_weights_unless_asked_to_overwrite() {
        let (dir, server, mut c) = start_in("service-overwrite").await;
        let a = common::create(&mut c, session(10, true, "", false)).await;
        let p = learn(&mut c, &a.session_id, 400, "kept").await;
        assert_eq!(p.last().unwrap().version, 1);
        let path = dir.join("kept.safetensors");
        let before = std::fs::read(&path).unwrap();
        // a name that exists: refused before any work, the file untouched
        let e = c
            .learn(proto::LearnRequest {
                seed: 9,
                ..learn_request(&a.session_id, 400, "kept")
            })
            .await
            .unwrap_err();
        assert_eq!(e.code(), Code::AlreadyExists, "{e:?}");
        assert!(
            e.message().contains("kept") && e.message().contains("overwrite"),
            "{}",
            e.message()
        );
        assert_eq!(std::fs::read(&path).unwrap(), before);
        // a file put there by hand counts as existing too
        std::fs::copy(&path, dir.join("by-hand.safetensors")).unwrap();
        let e = c
            .learn(learn_request(&a.session_id, 400, "by-hand"))
            .await
            .unwrap_err();
        assert_eq!(e.code(), Code::AlreadyExists, "{e:?}");
        // asked to: replaced, published as version 2
        let p = relearn(&mut c, &a.session_id, 800, "kept").await;
        let last = p.last().unwrap();
        assert!(last.saved_as == "kept" && last.version == 2, "{last:?}");
        assert_eq!(weights::read(&path).unwrap().meta.samples, 800);
        server.shutdown().await.unwrap();
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn the_number_of_weights_names_is_bounded() {
        let dir = scratch("service-names");
        let mut config = ServiceConfig::default();
        config.limits.max_weights_names = 2;
        let (server, mut c) =
            common::start(config, Arc::new(WeightsDir::open(&dir).unwrap())).await;
        let a = common::create(&mut c, session(10, true, "", false)).await;
        for name in ["one", "two"] {
            let p = learn(&mut c, &a.session_id, 200, name).await;
            assert_eq!(p.last().unwrap().saved_as, name);
        }
        // a third name: refused before any work, naming the limit
        let e = c
            .learn(learn_request(&a.session_id, 200, "three"))
            .await
            .unwrap_err();
        assert_eq!(e.code(), Code::ResourceExhausted, "{e:?}");
        assert!(e.message().contains("max_weights_names"), "{}", e.message());
        assert!(!dir.join("three.safetensors").exists());
        // replacing a name adds none
        let p = relearn(&mut c, &a.session_id, 200, "two").await;
        assert_eq!(p.last().unwrap().version, 2);
        // a name removed from the directory gives its place back
        std::fs::remove_file(dir.join("one.safetensors")).unwrap();
        let p = learn(&mut c, &a.session_id, 200, "three").await;
        assert_eq!(p.last().unwrap().saved_as, "three");
        server.shutdown().await.unwrap();
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn online_adaptation_follows_the_switch_from_the_linear_to_the_rotation_plant() {
        let (_dir, server, mut c) = start_in("service-adapt").await;
        // weights learned on the linear plant...
        let lin = common::create(&mut c, session(12, false, "", false)).await;
        learn(&mut c, &lin.session_id, 2000, "linear").await;
        // ...drive the rotation plant, adapting while they control
        let rot = common::create(&mut c, session(12, true, "linear", true)).await;
        let e0 = info(&mut c, &rot.session_id).await.command_error.unwrap();
        let corners = [[0.15, 0.15], [0.85, 0.85], [0.15, 0.85], [0.85, 0.15]];
        let mut q = [0.5, 0.5];
        // movements are offered to the adaptation without ever blocking the loop (dropped when it
        // lags), so a loaded machine adapts from fewer of them per drive: drive until enough were
        // adapted (bounded), and judge the error by what was learned, not by the drive count
        for k in 0..64 {
            if k >= 16 && info(&mut c, &rot.session_id).await.adapted_movements >= 700 {
                break;
            }
            let target = corners[k % 4];
            let mut s = common::drive(
                &mut c,
                proto::DriveRequest {
                    max_steps: 400,
                    ..common::drive_request(&rot.session_id, &q, &target)
                },
            )
            .await;
            // a drive may stall while the commands are wrong; the movements still teach
            while let Ok(Some(step)) = s.message().await {
                q = [step.state[0], step.state[1]];
            }
        }
        let after = info(&mut c, &rot.session_id).await;
        assert!(after.adapted_movements > 500, "{after:?}");
        assert!(after.commands.ends_with("+adapting"), "{}", after.commands);
        let e1 = after.command_error.unwrap();
        eprintln!(
            "adaptation: error {e0:.3} -> {e1:.3} after {} movements, {} refreshes",
            after.adapted_movements, after.commands_version
        );
        assert!(e1 < 0.7 * e0, "error {e0} -> {e1}");
        server.shutdown().await.unwrap();
    }
}
