//! The service end to end: a real server in-process on port 0, real gRPC clients.
//!
//! Every RPC, every error code, 64 concurrent streaming sessions, a client that disconnects
//! mid-stream, a session closed while streaming, shutdown while streaming. Waits are on events
//! (replies, stream ends, the server task), or bounded polls of server state — never fixed sleeps.

use neuropilot::grpc::proto::controller_client::ControllerClient;
use neuropilot::grpc::proto::{self, ControlRequest};
mod common;

use neuropilot::model::closed_loop::{Controller, ControllerConfig, Tick};
use neuropilot::model::control::{CommandTable, PrewiredCommands};
use neuropilot::model::grid::Lattice;
use neuropilot::model::obstacles::Obstacles;
use neuropilot::model::plant::{rk4_step, Plant, RotationPlant};
use neuropilot::model::preset::Preset;
use neuropilot::service::{MemoryWeights, NoWeights, ServiceConfig};
use std::f64::consts::FRAC_PI_2;
use std::future::Future;
use std::sync::Arc;
use std::time::Duration;
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tokio_stream::StreamExt;
use tonic::transport::Channel;
use tonic::Code;

use common::{start, tick, Client};

use common::square as world;

fn rotation() -> proto::PlantSpec {
    neuropilot::client::rotation_plant(FRAC_PI_2)
}

use neuropilot::client::{paper_plant as linear, session as create_req};

fn ball(center: [f64; 2], radius: f64) -> proto::Obstacle {
    neuropilot::client::ball(&center, radius)
}

/// A wall at x in [0.45, 0.55] across the whole square: two components of free space.
fn wall() -> proto::Obstacle {
    neuropilot::client::boxed(&[0.45, -0.1], &[0.55, 1.1])
}

fn sref(id: &str) -> proto::SessionRef {
    proto::SessionRef {
        session_id: id.into(),
    }
}

/// An open StreamControl stream.
struct Stream {
    tx: mpsc::Sender<ControlRequest>,
    rx: tonic::Streaming<proto::ControlReply>,
}

impl Stream {
    async fn open(client: &mut Client) -> Stream {
        let (tx, rx) = mpsc::channel(4);
        let rx = client
            .stream_control(ReceiverStream::new(rx))
            .await
            .expect("stream opens")
            .into_inner();
        Stream { tx, rx }
    }

    async fn ask(&mut self, req: ControlRequest) -> Result<proto::ControlReply, tonic::Status> {
        // a stream the server has ended takes no more requests: its status is what comes next
        let _ = self.tx.send(req).await;
        match self.rx.next().await {
            Some(r) => r,
            None => Err(tonic::Status::unknown("stream ended without status")),
        }
    }
}

/// Ticks `lib` and the stream's session (whose controller is meant to be the same) through
/// `states` towards `target` (sent with the first tick only); their controls agree. The replies
/// and the library's ticks, for further checks.
async fn ticks_like_the_library(
    s: &mut Stream,
    lib: &mut Controller,
    id: &str,
    states: &[[f64; 2]],
    target: [f64; 2],
) -> Vec<(proto::ControlReply, Tick)> {
    let mut out = vec![];
    for (seq, q) in states.iter().enumerate() {
        let first = seq == 0;
        let r = s
            .ask(tick(id, seq as u64, q, if first { &target } else { &[] }))
            .await
            .unwrap();
        let t = lib.tick(q, first.then_some(&target[..])).unwrap();
        assert_eq!(r.seq, seq as u64);
        for (a, b) in r.control.iter().zip(&t.control) {
            assert!(
                (a - b).abs() < 1e-6 * (1.0 + b.abs()),
                "{:?} vs {:?}",
                r.control,
                t.control
            );
        }
        out.push((r, t));
    }
    out
}

/// Polls `check` until true, failing after 20 s (waits on server state, not on time).
async fn eventually<F, Fut>(mut check: F)
where
    F: FnMut() -> Fut,
    Fut: Future<Output = bool>,
{
    tokio::time::timeout(Duration::from_secs(20), async {
        while !check().await {
            tokio::task::yield_now().await;
            tokio::time::sleep(Duration::from_millis(2)).await;
        }
    })
    .await
    .expect("condition reached in time");
}

/// Drives the rotation plant with client-side RK4 over one stream until reached.
async fn closed_loop(url: &str, id: &str, cells: u32, start: [f64; 2], target: [f64; 2]) -> usize {
    closed_loop_with(url, id, cells, start, target, None).await
}

/// [`closed_loop`], waiting at `barrier` after the first reply (so that many streams are open at once).
async fn closed_loop_with(
    url: &str,
    id: &str,
    cells: u32,
    start: [f64; 2],
    target: [f64; 2],
    barrier: Option<Arc<tokio::sync::Barrier>>,
) -> usize {
    let plant = RotationPlant::new(FRAC_PI_2).unwrap();
    let mut c = neuropilot::client::Client::connect(url)
        .await
        .expect("connects");
    let mut s = c.open_stream(id).await.expect("stream opens");
    let dt = 0.25 / cells as f64;
    let mut q = start.to_vec();
    let mut next = vec![0.0; 2];
    for seq in 0..2000u64 {
        let r = s
            .tick(&q, (seq == 0).then_some(&target[..]), None)
            .await
            .expect("reply");
        assert_eq!(r.seq, seq, "replies come in order");
        if seq == 0 {
            if let Some(b) = &barrier {
                b.wait().await;
            }
        }
        if r.reached {
            return seq as usize;
        }
        rk4_step(&plant, &q, &r.control, dt, &mut next);
        std::mem::swap(&mut q, &mut next);
    }
    panic!("closed loop over gRPC did not reach the target");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_rpc_and_the_paper_closed_loop() {
    let (server, mut c) = start(ServiceConfig::default(), Arc::new(NoWeights)).await;

    // CreateSession / GetSession / ListSessions
    let info = common::create(&mut c, create_req(world(32), rotation())).await;
    assert_eq!(info.dimensions, 2);
    assert_eq!(info.controls, 4);
    assert_eq!(info.neurons, 1024);
    assert_eq!(info.active_neurons, 1024);
    assert_eq!(info.interneurons, 2 * (2 * 32 * 31));
    let got = common::info(&mut c, &info.session_id).await;
    assert_eq!(got.session_id, info.session_id);
    let list = c
        .list_sessions(proto::ListSessionsRequest {})
        .await
        .unwrap()
        .into_inner();
    assert_eq!(list.sessions.len(), 1);

    // StreamControl: the server's ticks are exactly the library's Controller ticks
    let disc = Arc::new(Lattice::new(&[0.0, 0.0], &[1.0, 1.0], &[32, 32], false).unwrap());
    let plant: Arc<dyn Plant> = Arc::new(RotationPlant::new(FRAC_PI_2).unwrap());
    // the service's defaults are the engineered preset's
    let mut lib = Controller::new(
        disc.clone(),
        Obstacles::none(disc.as_ref()),
        Arc::new(PrewiredCommands::new(plant.clone())),
        Preset::Engineered.controller_config(),
    )
    .unwrap();
    let mut s = Stream::open(&mut c).await;
    let states = [[0.9, 0.9], [0.8, 0.85], [0.5, 0.4], [0.12, 0.11]];
    for (r, t) in
        ticks_like_the_library(&mut s, &mut lib, &info.session_id, &states, [0.1, 0.1]).await
    {
        for (a, b) in r.planned_velocity.iter().zip(&t.planned_velocity) {
            assert!((a - b).abs() < 1e-6 * (1.0 + b.abs()));
        }
        assert!((r.distance_to_target - t.distance).abs() < 1e-12);
        assert_eq!(r.reached, t.reached);
        let solve = r.solve.unwrap();
        assert!(!solve.solver.is_empty() && solve.residual <= 1e-8);
        assert!(r.timings.unwrap().discretizing_ns > 0);
    }
    drop(s);

    // Drive: the paper's rotation plant, corner to corner, like the library's closed loop
    let lib_run = common::drive_library(&mut lib, plant.as_ref(), &[0.9, 0.9], &[0.1, 0.1]);
    assert!(
        lib_run.reached(),
        "the library reaches the target: {:?}",
        lib_run.outcome
    );
    let mut steps = common::drive(
        &mut c,
        common::drive_request(&info.session_id, &[0.9, 0.9], &[0.1, 0.1]),
    )
    .await;
    let mut last = None;
    let mut n = 0;
    while let Some(step) = steps.next().await {
        let step = step.expect("no error while driving");
        assert_eq!(step.step, n);
        n += 1;
        last = Some(step);
    }
    let last = last.unwrap();
    assert!(last.reply.as_ref().unwrap().reached);
    assert!((last.state[0] - 0.1).abs() < 0.05 && (last.state[1] - 0.1).abs() < 0.05);
    assert_eq!(
        n as usize,
        lib_run.steps() + 1,
        "same number of ticks as the library's drive"
    );

    // the client-side closed loop reaches too
    closed_loop(&server.url(), &info.session_id, 32, [0.9, 0.9], [0.1, 0.1]).await;

    // GetField: equilibrium with NaN at inactive neurons, planned speeds pointing at the target
    let upd = c
        .update_world(proto::UpdateWorldRequest {
            session_id: info.session_id.clone(),
            world: Some(proto::WorldSpec {
                obstacles: vec![ball([0.5, 0.5], 0.15)],
                ..Default::default()
            }),
        })
        .await
        .unwrap()
        .into_inner();
    assert!(upd.active_neurons < 1024 && upd.active_neurons > 900);
    let field = c
        .get_field(proto::FieldRequest {
            session_id: info.session_id.clone(),
            state: vec![0.9, 0.9],
            target: vec![0.1, 0.1],
            samples_per_axis: 4,
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(field.cells, vec![32, 32]);
    assert_eq!(field.activity.len(), 1024);
    let inactive = field.active.iter().filter(|a| !**a).count() as u64;
    assert_eq!(inactive, 1024 - upd.active_neurons);
    for (a, act) in field.activity.iter().zip(&field.active) {
        assert_eq!(a.is_nan(), !act);
    }
    assert_eq!(field.points.len(), 16 * 2);
    assert_eq!(field.velocities.len(), 16 * 2);
    // the sample at (0.875, 0.875) moves towards the lower left
    let k = 15;
    assert!((field.points[2 * k] - 0.875).abs() < 1e-12);
    assert!(field.velocities[2 * k] < 0.0 && field.velocities[2 * k + 1] < 0.0);

    // UpdateWorld took effect for the stream's next tick: a state inside the new ball is refused
    let mut s = Stream::open(&mut c).await;
    let e = s
        .ask(tick(&info.session_id, 0, &[0.5, 0.5], &[0.1, 0.1]))
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::InvalidArgument, "{e:?}");
    assert!(e.message().contains("obstacle"), "{}", e.message());

    // Health and reflection
    let channel = Channel::from_shared(server.url())
        .unwrap()
        .connect()
        .await
        .unwrap();
    common::assert_serving(channel.clone(), "neuropilot.v1.Controller").await;
    let mut refl =
        tonic_reflection::pb::v1::server_reflection_client::ServerReflectionClient::new(channel);
    let (rtx, rrx) = mpsc::channel(1);
    rtx.send(tonic_reflection::pb::v1::ServerReflectionRequest {
        host: String::new(),
        message_request: Some(
            tonic_reflection::pb::v1::server_reflection_request::MessageRequest::ListServices(
                String::new(),
            ),
        ),
    })
    .await
    .unwrap();
    let mut rs = refl
        .server_reflection_info(ReceiverStream::new(rrx))
        .await
        .unwrap()
        .into_inner();
    let listing = format!("{:?}", rs.next().await.unwrap().unwrap());
    assert!(listing.contains("neuropilot.v1.Controller"), "{listing}");
    assert!(listing.contains("grpc.health.v1.Health"), "{listing}");
    drop(rtx);

    // CloseSession
    let closed = c
        .close_session(sref(&info.session_id))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(closed.session_id, info.session_id);
    let e = c.get_session(sref(&info.session_id)).await.unwrap_err();
    assert_eq!(e.code(), Code::NotFound);
    server.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_error_code() {
    let mut config = ServiceConfig::default();
    config.limits.max_sessions = 3;
    config.limits.max_neurons_per_session = 100 * 100;
    config.limits.max_total_memory_bytes = 512 << 10;
    config.defaults.stall_window = 20;
    let weights = Arc::new(MemoryWeights::new());
    let disc = Lattice::new(&[0.0, 0.0], &[1.0, 1.0], &[10, 10], false).unwrap();
    weights.insert(
        "zeros",
        CommandTable::zeros(
            neuropilot::model::grid::Discretization::connection_ids(&disc),
            4,
        ),
    );
    weights.insert(
        "three-controls",
        CommandTable::zeros(
            neuropilot::model::grid::Discretization::connection_ids(&disc),
            3,
        ),
    );
    let (server, mut c) = start(config, weights).await;
    let code =
        |r: Result<tonic::Response<proto::SessionInfo>, tonic::Status>| r.unwrap_err().code();

    // INVALID_ARGUMENT: malformed specs
    let e = c
        .create_session(proto::CreateSessionRequest::default())
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::InvalidArgument);
    assert!(e.message().contains("world"), "{}", e.message());
    let mut w = world(10);
    w.lower = vec![0.0];
    assert_eq!(
        code(c.create_session(create_req(w, rotation())).await),
        Code::InvalidArgument
    );
    let mut w = world(10);
    w.upper = vec![1.0, f64::NAN];
    let e = c
        .create_session(create_req(w, rotation()))
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::InvalidArgument);
    assert!(e.message().contains("non-finite"), "{}", e.message());
    assert_eq!(
        code(
            c.create_session(proto::CreateSessionRequest {
                plant: None,
                ..create_req(world(10), rotation())
            })
            .await
        ),
        Code::InvalidArgument
    );
    let w3 = proto::WorldSpec {
        lower: vec![0.0; 3],
        upper: vec![1.0; 3],
        cells: vec![5; 3],
        ..Default::default()
    };
    assert_eq!(
        code(c.create_session(create_req(w3, rotation())).await),
        Code::InvalidArgument
    );
    let mut w = world(10);
    w.occupancy = Some(proto::OccupancyGrid {
        shape: vec![4, 4],
        occupied: vec![0; 15],
    });
    assert_eq!(
        code(c.create_session(create_req(w, linear())).await),
        Code::InvalidArgument
    );
    let bad_ctl = proto::CreateSessionRequest {
        controller: Some(proto::ControllerSpec {
            speed: -1.0,
            ..Default::default()
        }),
        ..create_req(world(10), linear())
    };
    assert_eq!(code(c.create_session(bad_ctl).await), Code::InvalidArgument);

    // FAILED_PRECONDITION: LEARNED without (fitting) weights, each saying what is wrong
    for (name, cells, says) in [
        ("", 10, "ControllerSpec.weights"),
        ("nonexistent", 10, "no learned weights called"),
        ("zeros", 12, "this session needs 576 x 4"), // 12² neurons, 4 neighbours each
        ("three-controls", 10, "x 3 controls"),
    ] {
        let r = common::learned(name, create_req(world(cells), rotation()));
        let e = c.create_session(r).await.unwrap_err();
        assert_eq!(e.code(), Code::FailedPrecondition, "{e:?}");
        assert!(e.message().contains(says), "{name:?}: {}", e.message());
    }

    // RESOURCE_EXHAUSTED: neurons per session, total memory
    assert_eq!(
        code(c.create_session(create_req(world(101), linear())).await),
        Code::ResourceExhausted
    );
    let e = c
        .create_session(create_req(world(100), linear()))
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::ResourceExhausted, "{e:?}");
    assert!(e.message().contains("bytes"), "{}", e.message());

    // a session with a wall, one with zero learned commands
    let mut w = world(10);
    w.obstacles = vec![wall()];
    let walled = common::create(&mut c, create_req(w, linear())).await;
    let zeros = common::create(
        &mut c,
        common::learned("zeros", create_req(world(10), rotation())),
    )
    .await;
    let ok = common::create(&mut c, create_req(world(10), rotation())).await;
    // RESOURCE_EXHAUSTED: sessions
    assert_eq!(
        code(c.create_session(create_req(world(10), rotation())).await),
        Code::ResourceExhausted
    );

    // NOT_FOUND
    assert_eq!(
        c.get_session(sref("nope")).await.unwrap_err().code(),
        Code::NotFound
    );
    assert_eq!(
        c.close_session(sref("nope")).await.unwrap_err().code(),
        Code::NotFound
    );
    let mut s = Stream::open(&mut c).await;
    assert_eq!(
        s.ask(tick("nope", 0, &[0.5, 0.5], &[0.1, 0.1]))
            .await
            .unwrap_err()
            .code(),
        Code::NotFound
    );

    // stream errors: each ends only its own stream
    let mut good = Stream::open(&mut c).await;
    good.ask(tick(&ok.session_id, 0, &[0.9, 0.9], &[0.1, 0.1]))
        .await
        .unwrap();
    let cases: Vec<(ControlRequest, Code)> = vec![
        (
            tick(&ok.session_id, 0, &[0.5, 0.5], &[]),
            Code::InvalidArgument,
        ), // no target
        (
            tick(&ok.session_id, 0, &[0.5], &[0.1, 0.1]),
            Code::InvalidArgument,
        ), // dimension
        (
            tick(&ok.session_id, 0, &[f64::NAN, 0.5], &[0.1, 0.1]),
            Code::InvalidArgument,
        ),
        (
            tick(&ok.session_id, 0, &[1.5, 0.5], &[0.1, 0.1]),
            Code::InvalidArgument,
        ), // outside
        (
            tick(&ok.session_id, 0, &[0.5, 0.5], &[0.1, f64::INFINITY]),
            Code::InvalidArgument,
        ),
        (
            tick(&walled.session_id, 0, &[0.5, 0.5], &[0.1, 0.1]),
            Code::InvalidArgument,
        ), // in obstacle
        (
            tick(&walled.session_id, 0, &[0.9, 0.9], &[0.1, 0.1]),
            Code::FailedPrecondition,
        ), // no path
    ];
    for (r, want) in cases {
        let mut s = Stream::open(&mut c).await;
        let e = s.ask(r).await.unwrap_err();
        assert_eq!(e.code(), want, "{e:?}");
        assert!(!e.message().is_empty());
        // the other session's stream goes on
        good.ask(tick("", 1, &[0.85, 0.85], &[])).await.unwrap();
    }

    // Drive: FAILED_PRECONDITION (no path), INVALID_ARGUMENT (start in obstacle, bad dt),
    // ABORTED (stall with zero commands), DEADLINE_EXCEEDED (out of steps), RESOURCE_EXHAUSTED
    let d = |id: &str, start: [f64; 2], dt: f64, max_steps: u32| proto::DriveRequest {
        dt,
        max_steps,
        ..common::drive_request(id, &start, &[0.1, 0.1])
    };
    let drive_code = |r: Result<
        tonic::Response<tonic::Streaming<proto::DriveStep>>,
        tonic::Status,
    >| async move {
        match r {
            Err(e) => e.code(),
            Ok(s) => common::end_of(&mut s.into_inner())
                .await
                .map_or(Code::Ok, |e| e.code()),
        }
    };
    for (r, want) in [
        (
            d(&walled.session_id, [0.9, 0.9], 0.0, 0),
            Code::FailedPrecondition,
        ),
        (
            d(&walled.session_id, [0.5, 0.5], 0.0, 0),
            Code::InvalidArgument,
        ),
        (
            d(&ok.session_id, [0.9, 0.9], -1.0, 0),
            Code::InvalidArgument,
        ),
        (d("nope", [0.9, 0.9], 0.0, 0), Code::NotFound),
        (d(&zeros.session_id, [0.9, 0.9], 0.0, 0), Code::Aborted),
        (
            d(&ok.session_id, [0.9, 0.9], 0.0, 5),
            Code::DeadlineExceeded,
        ),
        (
            d(&ok.session_id, [0.9, 0.9], 0.0, 2_000_000),
            Code::ResourceExhausted,
        ),
        (d(&ok.session_id, [0.9, 0.9], 0.0, 0), Code::Ok),
    ] {
        let what = format!("{r:?}");
        assert_eq!(drive_code(c.drive(r).await).await, want, "{what}");
    }

    // GetField: errors
    let f = |id: &str, state: Vec<f64>, k: u32| proto::FieldRequest {
        session_id: id.into(),
        state,
        target: vec![0.1, 0.1],
        samples_per_axis: k,
    };
    for (r, want) in [
        (f(&ok.session_id, vec![0.5], 0), Code::InvalidArgument),
        (
            f(&walled.session_id, vec![0.9, 0.9], 0),
            Code::FailedPrecondition,
        ),
        (
            f(&ok.session_id, vec![0.9, 0.9], 1000),
            Code::ResourceExhausted,
        ),
        (f("nope", vec![0.9, 0.9], 0), Code::NotFound),
    ] {
        assert_eq!(c.get_field(r).await.unwrap_err().code(), want);
    }

    // UpdateWorld: another lattice, an unknown session, obstacles covering everything
    let u = |id: &str, w: proto::WorldSpec| proto::UpdateWorldRequest {
        session_id: id.into(),
        world: Some(w),
    };
    for (r, want) in [
        (u(&ok.session_id, world(11)), Code::InvalidArgument),
        (u("nope", world(10)), Code::NotFound),
    ] {
        assert_eq!(c.update_world(r).await.unwrap_err().code(), want);
    }
    let all = proto::WorldSpec {
        obstacles: vec![ball([0.5, 0.5], 2.0)],
        ..Default::default()
    };
    assert_eq!(
        c.update_world(u(&ok.session_id, all))
            .await
            .unwrap_err()
            .code(),
        Code::InvalidArgument
    );

    // the server and the good stream survived all of it
    good.ask(tick("", 2, &[0.8, 0.8], &[])).await.unwrap();
    assert_eq!(
        c.list_sessions(proto::ListSessionsRequest {})
            .await
            .unwrap()
            .into_inner()
            .sessions
            .len(),
        3
    );
    drop(good);
    server.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sixty_four_concurrent_streaming_sessions() {
    let (server, c) = start(ServiceConfig::default(), Arc::new(NoWeights)).await;
    let mut tasks = Vec::new();
    let barrier = Arc::new(tokio::sync::Barrier::new(65));
    for i in 0..64 {
        let mut c = c.clone();
        let barrier = barrier.clone();
        let url = server.url();
        tasks.push(tokio::spawn(async move {
            let info = common::create(&mut c, create_req(world(12), rotation())).await;
            let off = (i % 8) as f64 * 0.01;
            let steps = closed_loop_with(
                &url,
                &info.session_id,
                12,
                [0.9 - off, 0.9],
                [0.1, 0.1 + off],
                Some(barrier),
            )
            .await;
            c.close_session(sref(&info.session_id)).await.unwrap();
            steps
        }));
    }
    // all 64 streams have had their first reply and are open at once
    barrier.wait().await;
    let mut c1 = c.clone();
    let open = c1
        .list_sessions(proto::ListSessionsRequest {})
        .await
        .unwrap()
        .into_inner()
        .sessions;
    assert_eq!(open.len(), 64);
    assert!(open.iter().all(|s| s.active_streams == 1));
    for t in tasks {
        assert!(t.await.unwrap() > 10);
    }
    let mut c2 = c.clone();
    assert!(c2
        .list_sessions(proto::ListSessionsRequest {})
        .await
        .unwrap()
        .into_inner()
        .sessions
        .is_empty());
    server.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn disconnect_close_and_shutdown_while_streaming() {
    let (server, mut c) = start(ServiceConfig::default(), Arc::new(NoWeights)).await;
    let a = common::create(&mut c, create_req(world(16), rotation())).await;
    let b = common::create(&mut c, create_req(world(16), rotation())).await;

    // a client that disconnects mid-stream: its own connection, dropped after two replies
    {
        let mut other = ControllerClient::connect(server.url()).await.unwrap();
        let mut s = Stream::open(&mut other).await;
        s.ask(tick(&a.session_id, 0, &[0.9, 0.9], &[0.1, 0.1]))
            .await
            .unwrap();
        s.ask(tick("", 1, &[0.88, 0.88], &[])).await.unwrap();
        assert_eq!(common::info(&mut c, &a.session_id).await.active_streams, 1);
        drop(s);
        drop(other);
    }
    let mut cc = c.clone();
    let id = a.session_id.clone();
    eventually(move || {
        let mut cc = cc.clone();
        let id = id.clone();
        async move { common::info(&mut cc, &id).await.active_streams == 0 }
    })
    .await;
    // the session still works after its client went away
    closed_loop(&server.url(), &a.session_id, 16, [0.9, 0.9], [0.1, 0.1]).await;

    // a session closed while streaming: the stream ends with ABORTED, the other session goes on
    let mut sa = Stream::open(&mut c).await;
    sa.ask(tick(&a.session_id, 0, &[0.9, 0.9], &[0.1, 0.1]))
        .await
        .unwrap();
    let mut sb = Stream::open(&mut c).await;
    sb.ask(tick(&b.session_id, 0, &[0.9, 0.9], &[0.1, 0.1]))
        .await
        .unwrap();
    c.close_session(sref(&a.session_id)).await.unwrap();
    let end = sa.rx.next().await.expect("a final status").unwrap_err();
    assert_eq!(end.code(), Code::Aborted, "{end:?}");
    assert!(end.message().contains("closed"));
    sb.ask(tick("", 1, &[0.85, 0.85], &[])).await.unwrap();
    // a server-side drive on the other session runs meanwhile
    cc = c.clone();
    let mut drive = common::drive(
        &mut cc,
        common::drive_request(&b.session_id, &[0.9, 0.9], &[0.1, 0.1]),
    )
    .await;
    drive.next().await.unwrap().unwrap();

    // shutdown while streaming: both streams get a final status, nothing hangs
    let stop = tokio::spawn(server.shutdown());
    let end = sb.rx.next().await;
    match end {
        Some(Err(e)) => assert_eq!(e.code(), Code::Unavailable, "{e:?}"),
        other => panic!("expected UNAVAILABLE, got {other:?}"),
    }
    let mut last = None;
    while let Some(m) = drive.next().await {
        if let Err(e) = m {
            last = Some(e);
            break;
        }
    }
    // the drive either finished before the signal or got UNAVAILABLE
    if let Some(e) = last {
        assert_eq!(e.code(), Code::Unavailable, "{e:?}");
    }
    tokio::time::timeout(Duration::from_secs(30), stop)
        .await
        .expect("shutdown completes")
        .unwrap()
        .unwrap();
    // and the server is gone
    let e = c.get_session(sref(&b.session_id)).await.unwrap_err();
    assert_ne!(e.code(), Code::Ok);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn learned_weights_drive_like_prewired() {
    let weights = Arc::new(MemoryWeights::new());
    let disc = Lattice::new(&[0.0, 0.0], &[1.0, 1.0], &[20, 20], false).unwrap();
    let plant: Arc<dyn Plant> = Arc::new(RotationPlant::new(FRAC_PI_2).unwrap());
    weights.insert(
        "prewired-table",
        CommandTable::materialize(&disc, &PrewiredCommands::new(plant)),
    );
    let (server, mut c) = start(ServiceConfig::default(), weights).await;
    let info = common::create(
        &mut c,
        common::learned("prewired-table", create_req(world(20), rotation())),
    )
    .await;
    closed_loop(&server.url(), &info.session_id, 20, [0.9, 0.9], [0.1, 0.1]).await;
    server.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn target_field_mode_matches_the_library() {
    use neuropilot::model::closed_loop::FieldMode;
    use neuropilot::model::obstacles::Obstacle;
    let (server, mut c) = start(ServiceConfig::default(), Arc::new(NoWeights)).await;
    let spec = |field: &str| proto::CreateSessionRequest {
        controller: Some(proto::ControllerSpec {
            field: field.into(),
            ..Default::default()
        }),
        ..create_req(
            proto::WorldSpec {
                obstacles: vec![ball([0.5, 0.5], 0.12)],
                ..world(24)
            },
            rotation(),
        )
    };
    let e = c.create_session(spec("bogus")).await.unwrap_err();
    assert_eq!(e.code(), Code::InvalidArgument);
    let info = common::create(&mut c, spec("target")).await;
    assert_eq!(info.field, "target");
    let disc = Arc::new(Lattice::new(&[0.0, 0.0], &[1.0, 1.0], &[24, 24], false).unwrap());
    let plant: Arc<dyn Plant> = Arc::new(RotationPlant::new(FRAC_PI_2).unwrap());
    let obstacles = Obstacles::new(
        &[0.0, 0.0],
        &[1.0, 1.0],
        vec![Obstacle::ball(&[0.5, 0.5], 0.12)],
    )
    .unwrap();
    let mut lib = Controller::new(
        disc,
        obstacles,
        Arc::new(PrewiredCommands::new(plant)),
        ControllerConfig {
            field: FieldMode::Target,
            ..ControllerConfig::default()
        },
    )
    .unwrap();
    let mut s = Stream::open(&mut c).await;
    let states = [[0.9, 0.9], [0.85, 0.8], [0.3, 0.7]];
    let ticks =
        ticks_like_the_library(&mut s, &mut lib, &info.session_id, &states, [0.1, 0.1]).await;
    for (seq, (r, _)) in ticks.into_iter().enumerate() {
        // relaxed once per target: later ticks do no iterations
        assert_eq!(r.solve.unwrap().iterations == 0, seq != 0);
    }
    drop(s);
    let steps: Vec<_> = common::drive(
        &mut c,
        common::drive_request(&info.session_id, &[0.9, 0.9], &[0.1, 0.1]),
    )
    .await
    .collect::<Result<Vec<_>, _>>()
    .await
    .unwrap();
    assert!(steps.last().unwrap().reply.as_ref().unwrap().reached);
    server.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn presets_choose_the_defaults_and_explicit_fields_win() {
    let (server, mut c) = common::start_default().await;
    let grid = |cells: u32| {
        let mut w = world(cells);
        w.occupancy = Some(proto::OccupancyGrid {
            shape: vec![cells, cells],
            occupied: (0..cells * cells).map(|i| u8::from(i % 7 == 3)).collect(),
        });
        w.cells = vec![];
        w
    };
    let with = |world: proto::WorldSpec, preset: &str, field: &str| proto::CreateSessionRequest {
        controller: Some(proto::ControllerSpec {
            preset: preset.into(),
            field: field.into(),
            ..Default::default()
        }),
        ..create_req(world, linear())
    };
    let mut balls = world(10);
    balls.obstacles = vec![ball([0.5, 0.5], 0.1)];
    // (world, preset, field) → (preset, field, clearance) in use
    let cases: Vec<(proto::CreateSessionRequest, &str, &str, f64)> = vec![
        (with(balls.clone(), "", ""), "engineered", "descent", 0.05),
        (
            with(balls.clone(), "engineered", ""),
            "engineered",
            "descent",
            0.05,
        ),
        (
            with(balls.clone(), "engineered", "dipole"),
            "engineered",
            "dipole",
            0.05,
        ),
        (with(balls.clone(), "paper", ""), "paper", "dipole", 0.0),
        (with(grid(10), "", ""), "engineered", "descent", 0.0),
        (with(grid(10), "paper", ""), "paper", "dipole", 0.0),
        (with(grid(10), "paper", "descent"), "paper", "descent", 0.0),
        (
            {
                let mut w = balls.clone();
                w.clearance = Some(0.02);
                with(w, "paper", "target")
            },
            "paper",
            "target",
            0.02,
        ),
    ];
    for (req, preset, field, clearance) in cases {
        let info = common::create(&mut c, req).await;
        assert_eq!(
            (info.preset.as_str(), info.field.as_str()),
            (preset, field),
            "{info:?}"
        );
        assert!((info.clearance - clearance).abs() < 1e-12, "{info:?}");
    }
    for bad in ["Paper", "printed", "x".repeat(200).as_str()] {
        let e = c
            .create_session(with(balls.clone(), bad, ""))
            .await
            .unwrap_err();
        assert_eq!(e.code(), Code::InvalidArgument, "{bad}: {e:?}");
        assert!(e.message().contains("controller.preset"), "{e:?}");
    }
    // a paper session learns by the Hebbian rule unless asked otherwise: the same samples give
    // the same commands as an explicit "hebbian", and other ones than "regression"
    let paper = common::create(&mut c, with(world(10), "paper", ""))
        .await
        .session_id;
    let mut learned = vec![];
    for rule in ["", "hebbian", "regression"] {
        let mut s = common::learn(
            &mut c,
            proto::LearnRequest {
                session_id: paper.clone(),
                samples: 400,
                seed: 9,
                rule: rule.into(),
                ..Default::default()
            },
        )
        .await;
        let last = common::progress(&mut s).await.pop().unwrap();
        assert!(last.done);
        learned.push(last.error_mean);
    }
    assert_eq!(learned[0], learned[1], "{learned:?}");
    assert_ne!(learned[0], learned[2], "{learned:?}");
    server.shutdown().await.unwrap();
}

/// The container build and the Kubernetes manifests in `deploy/` agree with the server: the
/// port and the command line its CLI accepts, the gRPC health probes it answers, a termination
/// grace period that covers the configured shutdown grace. (No container runtime or cluster
/// here: the files are parsed and checked.)
mod deploy {
    use neuropilot::service::ServiceConfig;
    use yaml_rust2::{Yaml, YamlLoader};

    fn repo(path: &str) -> String {
        std::fs::read_to_string(format!("{}/{path}", env!("CARGO_MANIFEST_DIR")))
            .unwrap_or_else(|e| panic!("{path}: {e}"))
    }

    fn serve_help() -> String {
        let out = std::process::Command::new(env!("CARGO_BIN_EXE_neuropilot"))
            .args(["serve", "--help"])
            .output()
            .expect("neuropilot serve --help");
        assert!(out.status.success());
        String::from_utf8(out.stdout).unwrap()
    }

    /// The port of `serve --listen`'s default address.
    fn default_port(help: &str) -> i64 {
        let at = help
            .find("[default: 127.0.0.1:")
            .expect("a default listen address");
        let rest = &help[at + "[default: 127.0.0.1:".len()..];
        rest[..rest.find(']').unwrap()].parse().unwrap()
    }

    fn strs(y: &Yaml) -> Vec<String> {
        y.as_vec()
            .expect("a list")
            .iter()
            .map(|v| v.as_str().expect("a string").to_string())
            .collect()
    }

    /// Every `--flag` of `args` is one `serve` knows.
    fn flags_known(args: &[String], help: &str) {
        for a in args.iter().filter(|a| a.starts_with("--")) {
            assert!(help.contains(&format!("{a} ")), "serve has no {a}");
        }
    }

    /// The proxy's session affinity hashes the header the clients send, its health checks ask
    /// the service the clients' health checks ask, and it reaches the headless Service's pods on
    /// the server's port with no timeout on long streams.
    #[test]
    fn the_proxy_routes_a_session_on_the_header_the_clients_send() {
        use neuropilot::client::{CONTROLLER, SESSION_KEY_HEADER};
        let port = default_port(&serve_help());
        let envoy = &YamlLoader::load_from_str(&repo("deploy/envoy/envoy.yaml")).unwrap()[0];
        let k8s = YamlLoader::load_from_str(&repo("deploy/kubernetes/neuropilot.yaml")).unwrap();
        let service = k8s
            .iter()
            .find(|d| d["kind"].as_str() == Some("Service"))
            .unwrap();
        let hcm = &envoy["static_resources"]["listeners"][0]["filter_chains"][0]["filters"][0]
            ["typed_config"];
        assert_eq!(hcm["stream_idle_timeout"].as_str(), Some("0s"));
        let route = &hcm["route_config"]["virtual_hosts"][0]["routes"][0]["route"];
        assert_eq!(route["timeout"].as_str(), Some("0s"));
        assert_eq!(
            route["hash_policy"][0]["header"]["header_name"].as_str(),
            Some(SESSION_KEY_HEADER)
        );
        let cluster = &envoy["static_resources"]["clusters"][0];
        assert_eq!(route["cluster"], cluster["name"]);
        assert!(["RING_HASH", "MAGLEV"].contains(&cluster["lb_policy"].as_str().unwrap()));
        assert_eq!(
            cluster["health_checks"][0]["grpc_health_check"]["service_name"].as_str(),
            Some(CONTROLLER)
        );
        let at = &cluster["load_assignment"]["endpoints"][0]["lb_endpoints"][0]["endpoint"]
            ["address"]["socket_address"];
        assert_eq!(at["port_value"].as_i64(), Some(port));
        let host = at["address"].as_str().unwrap();
        assert_eq!(host.split('.').next(), service["metadata"]["name"].as_str());
        assert_eq!(service["spec"]["clusterIP"].as_str(), Some("None"));
    }

    #[test]
    fn the_manifests_and_the_container_build_agree_with_the_server() {
        let help = serve_help();
        let port = default_port(&help);
        let docs = YamlLoader::load_from_str(&repo("deploy/kubernetes/neuropilot.yaml")).unwrap();
        let kind = |k: &str| {
            docs.iter()
                .find(|d| d["kind"].as_str() == Some(k))
                .unwrap_or_else(|| panic!("no {k}"))
        };

        // the configuration the pods get parses, and its grace is what the pod's covers
        let toml = kind("ConfigMap")["data"]["serve.toml"].as_str().unwrap();
        let config = ServiceConfig::from_toml(toml).expect("the ConfigMap's serve.toml");
        let image_config = ServiceConfig::from_toml(&repo("deploy/serve.toml")).unwrap();
        assert_eq!(
            config, image_config,
            "the image's serve.toml is the ConfigMap's"
        );
        let grace_ms = config.runtime.shutdown_grace_ms;
        assert!(grace_ms >= ServiceConfig::default().runtime.shutdown_grace_ms);

        let pod = &kind("Deployment")["spec"]["template"]["spec"];
        let period_s = pod["terminationGracePeriodSeconds"].as_i64().unwrap();
        assert!(
            period_s * 1000 > grace_ms as i64,
            "terminationGracePeriodSeconds {period_s} s does not cover shutdown_grace_ms {grace_ms}"
        );
        assert_eq!(pod["securityContext"]["runAsNonRoot"].as_bool(), Some(true));
        let c = &pod["containers"][0];
        let args = strs(&c["args"]);
        assert_eq!(args[0], "serve");
        let listen = args.iter().position(|a| a == "--listen").unwrap();
        assert_eq!(args[listen + 1], format!("0.0.0.0:{port}"));
        flags_known(&args, &help);
        // a token beyond loopback comes with TLS here (or the explicit flag)
        if args.iter().any(|a| a == "--auth-token-file") {
            assert!(
                args.iter().any(|a| a == "--tls-cert")
                    || args.iter().any(|a| a == "--allow-plaintext-token")
            );
        }
        assert_eq!(c["ports"][0]["containerPort"].as_i64(), Some(port));
        let ready = &c["readinessProbe"]["grpc"];
        assert_eq!(ready["port"].as_i64(), Some(port));
        assert_eq!(ready["service"].as_str(), Some("neuropilot.v1.Controller"));
        let live = &c["livenessProbe"]["grpc"];
        assert_eq!(live["port"].as_i64(), Some(port));
        assert!(
            live["service"].is_badvalue() || live["service"].as_str() == Some(""),
            "liveness asks for the empty service name, SERVING while the server drains"
        );
        // the weights directory is one volume every replica shares
        let weights_dir = &args[args.iter().position(|a| a == "--weights").unwrap() + 1];
        let mount = c["volumeMounts"]
            .as_vec()
            .unwrap()
            .iter()
            .find(|m| m["mountPath"].as_str() == Some(weights_dir))
            .expect("the weights directory is mounted");
        let volume = pod["volumes"]
            .as_vec()
            .unwrap()
            .iter()
            .find(|v| v["name"] == mount["name"])
            .unwrap();
        let claim = volume["persistentVolumeClaim"]["claimName"]
            .as_str()
            .unwrap();
        let pvc = kind("PersistentVolumeClaim");
        assert_eq!(pvc["metadata"]["name"].as_str(), Some(claim));
        assert_eq!(strs(&pvc["spec"]["accessModes"]), ["ReadWriteMany"]);

        // a headless Service for client-side balancing, on the port
        let svc = &kind("Service")["spec"];
        assert_eq!(svc["clusterIP"].as_str(), Some("None"));
        assert_eq!(svc["ports"][0]["port"].as_i64(), Some(port));

        // the container build: multi-stage, a non-root user, the same command line as the pods
        // but for the Secrets' TLS and token files
        let dockerfile = repo("deploy/Dockerfile");
        let lines: Vec<&str> = dockerfile.lines().map(str::trim).collect();
        assert!(lines.iter().filter(|l| l.starts_with("FROM ")).count() >= 2);
        assert!(lines.iter().any(|l| l.contains("cargo build --release")));
        let user = lines
            .iter()
            .rev()
            .find_map(|l| l.strip_prefix("USER "))
            .unwrap();
        assert!(
            !user.starts_with("root") && !user.starts_with("0"),
            "USER {user}"
        );
        assert!(lines.contains(&format!("EXPOSE {port}").as_str()));
        let cmd = lines.iter().find_map(|l| l.strip_prefix("CMD ")).unwrap();
        let cmd: Vec<String> = serde_json::from_str(cmd).unwrap();
        flags_known(&cmd, &help);
        let secrets = ["--tls-cert", "--tls-key", "--auth-token-file"];
        let mut pod_args = vec![];
        let mut skip = false;
        for a in &args {
            if std::mem::take(&mut skip) {
                continue;
            }
            if secrets.contains(&a.as_str()) {
                skip = true;
                continue;
            }
            pod_args.push(a.clone());
        }
        assert_eq!(cmd, pod_args);
    }
}

/// Told to stop, the server drains, step by step in this order: the Controller's health says
/// NOT_SERVING at once while the server as a whole stays SERVING (what a readiness and a liveness
/// probe ask); new sessions are refused UNAVAILABLE; a running stream goes on and every reply says
/// `draining`; a running Learn with `save_as` stops in time to save, says so, and ends
/// UNAVAILABLE; the stream still running when the grace is over ends UNAVAILABLE, not before; the
/// server stops. (The timeouts are hang guards; the only time measured is a lower bound.)
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_stopping_server_drains_in_order() {
    use tonic_health::pb::health_check_response::ServingStatus;
    let grace = Duration::from_millis(1500);
    let mut config = ServiceConfig::default();
    config.runtime.shutdown_grace_ms = grace.as_millis() as u64;
    let weights = Arc::new(MemoryWeights::new());
    let (server, mut c) = start(config, weights.clone()).await;
    let channel = Channel::from_shared(server.url())
        .unwrap()
        .connect()
        .await
        .unwrap();
    let mut health = tonic_health::pb::health_client::HealthClient::new(channel);
    let a = common::create(&mut c, create_req(world(16), rotation())).await;
    let b = common::create(&mut c, create_req(world(12), rotation())).await;
    let mut s = Stream::open(&mut c).await;
    let first = s
        .ask(tick(&a.session_id, 0, &[0.9, 0.9], &[0.1, 0.1]))
        .await
        .unwrap();
    assert!(!first.draining);
    let mut learning = common::learn(
        &mut c,
        proto::LearnRequest {
            session_id: b.session_id.clone(),
            samples: 50_000_000,
            report_every: 100,
            seed: 1,
            save_as: "drained".into(),
            ..Default::default()
        },
    )
    .await;
    assert_eq!(learning.message().await.unwrap().unwrap().samples_done, 100);

    let signalled = std::time::Instant::now();
    let stopping = tokio::spawn(server.shutdown());
    let status = |h: &mut tonic_health::pb::health_client::HealthClient<Channel>, service: &str| {
        let mut h = h.clone();
        let service = service.to_string();
        async move {
            h.check(tonic_health::pb::HealthCheckRequest { service })
                .await
                .unwrap()
                .into_inner()
                .status
        }
    };
    // 1. out of rotation: the Controller NOT_SERVING (bounded wait for the signal to land)
    let deadline = std::time::Instant::now() + Duration::from_secs(30);
    while status(&mut health, "neuropilot.v1.Controller").await != ServingStatus::NotServing as i32
    {
        assert!(
            std::time::Instant::now() < deadline,
            "the Controller never went NOT_SERVING"
        );
        tokio::task::yield_now().await;
    }
    assert_eq!(status(&mut health, "").await, ServingStatus::Serving as i32);
    // 2. no new sessions
    let e = c
        .create_session(create_req(world(8), rotation()))
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::Unavailable, "{e:?}");
    // 3. the running stream goes on, draining; 4. the Learn saves and ends UNAVAILABLE first;
    // 5. then the stream ends UNAVAILABLE, once the grace is over
    let learn_end = tokio::spawn(async move {
        let mut last = None;
        let end = loop {
            match learning.message().await {
                Ok(Some(p)) => last = Some(p),
                Ok(None) => break None,
                Err(e) => break Some(e),
            }
        };
        (last, end, std::time::Instant::now())
    });
    let mut q = [0.9, 0.9];
    let mut draining_replies = 0;
    let stream_end = loop {
        match tokio::time::timeout(Duration::from_secs(30), s.ask(tick("", 1, &q, &[]))).await {
            Ok(Ok(r)) => {
                assert!(r.draining, "a reply after the drain began says so");
                draining_replies += 1;
                // stay near the start: the stream must still be running at the end of the grace
                q = if q[0] > 0.85 { [0.8, 0.8] } else { [0.9, 0.9] };
            }
            Ok(Err(e)) => break e,
            Err(_) => panic!("the stream never ended"),
        }
    };
    let ended = std::time::Instant::now();
    assert_eq!(stream_end.code(), Code::Unavailable, "{stream_end:?}");
    assert!(draining_replies > 0);
    assert!(
        ended - signalled >= grace,
        "the stream ended {:?} after the signal",
        ended - signalled
    );
    let (last, end, learn_ended) = tokio::time::timeout(Duration::from_secs(30), learn_end)
        .await
        .expect("the Learn's stream ends")
        .unwrap();
    let last = last.expect("a last message");
    assert!(last.done && last.saved_as == "drained", "{last:?}");
    assert_eq!(end.map(|e| e.code()), Some(Code::Unavailable));
    assert!(
        learn_ended <= ended,
        "the Learn saved and ended before the grace was over"
    );
    assert!(
        weights.names().contains(&"drained".to_string()),
        "the weights were saved"
    );
    tokio::time::timeout(Duration::from_secs(30), stopping)
        .await
        .expect("the server stops")
        .unwrap()
        .unwrap();
}

/// Two `neuropilot serve` replicas sharing a weights directory and a client of both: the
/// replica serving a drive is stopped after it has answered a tick (SIGKILL, then SIGTERM, which
/// drains), and the drive still reaches its target on the other, carrying on from its last state
/// (no jump back to the start); a learned session created again elsewhere loads the same weights
/// and gives the same controls.
mod replicas {
    use super::*;
    use common::ServeProcess;
    use neuropilot::client::{Client as Replicated, LoopEnd};

    fn weights_dir(tag: &str) -> std::path::PathBuf {
        let d =
            std::env::temp_dir().join(format!("neuropilot-replicas-{tag}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).unwrap();
        d
    }

    async fn serving(replicas: &[ServeProcess], session: &str) -> usize {
        for (i, r) in replicas.iter().enumerate() {
            let mut c = Client::connect(r.url.clone()).await.unwrap();
            if c.get_session(proto::SessionRef {
                session_id: session.into(),
            })
            .await
            .is_ok()
            {
                return i;
            }
        }
        panic!("no replica has session {session}");
    }

    async fn fail_over(signal: i32, learned: bool) {
        let dir = weights_dir(&format!("{signal}-{learned}"));
        let cfg = dir.join("serve.toml");
        std::fs::write(&cfg, "[runtime]\nshutdown_grace_ms = 3000\n").unwrap();
        let args = |d: &std::path::Path| -> Vec<std::ffi::OsString> {
            vec![
                "--weights".into(),
                d.join("w").into(),
                "--config".into(),
                cfg.clone().into(),
            ]
        };
        std::fs::create_dir_all(dir.join("w")).unwrap();
        let a = args(&dir);
        let a: Vec<&std::ffi::OsStr> = a.iter().map(|s| s.as_os_str()).collect();
        let replicas = [ServeProcess::start(&a), ServeProcess::start(&a)];
        let urls: Vec<&str> = replicas.iter().map(|r| r.url.as_str()).collect();
        let mut client = Replicated::connect_any(&urls).await.unwrap();
        let mut req = create_req(world(16), rotation());
        if learned {
            // weights saved by one replica into the shared directory
            let mut first = Client::connect(replicas[0].url.clone()).await.unwrap();
            let s = common::create(&mut first, req.clone()).await;
            let progress = common::progress(
                &mut common::learn(
                    &mut first,
                    proto::LearnRequest {
                        session_id: s.session_id,
                        samples: 1500,
                        seed: 2,
                        save_as: "shared".into(),
                        ..Default::default()
                    },
                )
                .await,
            )
            .await;
            assert_eq!(progress.last().unwrap().saved_as, "shared");
            req = common::learned("shared", req);
        }
        let info = client.create_session(req.clone()).await.unwrap();
        let home = serving(&replicas, &info.session_id).await;
        // the controls both replicas give a learned session at one state: the same weights
        if learned {
            let mut controls = vec![];
            for r in &replicas {
                let mut c = Client::connect(r.url.clone()).await.unwrap();
                let s = common::create(&mut c, req.clone()).await;
                assert_eq!(s.commands, "learned:shared");
                let (_tx, mut rx) = common::open_control(
                    &mut c,
                    tick(&s.session_id, 0, &[0.8, 0.7], &[0.1, 0.1]),
                    1,
                )
                .await;
                controls.push(rx.message().await.unwrap().unwrap().control);
            }
            assert_eq!(controls[0], controls[1]);
        }
        let plant = RotationPlant::new(FRAC_PI_2).unwrap();
        let mut steps = 0;
        let mut stopped = false;
        let run = client
            .drive(
                &info.session_id,
                &[0.9, 0.9],
                &[0.1, 0.1],
                |q, u, dt| {
                    steps += 1;
                    if steps == 5 && !stopped {
                        replicas[home].signal(signal);
                        stopped = true;
                    }
                    let mut next = vec![0.0; 2];
                    rk4_step(&plant, q, u, dt, &mut next);
                    next
                },
                0.01,
                5000,
            )
            .await
            .unwrap();
        assert_eq!(run.end, LoopEnd::Reached, "{} steps", run.states.len());
        assert!(run.failovers >= 1, "{}", run.failovers);
        // carried on: no step of the path jumps (a restart from the start would)
        let jump = run
            .states
            .windows(2)
            .map(|w| neuropilot::model::closed_loop::dist(&w[0], &w[1]))
            .fold(0.0, f64::max);
        assert!(jump < 0.05, "a step of {jump}");
        // the client follows the session to where it lives now: another session, elsewhere
        let moved = client.close(&info.session_id).await.unwrap();
        assert_ne!(moved.session_id, info.session_id);
        let _ = std::fs::remove_dir_all(&dir);
    }

    /// A replica that drains under a drive still answers: the client makes the session on the
    /// other replica meanwhile (primed with a tick) and switches once it is ready, so the drive
    /// does not wait for the re-creation (`bench failover`'s in-process replicas, small map).
    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn a_draining_replica_hands_its_drive_over_once_the_session_is_ready_elsewhere() {
        let map =
            std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/maps/arena.map");
        let r = neuropilot::apps::bench::failover::run(&map, 2, 20, 500.0)
            .await
            .unwrap();
        assert_eq!(r["reached"], 2, "{r}");
        assert_eq!(r["failovers"], 2, "{r}");
        assert_eq!(r["prepared"], 2, "{r}");
    }

    /// The fleet's key and rank are the Python client's too (the literals are its values), so
    /// clients in either language put a fleet on one replica.
    #[test]
    fn fleet_keys_and_ranks_agree_with_the_python_client() {
        use neuropilot::client::{fleet_key, fleet_rank};
        assert_eq!(
            fleet_key("warehouse-1"),
            "fleet-a1a0b54987b8da9df8b6e9db8d95a1a0"
        );
        assert_eq!(
            fleet_rank("warehouse-1", "10.0.0.1:50051"),
            16301358098069676125
        );
        assert_eq!(
            fleet_rank("warehouse-1", "http://10.0.0.1:50051"),
            fleet_rank("warehouse-1", "10.0.0.1:50051")
        );
    }

    /// Two robots of one fleet live on one replica (the second made from the world's spec, which
    /// the turn between replicas would put on the other) and move together: the replica drains
    /// under one robot's drive, and the parked robot, made again on the other replica at its
    /// last state, is still avoided there.
    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn a_fleet_stays_on_one_replica_and_moves_together() {
        let dir = weights_dir("fleet");
        let cfg = dir.join("serve.toml");
        std::fs::write(&cfg, "[runtime]\nshutdown_grace_ms = 3000\n").unwrap();
        let a: Vec<&std::ffi::OsStr> = vec!["--config".as_ref(), cfg.as_os_str()];
        let replicas = [ServeProcess::start(&a), ServeProcess::start(&a)];
        let urls: Vec<&str> = replicas.iter().map(|r| r.url.as_str()).collect();
        let mut client = Replicated::connect_any(&urls).await.unwrap();
        let world = proto::WorldSpec {
            lower: vec![0.0, 0.0],
            upper: vec![32.0, 32.0],
            cells: vec![32, 32],
            ..Default::default()
        };
        let mut req = neuropilot::client::session(world, neuropilot::client::holonomic_plant(2));
        req.plant.as_mut().unwrap().radius = 1.5;
        req.controller = Some(proto::ControllerSpec {
            fleet: "moving".into(),
            ..Default::default()
        });
        let parked = client.create_session(req.clone()).await.unwrap();
        let robot = client.create_session(req.clone()).await.unwrap();
        let home = serving(&replicas, &parked.session_id).await;
        assert_eq!(serving(&replicas, &robot.session_id).await, home);
        // another client (another robot's process), its addresses in another order, agrees
        let reversed: Vec<&str> = urls.iter().rev().copied().collect();
        let mut other = Replicated::connect_any(&reversed).await.unwrap();
        for _ in 0..2 {
            let third = other.create_session(req.clone()).await.unwrap();
            assert_eq!(serving(&replicas, &third.session_id).await, home);
            other.close(&third.session_id).await.unwrap();
        }
        let at = [16.5, 16.7];
        let euler = |q: &[f64], u: &[f64], dt: f64| -> Vec<f64> {
            q.iter().zip(u).map(|(x, u)| x + dt * u).collect()
        };
        client
            .drive(&parked.session_id, &at, &[28.5, 28.5], euler, 0.0, 0)
            .await
            .unwrap();
        let mut steps = 0;
        let run = client
            .drive(
                &robot.session_id,
                &[4.5, 16.5],
                &[28.5, 16.5],
                |q, u, dt| {
                    steps += 1;
                    if steps == 5 {
                        replicas[home].signal(libc::SIGTERM);
                    }
                    euler(q, u, dt)
                },
                1.0 / 3.0,
                600,
            )
            .await
            .unwrap();
        assert_eq!(run.end, LoopEnd::Reached);
        assert!(run.failovers >= 1, "{}", run.failovers);
        let closest = run
            .states
            .iter()
            .map(|q| neuropilot::model::closed_loop::dist(q, &at))
            .fold(f64::INFINITY, f64::min);
        assert!(closest >= 3.0, "came within {closest} of the parked robot");
        assert_eq!(
            client.replica_of(&parked.session_id),
            client.replica_of(&robot.session_id)
        );
        assert_eq!(
            client.replica_of(&robot.session_id),
            Some(replicas[1 - home].url.as_str())
        );
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn a_drive_moves_to_another_replica_when_its_replica_is_killed() {
        fail_over(libc::SIGKILL, false).await;
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn a_learned_session_moves_to_another_replica_when_its_replica_drains() {
        fail_over(libc::SIGTERM, true).await;
    }
}

/// The pools a request waits in are bounded and refuse at once past their bound: Learn jobs on
/// the server and on one session, and the compute threads' queue.
mod pools {
    use super::*;

    fn learn_req(session: &str, samples: u64) -> proto::LearnRequest {
        proto::LearnRequest {
            session_id: session.into(),
            samples,
            seed: 1,
            report_every: 50,
            ..Default::default()
        }
    }

    /// The status a Learn stream ends with at once (`None`: it runs, and sends progress).
    async fn first(s: &mut tonic::Streaming<proto::LearnProgress>) -> Option<tonic::Status> {
        s.message().await.err()
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn learn_jobs_are_bounded_on_the_server_and_on_each_session() {
        let mut config = ServiceConfig::default();
        config.limits.max_learn_jobs = 2;
        config.limits.max_learn_jobs_per_session = 1;
        let (_server, mut c) = start(config, Arc::new(NoWeights)).await;
        let mut ids = vec![];
        for _ in 0..3 {
            ids.push(
                common::create(&mut c, create_req(world(8), rotation()))
                    .await
                    .session_id,
            );
        }
        // a long job on the first session: it runs (it reports)
        let mut long = common::learn(&mut c, learn_req(&ids[0], 50_000_000)).await;
        assert!(first(&mut long).await.is_none());
        // a second on the same session: the session's bound
        let mut again = common::learn(&mut c, learn_req(&ids[0], 100)).await;
        let s = first(&mut again).await.expect("refused");
        assert_eq!(s.code(), Code::ResourceExhausted, "{s:?}");
        assert!(
            s.message().contains("limits.max_learn_jobs_per_session"),
            "{s:?}"
        );
        // a short one on the second session runs to its end, and gives its place back
        let done =
            common::progress(&mut common::learn(&mut c, learn_req(&ids[1], 200)).await).await;
        assert!(done.last().unwrap().done);
        // two running (the long one and another long one): a third is over the server's bound
        let mut second = common::learn(&mut c, learn_req(&ids[1], 50_000_000)).await;
        assert!(first(&mut second).await.is_none());
        let mut third = common::learn(&mut c, learn_req(&ids[2], 100)).await;
        let s = first(&mut third).await.expect("refused");
        assert_eq!(s.code(), Code::ResourceExhausted, "{s:?}");
        assert!(
            s.message().contains("limits.max_learn_jobs allows 2"),
            "{s:?}"
        );
        // the sessions' other requests are served meanwhile
        common::info(&mut c, &ids[2]).await;
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn past_the_compute_queue_a_request_is_refused_at_once() {
        let mut config = ServiceConfig::default();
        config.runtime.compute_threads = 1;
        config.runtime.compute_queue = 0;
        let (server, _c) = start(config, Arc::new(NoWeights)).await;
        // builds of a 512² map, at once: one runs, the others find the one thread busy
        let map = common::maps_dir().join("maze512-32-0.map");
        let req = neuropilot::apps::bench::maps::request(&map).unwrap();
        let mut calls = tokio::task::JoinSet::new();
        for _ in 0..4 {
            let (url, req) = (server.url(), req.clone());
            calls.spawn(async move {
                let mut c = Client::connect(url).await.unwrap();
                c.create_session(req).await.map(|r| r.into_inner())
            });
        }
        let (mut made, mut refused) = (0, 0);
        while let Some(r) = calls.join_next().await {
            match r.unwrap() {
                Ok(_) => made += 1,
                Err(s) => {
                    assert_eq!(s.code(), Code::ResourceExhausted, "{s:?}");
                    assert!(s.message().contains("runtime.compute_queue"), "{s:?}");
                    refused += 1;
                }
            }
        }
        assert!(made >= 1 && refused >= 1, "{made} made, {refused} refused");
    }

    /// A request past a limit its sizes decide is refused naming that limit even while every
    /// compute thread is busy and the queue full: it never waits for one, nor takes one from a
    /// request that needs it.
    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn a_request_past_a_limit_is_refused_without_a_compute_thread() {
        let mut config = ServiceConfig::default();
        config.runtime.compute_threads = 1;
        config.runtime.compute_queue = 0;
        let (server, mut c) = start(config, Arc::new(NoWeights)).await;
        let map = common::maps_dir().join("maze512-32-0.map");
        let req = neuropilot::apps::bench::maps::request(&map).unwrap();
        let url = server.url();
        let build = tokio::spawn(async move {
            let mut c = Client::connect(url).await.unwrap();
            c.create_session(req).await.map(|r| r.into_inner())
        });
        let huge = create_req(world(4096), rotation());
        let mut attempts = 0;
        while !build.is_finished() {
            attempts += 1;
            let s = c.create_session(huge.clone()).await.expect_err("refused");
            assert_eq!(s.code(), Code::ResourceExhausted, "{s:?}");
            assert!(
                s.message().contains("neurons") && !s.message().contains("compute"),
                "attempt {attempts}: {s:?}"
            );
        }
        let made = build.await.unwrap();
        assert!(
            made.is_ok(),
            "the build beside {attempts} refusals: {made:?}"
        );
    }
}

/// A relaxation's work is bounded: an iterative solver forced on a lattice it cannot relax
/// within `limits.max_relax_work` ends the request with RESOURCE_EXHAUSTED naming the limit
/// (never INTERNAL, never a tick of tens of seconds); the auto solver on the same world is served.
mod relax_work {
    use super::*;

    fn forced(solver: &str) -> proto::CreateSessionRequest {
        proto::CreateSessionRequest {
            controller: Some(proto::ControllerSpec {
                solver: solver.into(),
                // relaxed by the chosen solver at every tick
                field: "dipole".into(),
                ..Default::default()
            }),
            ..create_req(world(96), rotation())
        }
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn a_solve_past_its_work_budget_is_resource_exhausted() {
        let mut config = ServiceConfig::default();
        // 96² neurons: 113 sweeps or iterations, short of what recurrent or cg needs here (cg
        // takes 242 from a cold start)
        config.limits.max_relax_work = 1 << 20;
        let (_server, mut c) = start(config, Arc::new(NoWeights)).await;
        for solver in ["recurrent", "cg"] {
            let s = common::create(&mut c, forced(solver)).await;
            let (_tx, mut rx) =
                common::open_control(&mut c, tick(&s.session_id, 0, &[0.9, 0.9], &[0.1, 0.1]), 1)
                    .await;
            let e = rx.message().await.expect_err("refused");
            assert_eq!(e.code(), Code::ResourceExhausted, "{solver}: {e:?}");
            assert!(
                e.message().contains("limits.max_relax_work"),
                "{solver}: {e:?}"
            );
            // GetField relaxes too: the same bound
            let f = c
                .get_field(proto::FieldRequest {
                    session_id: s.session_id.clone(),
                    state: vec![0.9, 0.9],
                    target: vec![0.1, 0.1],
                    samples_per_axis: 4,
                })
                .await
                .expect_err("refused");
            assert_eq!(f.code(), Code::ResourceExhausted, "{solver}: {f:?}");
            assert!(
                f.message().contains("limits.max_relax_work"),
                "{solver}: {f:?}"
            );
        }
        // the default solver relaxes the same world within the bound
        let s = common::create(&mut c, create_req(world(96), rotation())).await;
        let (_tx, mut rx) =
            common::open_control(&mut c, tick(&s.session_id, 0, &[0.9, 0.9], &[0.1, 0.1]), 1).await;
        assert!(rx.message().await.unwrap().is_some());
    }
}

/// Every request's work counted from its fields before any of it is done.
mod cost_model {
    use super::*;

    /// A 512² occupancy grid (a wall a sixteenth thick across three quarters of the middle)
    /// under a lattice of `cells`².
    fn grid_world(cells: u32) -> proto::WorldSpec {
        let k = 512usize;
        let mut occupied = vec![0u8; k * k];
        for y in k / 2 - 16..k / 2 + 16 {
            for x in 0..k * 3 / 4 {
                occupied[y * k + x] = 1;
            }
        }
        proto::WorldSpec {
            lower: vec![0.0, 0.0],
            upper: vec![1.0, 1.0],
            cells: vec![cells, cells],
            occupancy: Some(proto::OccupancyGrid {
                shape: vec![k as u32, k as u32],
                occupied,
            }),
            ..Default::default()
        }
    }

    /// An occupancy grid's coverage is counted in `limits.max_obstacle_checks` (per neuron,
    /// the grid cells of its window or the prefix counts that replace them), so a grid request
    /// past the limit is refused naming it, and one within it is built.
    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn a_grid_world_is_counted_in_the_obstacle_tests() {
        let mut config = ServiceConfig::default();
        // 64² neurons over 512² grid cells: a window spans 9 x 9 cells, 16 prefix counts
        // replace them, three passes: 48 tests per neuron, 196 608 in all; 32²: 49 152
        config.limits.max_obstacle_checks = 100_000;
        let (_server, mut c) = start(config, Arc::new(NoWeights)).await;
        let e = c
            .create_session(create_req(grid_world(64), rotation()))
            .await
            .expect_err("refused");
        assert_eq!(e.code(), Code::ResourceExhausted, "{e:?}");
        assert!(
            e.message().contains("limits.max_obstacle_checks")
                && e.message().contains("occupancy grid"),
            "{e:?}"
        );
        let open = c
            .list_sessions(proto::ListSessionsRequest {})
            .await
            .unwrap();
        assert!(open.into_inner().sessions.is_empty(), "nothing was built");
        let s = common::create(&mut c, create_req(grid_world(32), rotation())).await;
        assert!(s.active_neurons > 0 && s.active_neurons < 32 * 32, "{s:?}");
    }
}

/// Sessions share the layers' threads fairly.
mod fairness {
    use super::*;
    use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};

    fn dipole(cells: u32, solver: &str) -> proto::CreateSessionRequest {
        proto::CreateSessionRequest {
            controller: Some(proto::ControllerSpec {
                solver: solver.into(),
                // relaxed at every tick
                field: "dipole".into(),
                ..Default::default()
            }),
            ..create_req(world(cells), rotation())
        }
    }

    /// On one layers thread, a session whose four streams keep long ticks queued never holds
    /// another session's tick back by more than one of its own: between a short session's
    /// request and its reply the long session finishes at most one tick (two, counting one
    /// reply still in flight to the client).
    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn a_long_tick_holds_back_another_session_by_one_tick_at_most() {
        let mut config = ServiceConfig::default();
        config.runtime.layer_threads = 1;
        let (_server, mut c) = start(config, Arc::new(NoWeights)).await;
        let long = common::create(&mut c, dipole(128, "cg")).await.session_id;
        let short = common::create(&mut c, dipole(8, "direct")).await.session_id;
        let done = Arc::new(AtomicU64::new(0));
        let stop = Arc::new(AtomicBool::new(false));
        let mut streams = Vec::new();
        for k in 0..4u64 {
            let (mut c, long, done, stop) = (c.clone(), long.clone(), done.clone(), stop.clone());
            streams.push(tokio::spawn(async move {
                // two states in turn, so that every tick relaxes anew
                let state = |i: u64| {
                    if (i + k) % 2 == 0 {
                        [0.9, 0.9]
                    } else {
                        [0.6, 0.9]
                    }
                };
                let (tx, mut rx) =
                    common::open_control(&mut c, tick(&long, 0, &state(0), &[0.1, 0.1]), 1).await;
                let mut i = 0;
                while rx.message().await.unwrap().is_some() {
                    done.fetch_add(1, Ordering::SeqCst);
                    if stop.load(Ordering::SeqCst) {
                        break;
                    }
                    i += 1;
                    if tx.send(tick("", i, &state(i), &[0.1, 0.1])).await.is_err() {
                        break;
                    }
                }
            }));
        }
        // the long session is busy before the short one starts
        while done.load(Ordering::SeqCst) < 8 {
            tokio::task::yield_now().await;
        }
        let (tx, mut rx) =
            common::open_control(&mut c, tick(&short, 0, &[0.9, 0.9], &[0.1, 0.1]), 1).await;
        let mut before = done.load(Ordering::SeqCst);
        let mut held_back = Vec::new();
        for i in 1..=20u64 {
            rx.message().await.unwrap().expect("a reply");
            held_back.push(done.load(Ordering::SeqCst) - before);
            before = done.load(Ordering::SeqCst);
            tx.send(tick("", i, &[0.9, 0.9 - 0.01 * i as f64], &[0.1, 0.1]))
                .await
                .unwrap();
        }
        stop.store(true, Ordering::SeqCst);
        drop(tx);
        for s in streams {
            s.await.unwrap();
        }
        let worst = *held_back.iter().max().unwrap();
        assert!(
            worst <= 2,
            "long ticks finished while a short tick waited: {held_back:?}"
        );
    }
}

/// Sessions with equal worlds share one (one `world_id`, its bytes in `world_bytes`); UpdateWorld
/// gives a session a world of its own and leaves the others on the old one.
#[tokio::test]
async fn equal_worlds_share_one_id_until_one_is_updated() {
    let (_server, mut c) = common::start_default().await;
    let mut w = world(24);
    w.obstacles = vec![ball([0.5, 0.5], 0.2)];
    let a = common::create(&mut c, create_req(w.clone(), linear())).await;
    let b = common::create(&mut c, create_req(w.clone(), linear())).await;
    assert!(!a.world_id.is_empty());
    assert_eq!(a.world_id, b.world_id);
    assert_eq!(a.world_bytes, b.world_bytes);
    assert!(a.world_bytes > 0);
    let mut other = w.clone();
    other.obstacles = vec![ball([0.5, 0.5], 0.1)];
    let o = common::create(&mut c, create_req(other, linear())).await;
    assert_ne!(o.world_id, a.world_id);

    let upd = c
        .update_world(proto::UpdateWorldRequest {
            session_id: a.session_id.clone(),
            world: Some(proto::WorldSpec {
                obstacles: vec![ball([0.3, 0.3], 0.1)],
                ..Default::default()
            }),
        })
        .await
        .unwrap()
        .into_inner();
    assert_ne!(upd.world_id, a.world_id);
    assert_ne!(upd.world_id, o.world_id);
    let b_now = common::info(&mut c, &b.session_id).await;
    assert_eq!(
        b_now.world_id, b.world_id,
        "the other session keeps its world"
    );
    assert_eq!(b_now.active_neurons, b.active_neurons);
    assert_ne!(upd.active_neurons, b_now.active_neurons);
}

/// `world_ref` stands for a live world's spec: a fleet sends its map once.
#[tokio::test]
async fn world_ref_names_a_live_world_in_place_of_its_spec() {
    let (_server, mut c) = common::start_default().await;
    let mut w = world(20);
    w.obstacles = vec![ball([0.5, 0.5], 0.2)];
    let a = common::create(&mut c, create_req(w.clone(), linear())).await;
    let by_ref = |id: &str| proto::CreateSessionRequest {
        world_ref: id.to_string(),
        plant: Some(linear()),
        ..Default::default()
    };
    let b = common::create(&mut c, by_ref(&a.world_id)).await;
    assert_eq!(b.world_id, a.world_id);
    assert_eq!(b.active_neurons, a.active_neurons);
    assert_eq!(b.cells, a.cells);

    // both at once, and an id no world has
    let mut both = by_ref(&a.world_id);
    both.world = Some(w.clone());
    let e = c.create_session(both).await.unwrap_err();
    assert_eq!(e.code(), Code::InvalidArgument, "{e:?}");
    let e = c.create_session(by_ref("w999-0")).await.unwrap_err();
    assert_eq!(e.code(), Code::NotFound, "{e:?}");

    // an updated world can be named too, and stands for the new obstacles
    let upd = c
        .update_world(proto::UpdateWorldRequest {
            session_id: a.session_id.clone(),
            world: Some(proto::WorldSpec {
                obstacles: vec![ball([0.3, 0.7], 0.1)],
                ..Default::default()
            }),
        })
        .await
        .unwrap()
        .into_inner();
    let u = common::create(&mut c, by_ref(&upd.world_id)).await;
    assert_eq!(u.world_id, upd.world_id);
    assert_eq!(u.active_neurons, upd.active_neurons);

    // once no session holds a world, its id names nothing
    let old = b.world_id.clone();
    c.close_session(proto::SessionRef {
        session_id: b.session_id.clone(),
    })
    .await
    .unwrap();
    let e = c.create_session(by_ref(&old)).await.unwrap_err();
    assert_eq!(e.code(), Code::NotFound, "{e:?}");
}

/// Fleets: sessions that name one fleet see each other as moving obstacles.
mod fleets {
    use super::*;
    use neuropilot::apps::bench::fleet_scenario::{run, Scenario, ScenarioOptions};
    use neuropilot::model::grid::dist;

    /// An open `k × k` map over `[0, k]²`.
    fn open(k: u32) -> proto::WorldSpec {
        proto::WorldSpec {
            lower: vec![0.0, 0.0],
            upper: vec![f64::from(k), f64::from(k)],
            cells: vec![k, k],
            ..Default::default()
        }
    }

    /// A fleet member of radius 1.5 on `world` (a holonomic plant: its control is its velocity).
    fn member(world: proto::WorldSpec, fleet: &str) -> proto::CreateSessionRequest {
        let mut req = neuropilot::client::session(world, neuropilot::client::holonomic_plant(2));
        req.plant.as_mut().unwrap().radius = 1.5;
        let mut spec = req.controller.clone().unwrap_or_default();
        spec.fleet = fleet.into();
        req.controller = Some(spec);
        req
    }

    fn temp(name: &str) -> std::path::PathBuf {
        std::env::temp_dir().join(format!("neuropilot-fleet-{}-{name}", std::process::id()))
    }

    #[tokio::test]
    async fn members_need_one_world_and_the_descent_field_and_keep_their_world() {
        let (_server, mut c) = common::start_default().await;
        let a = common::create(&mut c, member(open(32), "f")).await;
        assert_eq!((a.fleet.as_str(), a.radius), ("f", 1.5));
        // the radius inflates the world's obstacles: clearance = half a spacing + radius
        assert_eq!(a.clearance, 2.0);
        let b = common::create(&mut c, member(open(32), "f")).await;
        assert_eq!(b.world_id, a.world_id);
        let e = c.create_session(member(open(16), "f")).await.unwrap_err();
        assert_eq!(e.code(), Code::FailedPrecondition, "{e:?}");
        assert!(e.message().contains(&a.world_id), "{}", e.message());
        // another radius is another clearance, so another world
        let mut r = member(open(32), "f");
        r.plant.as_mut().unwrap().radius = 1.0;
        let e = c.create_session(r).await.unwrap_err();
        assert_eq!(e.code(), Code::FailedPrecondition, "{e:?}");
        let mut d = member(open(32), "g");
        d.controller.as_mut().unwrap().field = "dipole".into();
        let e = c.create_session(d).await.unwrap_err();
        assert_eq!(e.code(), Code::InvalidArgument, "{e:?}");
        assert!(e.message().contains("controller.fleet"), "{}", e.message());
        for bad in [-1.0, f64::NAN, f64::INFINITY, 16.0] {
            let mut r = member(open(32), "h");
            r.plant.as_mut().unwrap().radius = bad;
            let e = c.create_session(r).await.unwrap_err();
            assert_eq!(e.code(), Code::InvalidArgument, "radius {bad}: {e:?}");
            assert!(e.message().contains("plant.radius"), "{}", e.message());
        }
        let e = c
            .update_world(proto::UpdateWorldRequest {
                session_id: a.session_id.clone(),
                world: Some(proto::WorldSpec {
                    obstacles: vec![ball([16.0, 16.0], 2.0)],
                    ..Default::default()
                }),
            })
            .await
            .unwrap_err();
        assert_eq!(e.code(), Code::FailedPrecondition, "{e:?}");
        assert_eq!(
            common::info(&mut c, &b.session_id).await.world_id,
            a.world_id
        );
    }

    /// Robot `id` ticked over StreamControl from `start` to `target`, its control integrated
    /// here: its path.
    async fn drive_past(
        c: &mut Client,
        id: &str,
        start: [f64; 2],
        target: [f64; 2],
    ) -> (Vec<[f64; 2]>, bool) {
        let (tx, mut replies) = common::open_control(c, tick(id, 0, &start, &target), 2).await;
        let mut q = start;
        let mut path = vec![q];
        for seq in 1..600u64 {
            let r = replies.message().await.unwrap().unwrap();
            if r.reached {
                return (path, true);
            }
            for (x, u) in q.iter_mut().zip(&r.control) {
                *x += u / 3.0;
            }
            path.push(q);
            tx.send(tick("", seq, &q, &[])).await.unwrap();
        }
        (path, false)
    }

    #[tokio::test]
    async fn a_member_is_avoided_where_it_stands_until_its_session_closes() {
        let (_server, mut c) = common::start_default().await;
        let parked = common::create(&mut c, member(open(32), "f")).await;
        let robot = common::create(&mut c, member(open(32), "f")).await;
        let at = [16.5, 16.7];
        // one tick makes the parked robot's state its latest, for good
        let (_tx, mut r) =
            common::open_control(&mut c, tick(&parked.session_id, 0, &at, &[28.5, 28.5]), 1).await;
        r.message().await.unwrap().unwrap();
        let (path, reached) =
            drive_past(&mut c, &robot.session_id, [4.5, 16.5], [28.5, 16.5]).await;
        assert!(reached, "ended at {:?}", path.last());
        let closest = path
            .iter()
            .map(|q| dist(q, &at))
            .fold(f64::INFINITY, f64::min);
        assert!(closest >= 3.0, "came within {closest} of the parked robot");
        // inside the parked robot's disc the robot still gets a control, and it leads away
        let (_t2, mut r2) = common::open_control(
            &mut c,
            tick(&robot.session_id, 0, &[17.3, 16.7], &[28.5, 16.5]),
            1,
        )
        .await;
        let u = r2.message().await.unwrap().unwrap().control;
        assert!(
            u[0] > 0.0 && u.iter().any(|x| *x != 0.0),
            "control {u:?} at 0.8 from the centre"
        );
        drop((_t2, r2));
        // closed, it is no obstacle: the same drive goes straight through where it stood
        c.close_session(proto::SessionRef {
            session_id: parked.session_id.clone(),
        })
        .await
        .unwrap();
        let (path, reached) =
            drive_past(&mut c, &robot.session_id, [4.5, 16.5], [28.5, 16.5]).await;
        assert!(reached);
        let closest = path
            .iter()
            .map(|q| dist(q, &at))
            .fold(f64::INFINITY, f64::min);
        assert!(closest < 1.0, "still avoided after the close: {closest}");
    }

    #[tokio::test]
    async fn a_server_side_drive_avoids_a_member_too() {
        let (_server, mut c) = common::start_default().await;
        let parked = common::create(&mut c, member(open(32), "f")).await;
        let robot = common::create(&mut c, member(open(32), "f")).await;
        let at = [16.5, 16.2];
        let (_tx, mut r) =
            common::open_control(&mut c, tick(&parked.session_id, 0, &at, &[28.5, 28.5]), 1).await;
        r.message().await.unwrap().unwrap();
        let mut steps = common::drive(
            &mut c,
            common::drive_request(&robot.session_id, &[4.5, 16.5], &[28.5, 16.5]),
        )
        .await;
        let mut closest = f64::INFINITY;
        let mut last = None;
        while let Some(s) = steps.message().await.unwrap() {
            closest = closest.min(dist(&s.state, &at));
            last = Some(s);
        }
        let last = last.unwrap();
        assert!(last.reply.unwrap().reached, "ended at {:?}", last.state);
        assert!(closest >= 3.0, "came within {closest} of the parked robot");
    }

    /// Runs `o` with the fleet and without: with it every one of `robots` reaches and no two
    /// ever come closer than the sum of their radii; without it some do. The JSON of the run with
    /// the fleet.
    async fn apart_only_with_the_fleet(
        url: &str,
        o: &ScenarioOptions,
        robots: usize,
    ) -> serde_json::Value {
        let v = run(url, o).await.unwrap();
        assert_eq!(v["robots"], robots);
        assert_eq!(v["all_reached"], true, "{v}");
        assert_eq!(v["separation_violations"], 0, "{v}");
        assert!(v["min_gap"].as_f64().unwrap() >= 0.0, "{v}");
        let unset = ScenarioOptions {
            fleet: false,
            out: None,
            ..o.clone()
        };
        let unset = run(url, &unset).await.unwrap();
        assert!(
            unset["separation_violations"].as_u64().unwrap() > 0,
            "{unset}"
        );
        v
    }

    /// The swap at full size: 8 robots through the centre of an open 64² map.
    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn eight_robots_swap_corners_apart_and_only_the_fleet_keeps_them_apart() {
        let (server, _c) = common::start_default().await;
        let out = temp("swap");
        let o = ScenarioOptions {
            out: Some(out.clone()),
            ..ScenarioOptions::new(Scenario::Swap)
        };
        let v = apart_only_with_the_fleet(&server.url(), &o, 8).await;
        for k in ["paths", "picture"] {
            let p = std::path::PathBuf::from(v[k].as_str().unwrap());
            assert!(std::fs::metadata(&p).unwrap().len() > 0, "{k} at {p:?}");
        }
        let _ = std::fs::remove_dir_all(out);
    }

    /// The crossing on a 112² map (the bench's is 128²): two groups of 16 through a junction.
    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn two_groups_of_sixteen_cross_a_junction_apart_and_only_the_fleet_keeps_them_apart() {
        let (server, _c) = common::start_default().await;
        let o = ScenarioOptions {
            size: 112,
            ..ScenarioOptions::new(Scenario::Crossing)
        };
        apart_only_with_the_fleet(&server.url(), &o, 32).await;
    }
}
