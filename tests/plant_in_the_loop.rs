//! Plant in the loop over shared memory: the real `neuropilot plant` process on one side, the
//! bridge and a prewired controller on the other. Service names are unique per test (pid and a
//! counter), so the tests run in parallel. Nothing here sleeps to synchronise: every wait is on an
//! event with a deadline.

mod common;

use neuropilot::model::closed_loop::{drive, Controller, DriveOptions, Outcome};
use neuropilot::model::control::PrewiredCommands;
use neuropilot::model::grid::{Discretization, Lattice};
use neuropilot::model::obstacles::Obstacles;
use neuropilot::model::plant::{Plant, RotationPlant};
use neuropilot::shm::wire::{self, status, NodeLiveness};
use neuropilot::shm::{BridgeConfig, ControllerHandler, LinkEvent, PlantLink, ShmError};
use std::f64::consts::FRAC_PI_2;
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

const START: [f64; 2] = [0.9, 0.9];
const TARGET: [f64; 2] = [0.1, 0.1];
const DT: f64 = 0.01;

fn unique(tag: &str) -> String {
    static N: AtomicUsize = AtomicUsize::new(0);
    format!(
        "test-{}-{}-{tag}",
        std::process::id(),
        N.fetch_add(1, Ordering::Relaxed)
    )
}

/// A plant process, killed when dropped.
struct PlantProc(Option<Child>);

impl PlantProc {
    fn spawn(name: &str, start: &[f64], extra: &[&str]) -> PlantProc {
        let start = format!("{},{}", start[0], start[1]);
        let child = Command::new(env!("CARGO_BIN_EXE_neuropilot"))
            .args([
                "plant", "--name", name, "--model", "rotation", "--start", &start,
            ])
            .args(["--dt", &DT.to_string()])
            .args(extra)
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .expect("spawning neuropilot plant");
        PlantProc(Some(child))
    }

    fn kill(&mut self) {
        if let Some(c) = self.0.as_mut() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }

    /// Waits (bounded) for the process to exit and returns its JSON report.
    fn report(mut self, within: Duration) -> serde_json::Value {
        let child = self.0.take().unwrap();
        let pid = child.id();
        let (tx, rx) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            let _ = tx.send(child.wait_with_output());
        });
        let Ok(out) = rx.recv_timeout(within) else {
            let _ = Command::new("kill").args(["-9", &pid.to_string()]).status();
            panic!("plant did not exit within {within:?}");
        };
        let out = out.unwrap();
        assert!(out.status.success(), "plant exited with {}", out.status);
        let text = String::from_utf8_lossy(&out.stdout);
        serde_json::from_str(text.trim()).unwrap_or_else(|e| panic!("report {text:?}: {e}"))
    }
}

impl Drop for PlantProc {
    fn drop(&mut self) {
        self.kill();
    }
}

fn plant() -> Arc<dyn Plant> {
    Arc::new(RotationPlant::new(FRAC_PI_2).unwrap())
}

fn controller() -> Controller {
    let l: Arc<dyn Discretization> = Arc::new(Lattice::unit(2, 20).unwrap());
    let obs = Obstacles::none(l.as_ref());
    Controller::new(
        l,
        obs,
        Arc::new(PrewiredCommands::new(plant())),
        // the service's defaults are the engineered preset's
        neuropilot::model::preset::Preset::Engineered.controller_config(),
    )
    .unwrap()
}

fn cfg() -> BridgeConfig {
    BridgeConfig {
        fault_timeout: Duration::from_millis(400),
        liveness_interval: Duration::from_millis(40),
        attach_timeout: Duration::from_secs(10),
        channel_capacity: 4096,
        max_control_norm: neuropilot::shm::link::DEFAULT_MAX_CONTROL_NORM,
    }
}

/// Reads events until the link finishes; returns the steps seen and the last state.
fn run_to_finish(link: &mut PlantLink, within: Duration) -> (u64, Vec<f64>, bool) {
    let deadline = Instant::now() + within;
    let mut last = vec![];
    let mut reached = false;
    loop {
        let left = deadline.saturating_duration_since(Instant::now());
        match link.blocking_recv_timeout(left) {
            Ok(Some(LinkEvent::Step(s))) => {
                last = s.state.state().to_vec();
                reached |= s.reached;
            }
            Ok(Some(LinkEvent::Finished { steps })) => return (steps, last, reached),
            Ok(Some(other)) => panic!("unexpected {other:?}"),
            Ok(None) => panic!("link closed without finishing"),
            Err(_) => panic!("no finish within {within:?}"),
        }
    }
}

#[test]
fn the_bridge_drives_the_plant_process_to_the_target_reproducibly() {
    let name = unique("reach");
    let proc = PlantProc::spawn(&name, &START, &["--exit-when-reached"]);
    let handler = ControllerHandler::new(controller(), &TARGET).unwrap();
    let mut link = PlantLink::attach_with_handler(&name, cfg(), handler).unwrap();
    assert_eq!((link.info().dim, link.info().controls), (2, 4));
    let (steps, _, reached) = run_to_finish(&mut link, Duration::from_secs(60));
    assert!(reached);
    let report = proc.report(Duration::from_secs(10));
    assert_eq!(report["exit"], "reached");
    let fin: Vec<f64> = serde_json::from_value(report["state"].clone()).unwrap();
    assert!(
        ((fin[0] - 0.1).powi(2) + (fin[1] - 0.1).powi(2)).sqrt() < 0.05,
        "{fin:?}"
    );

    // lock-step over shared memory is the library's closed loop, step for step
    let mut c = controller();
    let opts = DriveOptions {
        dt: DT,
        ..DriveOptions::default()
    };
    let t = drive(&mut c, plant().as_ref(), &START, &TARGET, &opts).unwrap();
    assert_eq!(t.outcome, Some(Outcome::Reached));
    assert_eq!(
        steps as usize,
        t.steps() + 1,
        "one tick per state, the last one says reached"
    );
    let lib_final = t.states.last().unwrap();
    assert!((lib_final[0] - fin[0]).abs() < 1e-12 && (lib_final[1] - fin[1]).abs() < 1e-12);
    assert_eq!(report["steps"].as_u64().unwrap() as usize, t.steps());
}

#[test]
fn a_killed_plant_is_noticed_within_the_bound_and_a_restarted_one_finishes() {
    let name = unique("kill");
    let mut proc = PlantProc::spawn(&name, &START, &[]);
    let handler = ControllerHandler::new(controller(), &TARGET).unwrap();
    let bridge = cfg();
    let mut link = PlantLink::attach_with_handler(&name, bridge, handler).unwrap();
    let first_pid = link.info().pid;
    let deadline = Instant::now() + Duration::from_secs(30);
    let mut last = vec![];
    let mut seen = 0;
    while seen < 40 {
        match link.blocking_recv_timeout(deadline - Instant::now()) {
            Ok(Some(LinkEvent::Step(s))) => {
                seen += 1;
                last = s.state.state().to_vec();
            }
            other => panic!("expected steps, got {other:?}"),
        }
    }
    proc.kill();
    let killed = Instant::now();
    let fault = loop {
        match link.blocking_recv_timeout(Duration::from_secs(5)) {
            Ok(Some(LinkEvent::Step(s))) => last = s.state.state().to_vec(),
            Ok(Some(LinkEvent::Fault(f))) => break f,
            other => panic!("expected a fault, got {other:?}"),
        }
    };
    let noticed = killed.elapsed();
    println!("fault after {noticed:?}: {fault}");
    assert!(fault.is_unavailable());
    assert!(
        matches!(fault, ShmError::PlantDied { pid, .. } if pid == first_pid),
        "{fault:?}"
    );
    assert!(
        noticed <= bridge.fault_timeout + Duration::from_millis(200),
        "noticed after {noticed:?}"
    );
    assert!(link.is_closed());
    let sent = link.controls_sent();
    assert!(matches!(
        link.blocking_recv_timeout(Duration::from_secs(5)),
        Ok(None)
    ));
    assert_eq!(link.controls_sent(), sent, "no command after the fault");
    drop(link);

    // the plant comes back where it was
    let proc = PlantProc::spawn(&name, &last, &["--exit-when-reached"]);
    let handler = ControllerHandler::new(controller(), &TARGET).unwrap();
    let mut link = PlantLink::attach_with_handler(&name, bridge, handler).unwrap();
    assert_ne!(link.info().pid, first_pid);
    assert_eq!(link.info().first.state(), last.as_slice());
    let (_, _, reached) = run_to_finish(&mut link, Duration::from_secs(60));
    assert!(reached);
    let report = proc.report(Duration::from_secs(10));
    assert_eq!(report["exit"], "reached");
}

#[test]
fn the_plant_holds_still_when_the_controller_goes_silent() {
    let name = unique("hold");
    let _proc = PlantProc::spawn(
        &name,
        &START,
        &["--rate", "200", "--controller-timeout", "0.1"],
    );
    let mut watch = PlantLink::observe(&name, cfg()).unwrap();
    let handler = ControllerHandler::new(controller(), &TARGET)
        .unwrap()
        .keep_going();
    let mut link = PlantLink::attach_with_handler(&name, cfg(), handler).unwrap();
    let deadline = Instant::now() + Duration::from_secs(30);
    let mut steps = 0;
    while steps < 30 {
        match link.blocking_recv_timeout(deadline - Instant::now()) {
            Ok(Some(LinkEvent::Step(_))) => steps += 1,
            other => panic!("expected steps, got {other:?}"),
        }
    }
    // the watcher saw the plant move under control…
    let deadline = Instant::now() + Duration::from_secs(10);
    loop {
        match watch.blocking_recv_timeout(deadline - Instant::now()) {
            Ok(Some(LinkEvent::State(s))) if !s.has(status::HOLDING) && s.state() != START => break,
            Ok(Some(LinkEvent::State(_))) => {}
            other => panic!("expected states, got {other:?}"),
        }
    }
    drop(link); // …then the controller goes silent
    let held = loop {
        match watch.blocking_recv_timeout(deadline - Instant::now()) {
            Ok(Some(LinkEvent::State(s)))
                if s.has(status::HOLDING) && !s.has(status::HEARTBEAT) =>
            {
                break s
            }
            Ok(Some(LinkEvent::State(_))) => {}
            other => panic!("expected states, got {other:?}"),
        }
    };
    let mut more = 0;
    while more < 20 {
        match watch.blocking_recv_timeout(Duration::from_secs(5)) {
            Ok(Some(LinkEvent::State(s))) => {
                assert!(s.has(status::HOLDING), "{s:?}");
                assert_eq!(s.state(), held.state(), "holding still");
                if s.seq > held.seq {
                    more += 1; // real time: the plant keeps stepping, with zero control
                }
            }
            other => panic!("expected states, got {other:?}"),
        }
    }
}

#[tokio::test]
async fn async_code_drives_the_plant_through_channels() {
    let name = unique("async");
    let proc = PlantProc::spawn(&name, &START, &["--exit-when-reached"]);
    let n2 = name.clone();
    let mut link = tokio::task::spawn_blocking(move || PlantLink::attach(&n2, cfg()))
        .await
        .unwrap()
        .unwrap();
    let tx = link.control_sender().unwrap();
    let mut c = controller();
    c.set_target(&TARGET).unwrap();
    let mut steps = 0;
    loop {
        let ev = tokio::time::timeout(Duration::from_secs(10), link.recv())
            .await
            .expect("a state within 10 s")
            .expect("link open");
        let LinkEvent::State(s) = ev else {
            panic!("unexpected {ev:?}")
        };
        let tick = c.tick(s.state(), None).unwrap();
        if tick.reached {
            tx.send_flagged(s.seq, &[0.0; 4], neuropilot::shm::wire::flags::REACHED, 0)
                .unwrap();
            break;
        }
        tx.send(s.seq, &tick.control).unwrap();
        steps += 1;
        assert!(steps < 5000);
    }
    let report = tokio::task::spawn_blocking(move || proc.report(Duration::from_secs(10)))
        .await
        .unwrap();
    assert_eq!(report["exit"], "reached");
    assert_eq!(report["steps"].as_u64().unwrap(), steps);
    // the plant's exit notice closes the link with a typed fault
    let ev = tokio::time::timeout(Duration::from_secs(5), link.recv())
        .await
        .unwrap();
    assert!(
        matches!(ev, Some(LinkEvent::Fault(ShmError::PlantStopped { .. }))),
        "{ev:?}"
    );
    assert!(tx.send(0, &[0.0; 4]).is_err(), "no commands after a fault");
}

#[test]
fn bad_names_missing_and_duplicate_plants_are_typed_errors() {
    assert!(matches!(
        PlantLink::attach("no/slashes", cfg()),
        Err(ShmError::InvalidName { .. })
    ));
    let quick = BridgeConfig {
        attach_timeout: Duration::from_millis(200),
        ..cfg()
    };
    let err = PlantLink::attach(&unique("nobody"), quick).err().unwrap();
    assert!(matches!(err, ShmError::PlantNotFound { .. }), "{err:?}");
    assert!(err.is_unavailable());

    let out = Command::new(env!("CARGO_BIN_EXE_neuropilot"))
        .args(["plant", "--name", "a b", "--start", "0.5,0.5"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("invalid plant name"));

    let name = unique("dup");
    let _first = PlantProc::spawn(&name, &START, &[]);
    let link = PlantLink::observe(&name, cfg()).unwrap(); // the first one is up
    let handler = ControllerHandler::new(controller(), &TARGET)
        .unwrap()
        .keep_going();
    let commanding = PlantLink::attach_with_handler(&name, cfg(), handler).unwrap();
    let busy = PlantLink::attach(&name, cfg()).err().unwrap();
    assert!(matches!(busy, ShmError::PlantBusy { .. }), "{busy:?}");
    drop(commanding);
    let out = Command::new(env!("CARGO_BIN_EXE_neuropilot"))
        .args(["plant", "--name", &name, "--start", "0.5,0.5"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(
        String::from_utf8_lossy(&out.stderr).contains("already running"),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    drop(link);
}

#[test]
fn stale_resources_of_a_killed_plant_are_removed_when_a_plant_starts() {
    let name = unique("stale");
    let node = format!("neuropilot-plant/{name}");
    let mut first = PlantProc::spawn(&name, &START, &[]);
    let pid = PlantLink::observe(&name, cfg()).unwrap().info().pid;
    first.kill(); // SIGKILL: the node's resources stay behind
    let state = wire::node_liveness(&node, pid, false).unwrap();
    // (another test's plant may already have cleaned it up: both are fine here)
    assert!(
        matches!(state, NodeLiveness::Dead | NodeLiveness::Gone),
        "{state:?}"
    );
    let _second = PlantProc::spawn(&name, &START, &[]);
    let _up = PlantLink::observe(&name, cfg()).unwrap();
    assert_eq!(
        wire::node_liveness(&node, pid, false).unwrap(),
        NodeLiveness::Gone
    );
}

#[test]
fn the_demo_reaches_the_target_around_the_obstacle_and_writes_its_files() {
    let out = std::env::temp_dir().join(unique("demo"));
    let run = Command::new(env!("CARGO_BIN_EXE_neuropilot"))
        .args(["demo", "--quiet", "--out"])
        .arg(&out)
        .output()
        .unwrap();
    assert!(
        run.status.success(),
        "{}",
        String::from_utf8_lossy(&run.stderr)
    );
    for f in ["trajectory.csv", "demo.png", "summary.json"] {
        assert!(out.join(f).is_file(), "{f}");
    }
    let s: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("summary.json")).unwrap()).unwrap();
    assert_eq!(s["reached"], true);
    assert_eq!(s["entered_obstacle"], false);
    assert!(s["path_length"].as_f64().unwrap() > s["straight_line"].as_f64().unwrap());
    let _ = std::fs::remove_dir_all(&out);
}

// ---- through the gRPC service: Drive.shm_plant, faults, Learn against the process ----

mod through_the_service {
    use super::*;
    use common::Client;
    use neuropilot::client::{rotation_plant, session};
    use neuropilot::grpc::proto;
    use neuropilot::grpc::RunningServer;
    use neuropilot::service::{MemoryWeights, ServiceConfig};
    use tonic::Code;

    fn config() -> ServiceConfig {
        let mut c = ServiceConfig::default();
        c.runtime.shm_fault_timeout_ms = 400;
        c.runtime.shm_liveness_ms = 40;
        c.runtime.shm_attach_timeout_ms = 10_000;
        c
    }

    async fn server() -> (RunningServer, Client) {
        common::start(config(), Arc::new(MemoryWeights::new())).await
    }

    fn create(cells: u32, adapt: bool) -> proto::CreateSessionRequest {
        proto::CreateSessionRequest {
            controller: Some(proto::ControllerSpec {
                adapt,
                ..Default::default()
            }),
            ..session(common::square(cells), rotation_plant(FRAC_PI_2))
        }
    }

    fn drive_req(id: &str, plant: &str) -> proto::DriveRequest {
        proto::DriveRequest {
            session_id: id.into(),
            target: TARGET.to_vec(),
            shm_plant: plant.into(),
            ..Default::default()
        }
    }

    /// Drives the plant process to the end of the stream; whether the last step reached.
    async fn drive_to_the_end(c: &mut Client, session: &str, plant: &str) -> bool {
        let mut stream = common::drive(c, drive_req(session, plant)).await;
        let mut reached = false;
        while let Some(step) = stream.message().await.unwrap() {
            reached = step.reply.unwrap().reached;
        }
        reached
    }

    /// A plant process (exits when reached), a server, a 20×20 session and its `Drive` towards
    /// `TARGET` over shared memory.
    async fn attached(
        tag: &str,
    ) -> (
        PlantProc,
        RunningServer,
        Client,
        String,
        tonic::Streaming<proto::DriveStep>,
    ) {
        let name = unique(tag);
        let plant = PlantProc::spawn(&name, &START, &["--exit-when-reached"]);
        let (server, mut c) = server().await;
        let info = common::create(&mut c, create(20, false)).await;
        let stream = common::drive(&mut c, drive_req(&info.session_id, &name)).await;
        (plant, server, c, info.session_id, stream)
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn a_session_drives_the_plant_process_over_shared_memory_and_grpc_watches() {
        let (proc_, server, _c, _session, mut stream) = attached("grpc-drive").await;
        let (mut steps, mut last) = (0u64, None);
        while let Some(step) = stream.message().await.unwrap() {
            steps += 1;
            last = Some(step);
        }
        let last = last.expect("steps were streamed");
        let reply = last.reply.unwrap();
        assert!(reply.reached, "the last step says reached");
        assert!(reply.timings.unwrap().discretizing_ns > 0);
        assert!(steps > 20, "{steps} steps");
        let report = proc_.report(Duration::from_secs(10));
        assert_eq!(report["exit"], "reached");
        let fin: Vec<f64> = serde_json::from_value(report["state"].clone()).unwrap();
        let d = ((fin[0] - TARGET[0]).powi(2) + (fin[1] - TARGET[1]).powi(2)).sqrt();
        assert!(d < 0.05, "the plant process ended {d} from the target");
        server.shutdown().await.unwrap();
    }

    /// While a plant process holds the session's layers (the bridge drives them on its own
    /// thread), the session still answers StreamControl ticks, the same as the library's.
    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn a_session_attached_to_a_plant_still_answers_stream_control() {
        let (_proc, server, c, session, mut drive) = attached("grpc-both").await;
        // the link is up once the first step arrives
        let first = drive.message().await.unwrap().expect("a first step");
        assert!(first.shm_published_ns > 0);
        let state = [0.5, 0.8];
        let (tx, mut replies) = common::open_control(
            &mut c.clone(),
            common::tick(&session, 7, &state, &TARGET),
            4,
        )
        .await;
        // a guard against a hang, not a synchronisation: the reply comes within a few ticks
        let reply = tokio::time::timeout(Duration::from_secs(30), replies.message())
            .await
            .expect("StreamControl answered while the plant is attached")
            .unwrap()
            .expect("a reply");
        assert_eq!(reply.seq, 7);
        // the library's controller gives the same control for that state
        let lib = controller().tick(&state, Some(&TARGET)).unwrap();
        for (a, b) in reply.control.iter().zip(&lib.control) {
            assert!(
                (a - b).abs() < 1e-9,
                "service {:?} vs library {:?}",
                reply.control,
                lib.control
            );
        }
        drop(tx);
        let mut reached = false;
        while let Some(step) = drive.message().await.unwrap() {
            reached = step.reply.unwrap().reached;
        }
        assert!(reached, "the plant process reached the target meanwhile");
        server.shutdown().await.unwrap();
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn a_killed_plant_ends_the_stream_with_unavailable_and_a_restarted_one_can_attach() {
        let name = unique("grpc-kill");
        let mut proc_ = PlantProc::spawn(&name, &START, &[]);
        let (server, mut c) = server().await;
        let info = common::create(&mut c, create(20, false)).await;
        let other = common::create(&mut c, create(12, false)).await;
        let mut stream = common::drive(&mut c, drive_req(&info.session_id, &name)).await;
        // a few steps, then the plant dies mid-run
        for _ in 0..5 {
            stream.message().await.unwrap().expect("a step");
        }
        proc_.kill();
        let t0 = Instant::now();
        let err = common::end_of(&mut stream)
            .await
            .expect("the stream ended with an error");
        assert_eq!(err.code(), Code::Unavailable, "{err:?}");
        assert!(
            t0.elapsed() < Duration::from_secs(5),
            "noticed after {:?}",
            t0.elapsed()
        );
        // the server keeps serving others
        let r = common::info(&mut c, &other.session_id).await;
        assert_eq!(r.session_id, other.session_id);
        // restart the plant, attach again, reach the target
        let again = PlantProc::spawn(&name, &START, &["--exit-when-reached"]);
        assert!(drive_to_the_end(&mut c, &info.session_id, &name).await);
        assert_eq!(again.report(Duration::from_secs(10))["exit"], "reached");
        // an absent plant is UNAVAILABLE too (after the attach timeout: make it short)
        server.shutdown().await.unwrap();
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn bad_shm_requests_are_typed_errors() {
        let (server, mut c) = server().await;
        let info = common::create(&mut c, create(12, false)).await;
        let mut bad = drive_req(&info.session_id, "no/such plant");
        let e = c.drive(bad.clone()).await.unwrap_err();
        assert_eq!(e.code(), Code::InvalidArgument, "{e:?}");
        bad.shm_plant = unique("ok");
        bad.target = vec![f64::NAN, 0.1];
        let e = c.drive(bad).await.unwrap_err();
        assert_eq!(e.code(), Code::InvalidArgument, "{e:?}");
        server.shutdown().await.unwrap();
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn learned_against_the_plant_process_the_controller_drives_it_like_the_prewired_one() {
        let name = unique("grpc-learn");
        let proc_ = PlantProc::spawn(&name, &START, &[]);
        let (server, mut c) = server().await;
        let info = common::create(&mut c, create(10, false)).await;
        let mut progress = common::learn(
            &mut c,
            proto::LearnRequest {
                session_id: info.session_id.clone(),
                samples: 1500,
                seed: 3,
                shm_plant: name.clone(),
                report_every: 500,
                ..Default::default()
            },
        )
        .await;
        let reports = common::progress(&mut progress).await;
        let last = reports.last().unwrap();
        assert!(last.done);
        assert_eq!(last.samples_done, 1500);
        assert!(reports[0].error_mean > last.error_mean, "{reports:?}");
        // the tolerance: the speed fields of learned and prewired agree within 10 degrees
        assert!(last.speed_field_deg < 10.0, "{} deg", last.speed_field_deg);
        let s = common::info(&mut c, &info.session_id).await;
        assert_eq!(s.commands, "learn-rpc");
        assert!(s.command_error.unwrap() < 0.2, "{:?}", s.command_error);
        drop(proc_);
        // and the learned controller drives the plant process to the target
        let proc_ = PlantProc::spawn(&name, &START, &["--exit-when-reached"]);
        assert!(drive_to_the_end(&mut c, &info.session_id, &name).await);
        assert_eq!(proc_.report(Duration::from_secs(10))["exit"], "reached");
        server.shutdown().await.unwrap();
    }
}

#[test]
fn a_handler_stuck_in_a_call_shows_as_a_wedged_link() {
    // the handler answers for a while (the link is alive), then blocks until released: the link
    // must say it is stuck, which is what lets a drive end without the bridge's last event
    let name = unique("stuck");
    let _proc = PlantProc::spawn(&name, &START, &["--rate", "200"]);
    let (release_tx, release_rx) = std::sync::mpsc::channel::<()>();
    let (stuck_tx, stuck_rx) = std::sync::mpsc::channel::<()>();
    let (alive_tx, alive_rx) = std::sync::mpsc::channel::<()>();
    let started = Instant::now();
    let mut answered = 0u32;
    let handler = move |state: &wire::PlantState| -> Result<neuropilot::shm::Reply, neuropilot::shm::HandlerError> {
        answered += 1;
        if answered == 50 {
            let _ = alive_tx.send(());
        }
        if started.elapsed() < Duration::from_millis(1500) || answered < 100 {
            return Ok(neuropilot::shm::Reply {
                control: vec![0.0; state.controls as usize],
                reached: false,
                finish: false,
                distance: 1.0,
                layers_ns: [0; 3],
            });
        }
        let _ = stuck_tx.send(());
        let _ = release_rx.recv();
        Err("released".into())
    };
    let link = PlantLink::attach_with_handler(&name, cfg(), handler).unwrap();
    alive_rx
        .recv_timeout(Duration::from_secs(30))
        .expect("the handler answered 50 states");
    // answering states at 200 Hz for over a second: not stuck by any bound over a second
    assert!(!link.wedged(Duration::from_secs(1)), "a working link");
    stuck_rx
        .recv_timeout(Duration::from_secs(30))
        .expect("the handler got stuck");
    let deadline = Instant::now() + Duration::from_secs(30);
    while !link.wedged(Duration::from_millis(300)) {
        assert!(Instant::now() < deadline, "a stuck handler never showed");
        std::thread::sleep(Duration::from_millis(10));
    }
    release_tx.send(()).unwrap();
    drop(link);
}

/// Every control sent to a plant has its norm bounded: a controller asking for a huge control
/// sends one scaled down to `max_control_norm`, in the same direction, counted; one within the
/// bound goes out unchanged.
#[test]
fn controls_sent_to_a_plant_are_scaled_down_to_the_norm_bound() {
    let name = unique("bound");
    let _proc = PlantProc::spawn(&name, &START, &[]);
    let bridge = BridgeConfig {
        max_control_norm: 2.0,
        ..cfg()
    };
    let mut k = 0;
    let handler = move |_: &wire::PlantState| {
        k += 1;
        // odd states get a control 50 times too long, even ones one inside the bound
        let control = if k % 2 == 1 {
            vec![60.0, 0.0, 80.0, 0.0]
        } else {
            vec![0.3, 0.0, 0.4, 0.0]
        };
        Ok(neuropilot::shm::Reply {
            control,
            reached: false,
            finish: k == 6,
            distance: 1.0,
            layers_ns: [0; 3],
        })
    };
    let mut link = PlantLink::attach_with_handler(&name, bridge, handler).unwrap();
    let mut sent = vec![];
    loop {
        match link.blocking_recv_timeout(Duration::from_secs(30)) {
            Ok(Some(LinkEvent::Step(s))) => sent.push(s.control.control().to_vec()),
            Ok(Some(LinkEvent::Finished { .. })) => break,
            other => panic!("expected steps, got {other:?}"),
        }
    }
    assert_eq!(sent.len(), 6);
    for (i, u) in sent.iter().enumerate() {
        if i % 2 == 0 {
            assert!(
                (u[0] - 1.2).abs() < 1e-12 && (u[2] - 1.6).abs() < 1e-12,
                "{u:?}"
            );
        } else {
            assert_eq!(u, &vec![0.3, 0.0, 0.4, 0.0]);
        }
    }
    assert_eq!(link.bounded_controls(), 3);
}

/// However many controllers attach to one plant at the same moment, exactly one commands it:
/// the control service takes one publisher, so the check cannot be raced.
#[test]
fn controllers_attaching_at_once_get_one_commanding_link() {
    let name = unique("race");
    let _proc = PlantProc::spawn(&name, &START, &[]);
    drop(PlantLink::observe(&name, cfg()).unwrap()); // the plant is up
    for _round in 0..3 {
        let gate = Arc::new(std::sync::Barrier::new(6));
        let tries: Vec<_> = (0..6)
            .map(|_| {
                let (name, gate) = (name.clone(), gate.clone());
                std::thread::spawn(move || {
                    gate.wait();
                    PlantLink::attach(&name, cfg())
                })
            })
            .collect();
        let results: Vec<_> = tries.into_iter().map(|t| t.join().unwrap()).collect();
        let commanding = results.iter().filter(|r| r.is_ok()).count();
        assert_eq!(
            commanding,
            1,
            "{:?}",
            results.iter().map(|r| r.as_ref().err()).collect::<Vec<_>>()
        );
        for r in &results {
            if let Err(e) = r {
                assert!(matches!(e, ShmError::PlantBusy { .. }), "{e:?}");
            }
        }
    }
}

/// A plant that got the control for its state but publishes only heartbeats of that state ends
/// the link with `PlantStalled` (UNAVAILABLE in the service) after the fault timeout, though it
/// is alive and never silent; a plant that heartbeats while it waits for a slow controller is not
/// at fault, and its drive goes on.
#[test]
fn a_plant_that_heartbeats_but_never_advances_is_stalled_and_a_waiting_one_is_not() {
    use neuropilot::shm::wire::{PlantState, ServiceNames};
    let name = unique("stalled");
    let names = ServiceNames::new(&name).unwrap();
    let stop = Arc::new(std::sync::atomic::AtomicBool::new(false));
    // a fake plant in this process: its first state, then heartbeats of it every 10 ms, whatever
    // control comes
    let fake = {
        let (names, stop) = (names.clone(), stop.clone());
        std::thread::spawn(move || {
            let node = wire::create_node(&names.plant_node, false).unwrap();
            let state = wire::publisher::<PlantState>(&node, &names.state).unwrap();
            let wake = wire::notifier(&node, &names.from_plant).unwrap();
            let _control = wire::subscriber::<wire::ControlMsg>(&node, &names.control).unwrap();
            let mut msg = PlantState {
                pid: std::process::id(),
                dim: 2,
                controls: 4,
                ..PlantState::ZERO
            };
            msg.state[..2].copy_from_slice(&START);
            while !stop.load(Ordering::Acquire) {
                msg.timestamp_ns = wire::monotonic_ns();
                wire::send(&state, &wake, wire::EVENT_STATE, msg).unwrap();
                msg.status = status::HEARTBEAT;
                std::thread::sleep(Duration::from_millis(10));
            }
        })
    };
    let handler = ControllerHandler::new(controller(), &TARGET)
        .unwrap()
        .keep_going();
    let t0 = Instant::now();
    let mut link = PlantLink::attach_with_handler(&name, cfg(), handler).unwrap();
    let end = loop {
        match link.blocking_recv_timeout(Duration::from_secs(30)) {
            Ok(Some(LinkEvent::Step(s))) => assert_eq!(s.state.seq, 0, "one state, answered once"),
            Ok(Some(LinkEvent::Fault(e))) => break e,
            other => panic!("expected a fault, got {other:?}"),
        }
    };
    assert!(
        matches!(end, ShmError::PlantStalled { seq: 0, .. }),
        "{end:?}"
    );
    assert!(end.is_unavailable());
    assert!(t0.elapsed() >= cfg().fault_timeout);
    stop.store(true, Ordering::Release);
    fake.join().unwrap();

    // a real plant whose controller takes longer than the fault timeout over its first state
    let name = unique("waiting");
    let _proc = PlantProc::spawn(&name, &START, &["--exit-when-reached"]);
    let mut inner = ControllerHandler::new(controller(), &TARGET).unwrap();
    let mut first = true;
    let slow = move |s: &wire::PlantState| {
        if std::mem::take(&mut first) {
            std::thread::sleep(cfg().fault_timeout + Duration::from_millis(200));
        }
        neuropilot::shm::ControlHandler::on_state(&mut inner, s)
    };
    let mut link = PlantLink::attach_with_handler(&name, cfg(), slow).unwrap();
    let (_, _, reached) = run_to_finish(&mut link, Duration::from_secs(60));
    assert!(reached);
}

/// iceoryx2's files live in a directory private to the user: `NEUROPILOT_SHM_DIR` moves it (for
/// the server, `neuropilot plant` and the Python plant alike), a directory others may write is
/// made private, and one of another user is refused with a word on the setting.
#[test]
fn the_shared_memory_directory_is_private_to_its_user() {
    use std::os::unix::fs::{MetadataExt, PermissionsExt};
    let dir = std::env::temp_dir().join(format!("np-shm-dir-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir(&dir).unwrap();
    std::fs::set_permissions(&dir, std::fs::Permissions::from_mode(0o777)).unwrap();
    let plant = |name: &str| {
        Command::new(env!("CARGO_BIN_EXE_neuropilot"))
            .args([
                "plant",
                "--name",
                name,
                "--start",
                "0.5,0.5",
                "--rate",
                "200",
                "--max-steps",
                "10",
            ])
            .env(wire::SHM_DIR_ENV, &dir)
            .output()
            .unwrap()
    };
    let out = plant(&unique("private"));
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let meta = std::fs::metadata(&dir).unwrap();
    assert_eq!(meta.mode() & 0o777, 0o700, "made private");
    assert!(
        dir.join("services").is_dir() && dir.join("nodes").is_dir(),
        "iceoryx2's files are there"
    );
    // a directory of another user (only root can make one here)
    // SAFETY: geteuid has no preconditions
    if unsafe { libc::geteuid() } == 0 {
        std::os::unix::fs::chown(&dir, Some(65534), Some(65534)).unwrap();
        let out = plant(&unique("foreign"));
        assert!(!out.status.success());
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(
            err.contains(wire::SHM_DIR_ENV) && err.contains("not a directory of this user"),
            "{err}"
        );
    }
    let _ = std::fs::remove_dir_all(&dir);
}
