//! The service against hostile and careless clients: every request here is built to cost too much,
//! never end, echo megabytes back or trip a fault. Each test asserts the request's status, that
//! `grpc.health.v1` still answered and that a well-behaved session on the same server kept ticking
//! ([`Harness::alive`]). Bounds on time are generous (seconds): they say "it ended", not "it was
//! fast"; the soak bench measures the latencies.

mod common;

use neuropilot::client::{paper_plant, rotation_plant, session, world};
use neuropilot::grpc::proto::{self, plant_spec};
use neuropilot::grpc::RunningServer;
use neuropilot::service::{MemoryWeights, NoWeights, ServiceConfig, WeightsStore};
use std::sync::Arc;
use std::time::Duration;
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tonic::Code;

/// Long enough for anything that ends to have ended (debug builds, a loaded machine).
const ENDS: Duration = Duration::from_secs(60);
/// Health and a well-behaved tick must come back within this while a hostile request runs.
const ANSWERS: Duration = Duration::from_secs(10);

/// A server, a client and a well-behaved control stream on a session of its own.
struct Harness {
    server: RunningServer,
    client: common::Client,
    health: tonic_health::pb::health_client::HealthClient<tonic::transport::Channel>,
    good_tx: mpsc::Sender<proto::ControlRequest>,
    good_rx: tonic::Streaming<proto::ControlReply>,
    seq: u64,
}

fn good_session() -> proto::CreateSessionRequest {
    session(common::square(10), rotation_plant(1.0))
}

/// A tick of the well-behaved session's kind: from the upper right towards the lower left.
fn good_tick(id: &str, seq: u64) -> proto::ControlRequest {
    common::tick(id, seq, &[0.8, 0.8], &[0.2, 0.2])
}

impl Harness {
    async fn new() -> Harness {
        Self::with(ServiceConfig::default(), Arc::new(NoWeights)).await
    }

    async fn with(config: ServiceConfig, weights: Arc<dyn WeightsStore>) -> Harness {
        let (server, mut client) = common::start(config, weights).await;
        let channel = tonic::transport::Endpoint::from_shared(server.url())
            .unwrap()
            .connect()
            .await
            .unwrap();
        let health = tonic_health::pb::health_client::HealthClient::new(channel);
        let id = common::create(&mut client, good_session()).await.session_id;
        let (good_tx, mut good_rx) = common::open_control(&mut client, good_tick(&id, 0), 4).await;
        good_rx.message().await.unwrap().expect("a first reply");
        Harness {
            server,
            client,
            health,
            good_tx,
            good_rx,
            seq: 0,
        }
    }

    /// Health answers SERVING and the well-behaved stream answers a tick, each within
    /// [`ANSWERS`].
    async fn alive(&mut self, during: &str) {
        let req = tonic_health::pb::HealthCheckRequest {
            service: String::new(),
        };
        let h = tokio::time::timeout(ANSWERS, self.health.check(req))
            .await
            .unwrap_or_else(|_| panic!("{during}: health did not answer within {ANSWERS:?}"))
            .unwrap_or_else(|e| panic!("{during}: health failed: {e}"));
        assert_eq!(h.into_inner().status, 1, "{during}: health says SERVING");
        self.seq += 1;
        self.good_tx
            .send(proto::ControlRequest {
                seq: self.seq,
                state: vec![0.8 - 0.001 * (self.seq % 100) as f64, 0.8],
                ..Default::default()
            })
            .await
            .unwrap();
        let r = tokio::time::timeout(ANSWERS, self.good_rx.message())
            .await
            .unwrap_or_else(|_| {
                panic!("{during}: the good session did not tick within {ANSWERS:?}")
            })
            .unwrap_or_else(|e| panic!("{during}: the good session's stream failed: {e}"))
            .expect("a reply");
        assert_eq!(r.seq, self.seq, "{during}");
        assert_eq!(r.control.len(), 4, "{during}");
    }

    /// Creates a session (panics on failure).
    async fn create(&mut self, req: proto::CreateSessionRequest) -> String {
        common::create(&mut self.client, req).await.session_id
    }

    async fn info(&mut self, id: &str) -> proto::SessionInfo {
        common::info(&mut self.client, id).await
    }

    /// Waits (bounded by [`ENDS`]) until `id` has no running stream or job.
    async fn until_idle(&mut self, id: &str, what: &str) {
        let deadline = tokio::time::Instant::now() + ENDS;
        loop {
            let info = self
                .client
                .list_sessions(proto::ListSessionsRequest {})
                .await
                .unwrap()
                .into_inner();
            match info.sessions.iter().find(|s| s.session_id == id) {
                Some(s) if s.active_streams > 0 => {}
                _ => return,
            }
            assert!(
                tokio::time::Instant::now() < deadline,
                "{what}: the work did not stop within {ENDS:?}"
            );
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
    }
}

fn code_of<T>(r: Result<T, tonic::Status>) -> (Code, String) {
    match r {
        Ok(_) => (Code::Ok, String::new()),
        Err(s) => (s.code(), s.message().to_string()),
    }
}

/// A refusal with code `want` whose message is short and names `field`.
fn assert_refused<T>(r: Result<T, tonic::Status>, want: Code, field: &str, what: &str) {
    let (code, msg) = code_of(r);
    assert_eq!(code, want, "{what}: {msg}");
    assert_short_naming(&msg, field, what);
}

/// A message that is short and names `field`.
fn assert_short_naming(msg: &str, field: &str, what: &str) {
    assert!(
        msg.len() <= 1024,
        "{what}: a {} byte message: {}…",
        msg.len(),
        &msg[..200.min(msg.len())]
    );
    assert!(
        msg.contains(field),
        "{what}: the message names {field:?}: {msg}"
    );
}

/// A linear plant of `m` controls with row-major gain `f` (`n` rows, for the reader).
fn linear(_n: usize, m: usize, f: Vec<f64>) -> proto::PlantSpec {
    proto::PlantSpec {
        kind: Some(plant_spec::Kind::Linear(proto::LinearPlant {
            controls: m as u32,
            f,
        })),
        ..Default::default()
    }
}

/// The identity gain on `n` axes.
fn identity(n: usize) -> proto::PlantSpec {
    let mut f = vec![0.0; n * n];
    for i in 0..n {
        f[i * n + i] = 1.0;
    }
    linear(n, n, f)
}

fn unit_world(n: usize, cells: u32) -> proto::WorldSpec {
    world(&vec![0.0; n], &vec![1.0; n], &vec![cells; n], vec![])
}

/// A hostile request, the status it must get and the field its message must name.
type Case<R> = (&'static str, R, Code, &'static str);

/// Every CreateSession built to abort, exhaust or confuse the server.
fn hostile_sessions() -> Vec<Case<proto::CreateSessionRequest>> {
    let ball = |c: [f64; 2], r: f64| neuropilot::client::ball(&c, r);
    let many_balls: Vec<proto::Obstacle> = (0..100_000)
        .map(|k| {
            ball(
                [(k % 256) as f64 / 256.0, (k / 256 % 256) as f64 / 256.0],
                0.001,
            )
        })
        .collect();
    let adapt = |mut r: proto::CreateSessionRequest| {
        r.controller = Some(proto::ControllerSpec {
            adapt: true,
            ..Default::default()
        });
        r
    };
    let long = "w".repeat(100_000);
    vec![
        (
            // the learner's table is cells x controls: 2e6 x 2e5 doubles
            "1-D, 2M cells, 200000 controls, adapting",
            adapt(session(
                world(&[0.0], &[1.0], &[2_000_000], vec![]),
                linear(1, 200_000, vec![1.0; 200_000]),
            )),
            Code::ResourceExhausted,
            "controls",
        ),
        (
            "1-D, 2M cells, 1000 controls, adapting (the memory estimate)",
            adapt(session(
                world(&[0.0], &[1.0], &[2_000_000], vec![]),
                linear(1, 1000, vec![1.0; 1000]),
            )),
            Code::ResourceExhausted,
            "bytes",
        ),
        (
            "2-D, 1000 controls, adapting, 1000^2 cells",
            adapt(session(
                unit_world(2, 1000),
                linear(
                    2,
                    1000,
                    (0..2000).map(|k| ((k / 1000 + k) % 2) as f64).collect(),
                ),
            )),
            Code::ResourceExhausted,
            "bytes",
        ),
        (
            "100k ball obstacles on 256^2",
            session(
                world(&[0.0, 0.0], &[1.0, 1.0], &[256, 256], many_balls),
                rotation_plant(1.0),
            ),
            Code::ResourceExhausted,
            "obstacles",
        ),
        (
            "a box of +-1e308",
            session(
                world(&[-1e308, -1e308], &[1e308, 1e308], &[8, 8], vec![]),
                rotation_plant(1.0),
            ),
            Code::InvalidArgument,
            "box",
        ),
        (
            "a box too thin for its coordinates",
            session(
                world(&[1e9, 0.0], &[1e9 + 1e-7, 1.0], &[8, 8], vec![]),
                rotation_plant(1.0),
            ),
            Code::InvalidArgument,
            "box",
        ),
        (
            "a receptive field of 64 spacings on 150^3",
            {
                let mut w = unit_world(3, 150);
                w.receptive_field = 64.0;
                session(w, identity(3))
            },
            Code::ResourceExhausted,
            "receptive_field",
        ),
        (
            "a receptive field of 10^4 spacings",
            {
                let mut w = unit_world(2, 8);
                w.receptive_field = 1e4;
                session(w, rotation_plant(1.0))
            },
            Code::InvalidArgument,
            "receptive field",
        ),
        (
            "200 axes",
            session(unit_world(200, 2), identity(2)),
            Code::InvalidArgument,
            "axes",
        ),
        (
            "neurons past the limit",
            session(unit_world(3, 1000), identity(3)),
            Code::ResourceExhausted,
            "neurons",
        ),
        (
            "a lower bound of 100000 entries",
            session(
                proto::WorldSpec {
                    lower: vec![0.0; 100_000],
                    upper: vec![1.0, 1.0],
                    cells: vec![8, 8],
                    ..Default::default()
                },
                rotation_plant(1.0),
            ),
            Code::InvalidArgument,
            "world.lower",
        ),
        (
            "a NaN in the box",
            session(
                world(&[0.0, f64::NAN], &[1.0, 1.0], &[8, 8], vec![]),
                rotation_plant(1.0),
            ),
            Code::InvalidArgument,
            "world.lower",
        ),
        (
            "a rank-deficient gain",
            session(unit_world(2, 8), linear(2, 2, vec![1.0, 1.0, 1.0, 1.0])),
            Code::InvalidArgument,
            "rank",
        ),
        (
            "a gain that is not n x m",
            session(unit_world(2, 8), linear(2, 3, vec![1.0; 7])),
            Code::InvalidArgument,
            "plant.linear.f",
        ),
        (
            "a 100000-character weights name",
            common::learned(&long, good_session()),
            Code::InvalidArgument,
            "controller.weights",
        ),
        (
            "an unknown command source",
            proto::CreateSessionRequest {
                controller: Some(proto::ControllerSpec {
                    commands: 99,
                    ..Default::default()
                }),
                ..good_session()
            },
            Code::InvalidArgument,
            "controller.commands",
        ),
        (
            "an unknown solver of 100000 characters",
            proto::CreateSessionRequest {
                controller: Some(proto::ControllerSpec {
                    solver: long.clone(),
                    ..Default::default()
                }),
                ..good_session()
            },
            Code::InvalidArgument,
            "controller.solver",
        ),
        (
            "an occupancy grid whose bytes do not fit its shape",
            session(
                proto::WorldSpec {
                    lower: vec![0.0, 0.0],
                    upper: vec![1.0, 1.0],
                    occupancy: Some(proto::OccupancyGrid {
                        shape: vec![u32::MAX, u32::MAX],
                        occupied: vec![0; 16],
                    }),
                    ..Default::default()
                },
                rotation_plant(1.0),
            ),
            Code::ResourceExhausted,
            "neurons",
        ),
        (
            "a negative clearance",
            {
                let mut w = unit_world(2, 8);
                w.clearance = Some(-1.0);
                session(w, rotation_plant(1.0))
            },
            Code::InvalidArgument,
            "world.clearance",
        ),
        (
            "an infinite speed",
            proto::CreateSessionRequest {
                controller: Some(proto::ControllerSpec {
                    speed: f64::INFINITY,
                    ..Default::default()
                }),
                ..good_session()
            },
            Code::InvalidArgument,
            "controller.speed",
        ),
        (
            "an adaptation rate of 5",
            proto::CreateSessionRequest {
                controller: Some(proto::ControllerSpec {
                    adapt: true,
                    adapt_rate: 5.0,
                    ..Default::default()
                }),
                ..good_session()
            },
            Code::InvalidArgument,
            "controller.adapt_rate",
        ),
        (
            "no plant",
            proto::CreateSessionRequest {
                plant: None,
                ..good_session()
            },
            Code::InvalidArgument,
            "plant",
        ),
    ]
}

/// Every CreateSession built to abort, exhaust or confuse the server gets its status, in turn,
/// on one server that keeps serving.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn hostile_sessions_are_refused_before_any_work() {
    let mut h = Harness::new().await;
    let cases = hostile_sessions();
    assert!(cases.len() >= 20);
    for (what, req, want, field) in cases {
        assert_refused(h.client.create_session(req).await, want, field, what);
        h.alive(what).await;
    }
    // what was refused holds no memory
    let sessions = h
        .client
        .list_sessions(proto::ListSessionsRequest {})
        .await
        .unwrap()
        .into_inner()
        .sessions;
    assert_eq!(sessions.len(), 1, "only the good session is open");
    h.server.shutdown().await.unwrap();
}

/// A full-rank gain far below f0's scale is a plant like any other (its rank is judged relative
/// to its own scale).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_tiny_full_rank_gain_is_accepted() {
    let mut h = Harness::new().await;
    let f0 = [1.0, 0.0, -1.0, 0.0, 0.0, 1.0, 0.0, -1.0];
    let tiny: Vec<f64> = f0.iter().map(|x| x * 1e-12).collect();
    let id = h
        .create(session(unit_world(2, 8), linear(2, 4, tiny)))
        .await;
    assert_eq!(h.info(&id).await.controls, 4);
    h.alive("a tiny gain").await;
    h.server.shutdown().await.unwrap();
}

/// The session the hostile Learns run on.
fn learning_session() -> proto::CreateSessionRequest {
    session(unit_world(2, 12), paper_plant())
}

/// Learns refused before any work on session `id` (of [`learning_session`]'s kind).
fn hostile_learns(id: &str) -> Vec<Case<proto::LearnRequest>> {
    let learn = |samples: u64| proto::LearnRequest {
        session_id: id.to_string(),
        samples,
        seed: 3,
        ..Default::default()
    };
    let long = "n".repeat(10_000);
    vec![
        ("no samples", learn(0), Code::InvalidArgument, "samples"),
        (
            "more samples than allowed",
            learn(u64::MAX),
            Code::InvalidArgument,
            "samples",
        ),
        (
            "a NaN amplitude",
            proto::LearnRequest {
                amplitude: f64::NAN,
                ..learn(10)
            },
            Code::InvalidArgument,
            "amplitude",
        ),
        (
            "a rate of 7 with the constant schedule",
            proto::LearnRequest {
                schedule: "constant".into(),
                rate: 7.0,
                ..learn(10)
            },
            Code::InvalidArgument,
            "rate",
        ),
        (
            "an unknown rule",
            proto::LearnRequest {
                rule: long.clone(),
                ..learn(10)
            },
            Code::InvalidArgument,
            "rule",
        ),
        (
            "a 10000-character save_as",
            proto::LearnRequest {
                save_as: long.clone(),
                ..learn(10)
            },
            Code::InvalidArgument,
            "save_as",
        ),
        (
            "a save_as that is a path",
            proto::LearnRequest {
                save_as: "../../etc/passwd".into(),
                ..learn(10)
            },
            Code::InvalidArgument,
            "save_as",
        ),
        (
            "a 10000-character shm_plant",
            proto::LearnRequest {
                shm_plant: long.clone(),
                ..learn(10)
            },
            Code::InvalidArgument,
            "shm_plant",
        ),
        (
            "a report after every 10^12 samples' work",
            proto::LearnRequest {
                report_every: 40_000_000,
                ..learn(50_000_000)
            },
            Code::ResourceExhausted,
            "report_every",
        ),
    ]
}

/// Learn requests built never to end, or to cost without bound, end (or are refused) and leave
/// the server serving.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn hostile_learning_ends_or_is_refused() {
    let mut h = Harness::new().await;
    let id = h.create(learning_session()).await;
    let learn = |samples: u64| proto::LearnRequest {
        session_id: id.clone(),
        samples,
        seed: 3,
        ..Default::default()
    };
    // refused before any work: each names its field
    let refused = hostile_learns(&id);
    for (what, req, want, field) in refused {
        assert_refused(h.client.learn(req).await, want, field, what);
        h.alive(what).await;
    }

    // an amplitude that leaves the box at every babbled move: INVALID_ARGUMENT, not a spin
    let mut s = common::learn(
        &mut h.client,
        proto::LearnRequest {
            amplitude: 1e9,
            ..learn(100)
        },
    )
    .await;
    let e = tokio::time::timeout(ENDS, common::end_of(&mut s))
        .await
        .expect("an amplitude of 1e9 ends")
        .expect("an amplitude of 1e9 fails");
    assert_eq!(e.code(), Code::InvalidArgument, "{e}");
    assert_short_naming(e.message(), "amplitude", "amplitude 1e9");
    h.until_idle(&id, "amplitude 1e9").await;
    h.alive("after amplitude 1e9").await;

    // 50M samples, cancelled: the babbling stops (the session's job ends) and the weights seen
    // so far are installed
    let mut s = common::learn(&mut h.client, learn(50_000_000)).await;
    h.alive("while 50M samples run").await;
    let _ = tokio::time::timeout(Duration::from_millis(300), s.message()).await;
    drop(s);
    h.until_idle(&id, "50M samples, cancelled").await;
    assert_eq!(h.info(&id).await.commands, "learn-rpc");
    h.alive("after 50M samples were cancelled").await;

    // closing the session mid-learn ends the stream with ABORTED and the job with it
    let mut s = common::learn(&mut h.client, learn(50_000_000)).await;
    h.client
        .close_session(proto::SessionRef {
            session_id: id.clone(),
        })
        .await
        .unwrap();
    let end = tokio::time::timeout(ENDS, common::end_of(&mut s))
        .await
        .expect("a learn on a closed session ends");
    assert_eq!(end.expect("aborted").code(), Code::Aborted);
    h.alive("after closing a learning session").await;
    h.server.shutdown().await.unwrap();
}

/// One sample on a 10-D session used to sample the progress report's speed field at 8^10
/// points; now the report costs a bounded amount and the request ends.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn one_sample_on_a_ten_dimensional_session_ends() {
    let mut h = Harness::new().await;
    let id = h.create(session(unit_world(10, 2), identity(10))).await;
    let mut s = common::learn(
        &mut h.client,
        proto::LearnRequest {
            session_id: id.clone(),
            samples: 1,
            ..Default::default()
        },
    )
    .await;
    h.alive("while a 10-D sample runs").await;
    let last = tokio::time::timeout(ENDS, common::progress(&mut s))
        .await
        .expect("one 10-D sample ends")
        .pop()
        .expect("progress");
    assert!(last.done);
    assert_eq!(last.samples_done, 1);
    h.server.shutdown().await.unwrap();
}

/// GetField with a wide receptive field on a large world runs off the async workers: health and
/// the other sessions answer while it runs. Past its work limit, it is refused.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_heavy_field_does_not_block_the_server() {
    let mut h = Harness::new().await;
    let mut w = unit_world(2, 400);
    w.receptive_field = 64.0;
    let id = h.create(session(w, rotation_plant(1.0))).await;
    let req = proto::FieldRequest {
        session_id: id.clone(),
        state: vec![0.5, 0.5],
        target: vec![0.1, 0.1],
        samples_per_axis: 0,
    };
    let req_again = req.clone();
    let mut c = h.client.clone();
    let field = tokio::spawn(async move { c.get_field(req).await });
    h.alive("while a wide field is computed").await;
    let f = tokio::time::timeout(ENDS, field)
        .await
        .expect("the field ends")
        .unwrap()
        .expect("the field is computed")
        .into_inner();
    assert_eq!(f.activity.len(), 400 * 400);

    // samples x neurons past the limit
    assert_refused(
        h.client
            .get_field(proto::FieldRequest {
                samples_per_axis: 64,
                ..req_again
            })
            .await,
        Code::ResourceExhausted,
        "samples_per_axis",
        "a field of 4096 points on 400^2",
    );
    h.alive("after the refused field").await;
    h.server.shutdown().await.unwrap();
}

/// GetFields with absurd vectors, ids and sample counts on session `id`.
fn hostile_fields(id: &str) -> Vec<Case<proto::FieldRequest>> {
    let id = id.to_string();
    let huge = vec![0.5; 100_000];
    vec![
        (
            "a state of 100000 entries",
            proto::FieldRequest {
                session_id: id.clone(),
                state: huge.clone(),
                target: vec![0.1, 0.1],
                samples_per_axis: 0,
            },
            Code::InvalidArgument,
            "state",
        ),
        (
            "a target of 100000 entries",
            proto::FieldRequest {
                session_id: id.clone(),
                state: vec![0.5, 0.5],
                target: huge.clone(),
                samples_per_axis: 0,
            },
            Code::InvalidArgument,
            "target",
        ),
        (
            "a session id of 1 MB",
            proto::FieldRequest {
                session_id: "s".repeat(1 << 20),
                state: vec![0.5, 0.5],
                target: vec![0.1, 0.1],
                samples_per_axis: 0,
            },
            Code::NotFound,
            "session",
        ),
        (
            "u32::MAX samples per axis",
            proto::FieldRequest {
                session_id: id.clone(),
                state: vec![0.5, 0.5],
                target: vec![0.1, 0.1],
                samples_per_axis: u32::MAX,
            },
            Code::ResourceExhausted,
            "samples_per_axis",
        ),
    ]
}

/// Drives of absurd length or step, and shared-memory drives with what the plant owns, on `id`.
fn hostile_drives(id: &str) -> Vec<Case<proto::DriveRequest>> {
    let id = id.to_string();
    let drive = proto::DriveRequest {
        session_id: id.clone(),
        start: vec![0.8, 0.8],
        target: vec![0.2, 0.2],
        ..Default::default()
    };
    vec![
        (
            "u32::MAX steps",
            proto::DriveRequest {
                max_steps: u32::MAX,
                ..drive.clone()
            },
            Code::ResourceExhausted,
            "max_steps",
        ),
        (
            "a NaN dt",
            proto::DriveRequest {
                dt: f64::NAN,
                ..drive.clone()
            },
            Code::InvalidArgument,
            "dt",
        ),
        (
            "a shared-memory drive with a start",
            proto::DriveRequest {
                shm_plant: "somebody".into(),
                ..drive.clone()
            },
            Code::InvalidArgument,
            "start",
        ),
        (
            "a shared-memory drive with a dt",
            proto::DriveRequest {
                session_id: id.clone(),
                target: vec![0.2, 0.2],
                dt: 0.01,
                shm_plant: "somebody".into(),
                ..Default::default()
            },
            Code::InvalidArgument,
            "dt",
        ),
        (
            "a 10000-character shm_plant",
            proto::DriveRequest {
                session_id: id.clone(),
                target: vec![0.2, 0.2],
                shm_plant: "p".repeat(10_000),
                ..Default::default()
            },
            Code::InvalidArgument,
            "shm_plant",
        ),
    ]
}

/// Requests on streams and fields with absurd vectors and ids: short messages naming the field.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn absurd_vectors_and_ids_get_short_messages() {
    let mut h = Harness::new().await;
    let id = h.create(good_session()).await;
    let huge = vec![0.5; 100_000];
    let cases = hostile_fields(&id);
    for (what, req, want, field) in cases {
        assert_refused(h.client.get_field(req).await, want, field, what);
        h.alive(what).await;
    }
    // a control stream whose first state is 100000 numbers long
    let (_tx, mut s) =
        common::open_control(&mut h.client, common::tick(&id, 0, &huge, &[0.1, 0.1]), 2).await;
    let e = s.message().await.expect_err("refused");
    assert_eq!(e.code(), Code::InvalidArgument);
    assert_short_naming(e.message(), "state", "a stream's 100000-entry state");
    // a stream whose first message has no target
    let (_tx2, mut s) =
        common::open_control(&mut h.client, common::tick(&id, 0, &[0.5, 0.5], &[]), 2).await;
    let e = s.message().await.expect_err("refused");
    assert_eq!(e.code(), Code::InvalidArgument);
    assert_short_naming(e.message(), "target", "a stream without a target");
    for (what, req, want, field) in hostile_drives(&id) {
        let r = match h.client.drive(req).await {
            Ok(s) => s.into_inner().message().await.map(|_| ()),
            Err(e) => Err(e),
        };
        assert_refused(r, want, field, what);
        h.alive(what).await;
    }
    // an UpdateWorld that changes the lattice
    assert_refused(
        h.client
            .update_world(proto::UpdateWorldRequest {
                session_id: id.clone(),
                world: Some(unit_world(2, 9)),
            })
            .await,
        Code::InvalidArgument,
        "world",
        "an UpdateWorld of another lattice",
    );
    h.alive("after the bad UpdateWorld").await;
    h.server.shutdown().await.unwrap();
}

/// A Drive against a shared-memory plant that is not there waits for it (the attach timeout),
/// and meanwhile the same session's other streams tick: the layer is borrowed only once a plant
/// has published.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_absent_plant_stalls_nobody() {
    let mut config = ServiceConfig::default();
    config.runtime.shm_attach_timeout_ms = 4000;
    let mut h = Harness::with(config, Arc::new(NoWeights)).await;
    let id = h.create(good_session()).await;
    let mut drive = common::drive(
        &mut h.client,
        proto::DriveRequest {
            session_id: id.clone(),
            target: vec![0.2, 0.2],
            shm_plant: format!("nobody-{}", std::process::id()),
            ..Default::default()
        },
    )
    .await;
    // a tick on the same session answers while the drive is still waiting for its plant
    let (_tx, mut s) = common::open_control(&mut h.client, good_tick(&id, 1), 2).await;
    let reply = tokio::time::timeout(ENDS, s.message())
        .await
        .expect("the tick answers")
        .unwrap()
        .expect("a reply");
    assert_eq!(reply.seq, 1);
    let early = tokio::select! {
        biased;
        m = drive.message() => Some(m.map(|s| s.is_some())),
        _ = std::future::ready(()) => None,
    };
    assert!(
        early.is_none(),
        "the tick answered before the drive gave up on its plant: {early:?}"
    );
    let end = tokio::time::timeout(ENDS, drive.message())
        .await
        .expect("the drive gives up");
    assert_eq!(end.expect_err("no plant").code(), Code::Unavailable);
    h.alive("after the absent plant").await;
    h.server.shutdown().await.unwrap();
}

/// Too many sessions and too many streams on one session: RESOURCE_EXHAUSTED, and the server
/// keeps serving.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn session_and_stream_limits_hold() {
    let mut config = ServiceConfig::default();
    config.limits.max_sessions = 3;
    config.limits.max_streams_per_session = 2;
    let mut h = Harness::with(config, Arc::new(NoWeights)).await;
    let a = h.create(good_session()).await;
    h.create(good_session()).await;
    assert_refused(
        h.client.create_session(good_session()).await,
        Code::ResourceExhausted,
        "sessions",
        "a fourth session",
    );
    h.alive("after the session limit").await;
    let mut held = Vec::new();
    for k in 0..3 {
        let (tx, mut s) = common::open_control(&mut h.client, good_tick(&a, 0), 2).await;
        let r = s.message().await;
        if k < 2 {
            r.unwrap().expect("a reply");
        } else {
            let e = r.expect_err("a third stream");
            assert_eq!(e.code(), Code::ResourceExhausted);
            assert_short_naming(e.message(), "streams", "a third stream");
        }
        held.push((tx, s));
    }
    h.alive("after the stream limit").await;
    h.server.shutdown().await.unwrap();
}

fn temp_dir(tag: &str) -> std::path::PathBuf {
    let d = std::env::temp_dir().join(format!("np-hostile-{}-{tag}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

async fn learn_to_the_end(
    c: &mut common::Client,
    req: proto::LearnRequest,
) -> proto::LearnProgress {
    let mut s = common::learn(c, req).await;
    tokio::time::timeout(ENDS, common::progress(&mut s))
        .await
        .expect("learning ends")
        .pop()
        .expect("progress")
}

/// A save that fails (the weights exceed the store's size limit) keeps the learned weights
/// installed and says why in the final message; a weights file past the limit is refused when a
/// session asks for it.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_failed_save_keeps_the_learned_weights() {
    let dir = temp_dir("save");
    let store = neuropilot::formats::weights::WeightsDir::open(&dir)
        .unwrap()
        .with_max_bytes(256);
    let mut h = Harness::with(ServiceConfig::default(), Arc::new(store)).await;
    let id = h.create(session(unit_world(2, 8), paper_plant())).await;
    let last = learn_to_the_end(
        &mut h.client,
        proto::LearnRequest {
            session_id: id.clone(),
            samples: 2000,
            seed: 5,
            save_as: "big".into(),
            ..Default::default()
        },
    )
    .await;
    assert!(last.done);
    assert!(last.saved_as.is_empty(), "{last:?}");
    assert_short_naming(&last.save_error, "bytes", "the save error");
    let info = h.info(&id).await;
    assert_eq!(
        info.commands, "learn-rpc",
        "the learned weights are installed"
    );
    assert!(
        info.command_error.unwrap() < 0.99,
        "they are learned weights, not zeros: {:?}",
        info.command_error
    );
    assert!(!dir.join("big.safetensors").exists());
    h.alive("after the failed save").await;

    // a file past the limit: RESOURCE_EXHAUSTED before it is read
    // past the limit its contents do not matter: it is refused before it is read
    std::fs::write(dir.join("huge.safetensors"), vec![0u8; 10_000]).unwrap();
    assert_refused(
        h.client
            .create_session(common::learned(
                "huge",
                session(unit_world(2, 8), paper_plant()),
            ))
            .await,
        Code::ResourceExhausted,
        "bytes",
        "a weights file past the limit",
    );
    h.alive("after the large weights file").await;
    h.server.shutdown().await.unwrap();
}

/// Two Learns saving under one name at once: afterwards the file on disk is what both sessions
/// use (their command error equals the file's, computed here from the file).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn two_learns_with_one_name_agree_with_the_file() {
    use neuropilot::model::grid::Lattice;
    let dir = temp_dir("serial");
    let store = neuropilot::formats::weights::WeightsDir::open(&dir).unwrap();
    let mut h = Harness::with(ServiceConfig::default(), Arc::new(store)).await;
    let a = h.create(session(unit_world(2, 8), paper_plant())).await;
    let b = h.create(session(unit_world(2, 8), paper_plant())).await;
    let req = |id: &str, seed: u64| proto::LearnRequest {
        session_id: id.into(),
        samples: 300,
        seed,
        save_as: "shared".into(),
        overwrite: true,
        ..Default::default()
    };
    let (mut ca, mut cb) = (h.client.clone(), h.client.clone());
    let (ra, rb) = tokio::join!(
        learn_to_the_end(&mut ca, req(&a, 1)),
        learn_to_the_end(&mut cb, req(&b, 2))
    );
    assert_eq!(
        (ra.saved_as.as_str(), rb.saved_as.as_str()),
        ("shared", "shared")
    );
    assert_ne!(ra.version, rb.version, "two publishes, one after the other");
    let file = neuropilot::formats::weights::read(&dir.join("shared.safetensors")).unwrap();
    let lattice = Lattice::unit(2, 8).unwrap();
    let space = neuropilot::model::freespace::FreeSpace::all(&lattice).unwrap();
    let plant = neuropilot::model::plant::LinearPlant::paper();
    let expected = neuropilot::model::learning::command_error(
        &lattice,
        &space,
        &plant,
        file.commands.as_ref(),
    )
    .mean;
    for id in [&a, &b] {
        let info = h.info(id).await;
        assert_eq!(info.commands, "learned:shared");
        let got = info.command_error.unwrap();
        assert!(
            (got - expected).abs() <= 1e-12 * expected.abs().max(1.0),
            "session {id} uses weights of error {got}, the file's are {expected}"
        );
    }
    h.alive("after two saves").await;
    h.server.shutdown().await.unwrap();
}

/// Learning trusts no clock: movements with a frozen, backwards or NaN time, or non-finite
/// states, are not evidence; a source that gives nothing else fails after a bounded number of
/// draws, and the weights stay finite.
#[test]
fn babbling_distrusts_a_broken_clock() {
    use neuropilot::model::freespace::FreeSpace;
    use neuropilot::model::grid::Lattice;
    use neuropilot::model::learning::{Babbler, Learner, Movement, Rule, Schedule};
    use neuropilot::model::obstacles::Obstacles;
    use neuropilot::model::plant::LinearPlant;
    use neuropilot::model::relax::solver_by_name;
    use neuropilot::model::rng::Rng;
    let lattice = Lattice::unit(2, 8).unwrap();
    let space = FreeSpace::all(&lattice).unwrap();
    let obstacles = Obstacles::none(&lattice);
    let plant = LinearPlant::paper();
    let mut solver = solver_by_name("auto", &space, 2).unwrap();
    let mut babbler = Babbler::new(&lattice, &space, &obstacles, &plant, solver.as_mut());
    let mut learner = Learner::new(
        &lattice,
        4,
        Rule::Regression,
        Schedule::RobbinsMonro { n0: 0.0 },
    )
    .unwrap();
    let mut k = 0u64;
    let mut broken = |_: &mut Rng| -> Result<Movement, neuropilot::model::ModelError> {
        k += 1;
        let dt = match k % 4 {
            0 => 0.0,
            1 => f64::NAN,
            2 => -0.1,
            _ => f64::INFINITY,
        };
        Ok(Movement {
            before: vec![0.5, 0.5],
            control: vec![0.1, 0.0, 0.0, 0.0],
            after: vec![0.6, 0.5],
            dt,
        })
    };
    let r = babbler.babble_from(&mut learner, 5, &mut Rng::new(1), &mut broken, &|| false);
    let e = r.expect_err("no usable movement");
    assert!(e.to_string().contains("clock"), "{e}");
    assert_eq!(learner.samples(), 0, "nothing was learned from them");
    let table = learner.commands(&lattice);
    assert!(table.values.iter().all(|x| x.is_finite()));
}

/// SIGTERM ends `neuropilot serve` within `runtime.shutdown_grace_ms` even while a client holds
/// a stream it stopped reading; a client that still reads gets UNAVAILABLE; a running Learn with
/// `save_as` saves what it learned (and says so) before its stream ends UNAVAILABLE; then the
/// process exits.
#[cfg(unix)]
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sigterm_ends_the_server_whatever_the_clients_do() {
    use std::io::BufRead;
    use std::process::{Command, Stdio};
    let dir = temp_dir("sigterm");
    let cfg = dir.join("serve.toml");
    std::fs::write(&cfg, "[runtime]\nshutdown_grace_ms = 2000\n").unwrap();
    let weights = dir.join("weights");
    std::fs::create_dir_all(&weights).unwrap();
    let mut child = Command::new(env!("CARGO_BIN_EXE_neuropilot"))
        .args(["serve", "--listen", "127.0.0.1:0", "--config"])
        .arg(&cfg)
        .arg("--weights")
        .arg(&weights)
        .env("RUST_LOG", "neuropilot=info")
        .stderr(Stdio::piped())
        .stdout(Stdio::null())
        .spawn()
        .unwrap();
    // the address from the log line that says where it serves
    let stderr = child.stderr.take().unwrap();
    let (addr_tx, addr_rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        let mut sent = false;
        for line in std::io::BufReader::new(stderr)
            .lines()
            .map_while(Result::ok)
        {
            if !sent && line.contains("neuropilot serving") {
                if let Some(a) = line
                    .split_whitespace()
                    .find_map(|w| w.strip_prefix("addr="))
                {
                    let _ = addr_tx.send(a.to_string());
                    sent = true;
                }
            }
        }
    });
    let addr = addr_rx.recv_timeout(ENDS).expect("the server says where");
    let mut c = common::Client::connect(format!("http://{addr}"))
        .await
        .unwrap();
    let id = common::create(&mut c, good_session()).await.session_id;
    // a stream that is fed but never read, and one that reads
    let (tx, rx) = mpsc::channel(64);
    for seq in 0..64 {
        let _ = tx.send(good_tick(&id, seq)).await;
    }
    let _unread = c.stream_control(ReceiverStream::new(rx)).await.unwrap();
    let (tx2, mut reading) = common::open_control(&mut c, good_tick(&id, 0), 2).await;
    reading.message().await.unwrap().expect("a first reply");
    // a long Learn that saves, on a session of its own, past its first report
    let learner = common::create(&mut c, good_session()).await.session_id;
    let mut learning = common::learn(
        &mut c,
        proto::LearnRequest {
            session_id: learner,
            samples: 50_000_000,
            report_every: 200,
            seed: 3,
            save_as: "at-sigterm".into(),
            ..Default::default()
        },
    )
    .await;
    let first = learning.message().await.unwrap().expect("a first report");
    assert_eq!(first.samples_done, 200);
    let pid = child.id().to_string();
    assert!(Command::new("kill")
        .args(["-TERM", &pid])
        .status()
        .unwrap()
        .success());
    let end = tokio::time::timeout(ENDS, reading.message())
        .await
        .expect("the reading stream ends");
    match end {
        Err(s) => assert_eq!(s.code(), Code::Unavailable, "{s}"),
        Ok(None) => {}
        Ok(Some(r)) => panic!("a reply after SIGTERM: {r:?}"),
    }
    // the Learn's last message names the save, then its stream ends UNAVAILABLE
    let mut last = first;
    let learn_end = tokio::time::timeout(ENDS, async {
        loop {
            match learning.message().await {
                Ok(Some(p)) => last = p,
                Ok(None) => return None,
                Err(e) => return Some(e),
            }
        }
    })
    .await
    .expect("the Learn's stream ends");
    assert!(last.done && last.saved_as == "at-sigterm", "{last:?}");
    assert_eq!(
        learn_end.map(|e| e.code()),
        Some(Code::Unavailable),
        "the Learn's stream"
    );
    let (done_tx, done_rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        let _ = done_tx.send(child.wait());
    });
    let status = done_rx
        .recv_timeout(ENDS)
        .expect("the process ends")
        .unwrap();
    assert!(status.success(), "{status}");
    // what was saved is on disk, whole
    let saved =
        neuropilot::formats::weights::read(&weights.join("at-sigterm.safetensors")).unwrap();
    assert!(saved.meta.samples >= 200, "{}", saved.meta.samples);
    drop((tx, tx2));
}

/// Arbitrary bytes as any request, and well-formed but absurd specs, through the decoding and
/// every check: never a panic, and each check ends quickly (it allocates nothing large).
mod fuzz {
    use super::*;
    use neuropilot::grpc::spec;
    use proptest::prelude::*;
    use prost::Message;

    fn config() -> ServiceConfig {
        ServiceConfig::default()
    }

    proptest! {
        #![proptest_config(ProptestConfig { cases: 256, ..ProptestConfig::default() })]

        #[test]
        fn arbitrary_bytes_decode_or_fail_cleanly(bytes in proptest::collection::vec(any::<u8>(), 0..512)) {
            if let Ok(req) = proto::CreateSessionRequest::decode(bytes.as_slice()) {
                let _ = spec::plan(&req, &MemoryWeights::new(), &config());
            }
            if let Ok(req) = proto::LearnRequest::decode(bytes.as_slice()) {
                let _ = spec::learn_plan(&req, neuropilot::model::preset::Preset::Paper, &config().limits);
            }
            let _ = proto::ControlRequest::decode(bytes.as_slice());
            let _ = proto::DriveRequest::decode(bytes.as_slice());
            let _ = proto::FieldRequest::decode(bytes.as_slice());
            let _ = proto::UpdateWorldRequest::decode(bytes.as_slice());
        }

        #[test]
        fn absurd_specs_are_checked_without_panic(
            cells in proptest::collection::vec(any::<u32>(), 0..20),
            lower in proptest::collection::vec(prop_oneof![any::<f64>(), Just(0.0), Just(-1e308)], 0..20),
            upper in proptest::collection::vec(prop_oneof![any::<f64>(), Just(1.0), Just(1e308)], 0..20),
            rf in prop_oneof![any::<f64>(), Just(0.0), Just(1e6)],
            controls in prop_oneof![any::<u32>(), 0u32..8],
            f in proptest::collection::vec(any::<f64>(), 0..64),
            shape in proptest::collection::vec(any::<u32>(), 0..4),
            occupied in proptest::collection::vec(any::<u8>(), 0..64),
            clearance in proptest::option::of(any::<f64>()),
            speed in any::<f64>(),
            adapt in any::<bool>(),
            obstacles in 0usize..4,
        ) {
            let world = proto::WorldSpec {
                lower,
                upper,
                cells: cells.iter().map(|c| c % 4096).collect(),
                receptive_field: rf,
                obstacles: (0..obstacles).map(|k| neuropilot::client::ball(&[k as f64 * 0.1, 0.5], 0.1)).collect(),
                occupancy: (!shape.is_empty()).then(|| proto::OccupancyGrid { shape: shape.clone(), occupied: occupied.clone() }),
                clearance,
            };
            let req = proto::CreateSessionRequest {
                world_ref: String::new(),
                world: Some(world),
                plant: Some(proto::PlantSpec { kind: Some(plant_spec::Kind::Linear(proto::LinearPlant { controls, f })), ..Default::default() }),
                controller: Some(proto::ControllerSpec { speed, adapt, ..Default::default() }),
            };
            let t0 = std::time::Instant::now();
            let _ = spec::plan(&req, &MemoryWeights::new(), &config());
            prop_assert!(t0.elapsed() < Duration::from_secs(20), "a check took {:?}", t0.elapsed());
        }
    }

    /// Requests that mostly pass the first checks, so that the world build, the solver's set-up
    /// and a first relaxation run: each is created on a real server and ticked once, and gets a
    /// session or a typed refusal (never INTERNAL or UNKNOWN), and the server serves on.
    mod past_the_checks {
        use super::*;

        fn request() -> impl Strategy<Value = (proto::CreateSessionRequest, Vec<f64>, Vec<f64>)> {
            (1usize..=4).prop_flat_map(|dim| {
                let most = [64u32, 28, 10, 5][dim - 1];
                (
                    proptest::collection::vec(2u32..=most, dim),
                    proptest::collection::vec(-5.0f64..5.0, dim),
                    proptest::collection::vec(0.2f64..4.0, dim),
                    proptest::collection::vec(
                        (
                            proptest::collection::vec(0.0f64..1.0, dim),
                            0.0f64..0.4,
                            any::<bool>(),
                        ),
                        0..5,
                    ),
                    proptest::option::of(0.0f64..0.3),
                    prop_oneof![
                        Just(""),
                        Just("auto"),
                        Just("cg"),
                        Just("recurrent"),
                        Just("direct"),
                        Just("multigrid")
                    ],
                    prop_oneof![Just(""), Just("descent"), Just("dipole"), Just("target")],
                    prop_oneof![Just(""), Just("paper")],
                    (
                        proptest::collection::vec(0.0f64..1.0, dim),
                        proptest::collection::vec(0.0f64..1.0, dim),
                    ),
                )
                    .prop_map(
                        move |(
                            cells,
                            lower,
                            width,
                            obstacles,
                            clearance,
                            solver,
                            field,
                            preset,
                            (s, t),
                        )| {
                            let upper: Vec<f64> =
                                lower.iter().zip(&width).map(|(l, w)| l + w).collect();
                            let at = |u: &[f64]| -> Vec<f64> {
                                u.iter()
                                    .enumerate()
                                    .map(|(i, x)| lower[i] + x * width[i])
                                    .collect()
                            };
                            let obstacles = obstacles
                                .iter()
                                .map(|(c, r, is_ball)| {
                                    let c = at(c);
                                    let r = r * width.iter().cloned().fold(f64::INFINITY, f64::min);
                                    if *is_ball {
                                        neuropilot::client::ball(&c, r)
                                    } else {
                                        let lo: Vec<f64> = c.iter().map(|x| x - r).collect();
                                        let hi: Vec<f64> = c.iter().map(|x| x + r).collect();
                                        neuropilot::client::boxed(&lo, &hi)
                                    }
                                })
                                .collect();
                            let mut w = world(&lower, &upper, &cells, obstacles);
                            w.clearance = clearance.map(|c| c * width[0]);
                            let f: Vec<f64> = (0..dim * dim)
                                .map(|k| if k % (dim + 1) == 0 { 1.0 } else { 0.0 })
                                .collect();
                            let req = proto::CreateSessionRequest {
                                world_ref: String::new(),
                                world: Some(w),
                                plant: Some(proto::PlantSpec {
                                    kind: Some(plant_spec::Kind::Linear(proto::LinearPlant {
                                        controls: dim as u32,
                                        f,
                                    })),
                                    ..Default::default()
                                }),
                                controller: Some(proto::ControllerSpec {
                                    solver: solver.into(),
                                    field: field.into(),
                                    preset: preset.into(),
                                    ..Default::default()
                                }),
                            };
                            (req, at(&s), at(&t))
                        },
                    )
            })
        }

        fn typed(code: Code) -> bool {
            matches!(
                code,
                Code::InvalidArgument | Code::ResourceExhausted | Code::FailedPrecondition
            )
        }

        #[test]
        fn requests_that_pass_the_checks_are_built_and_relaxed_or_refused_with_a_type() {
            let rt = tokio::runtime::Runtime::new().unwrap();
            let (server, client) = rt.block_on(common::start_default());
            let (made, ticked) = (std::cell::Cell::new(0), std::cell::Cell::new(0));
            let mut runner = proptest::test_runner::TestRunner::new(ProptestConfig {
                cases: 48,
                ..ProptestConfig::default()
            });
            runner
                .run(&request(), |(req, start, target)| {
                    rt.block_on(async {
                        let mut c = client.clone();
                        let info = match c.create_session(req.clone()).await {
                            Ok(i) => i.into_inner(),
                            Err(e) => {
                                prop_assert!(typed(e.code()), "CreateSession {req:?}: {e:?}");
                                return Ok(());
                            }
                        };
                        made.set(made.get() + 1);
                        let (_tx, mut rx) = common::open_control(
                            &mut c,
                            common::tick(&info.session_id, 0, &start, &target),
                            1,
                        )
                        .await;
                        match rx.message().await {
                            Ok(_) => ticked.set(ticked.get() + 1),
                            Err(e) => prop_assert!(typed(e.code()), "tick {req:?}: {e:?}"),
                        }
                        let _ = c
                            .close_session(proto::SessionRef {
                                session_id: info.session_id,
                            })
                            .await;
                        Ok(())
                    })
                })
                .unwrap();
            // the generators reach the build: most requests make a session, and many a tick
            assert!(made.get() >= 24, "{} of 48 made a session", made.get());
            assert!(ticked.get() >= 12, "{} of 48 ticked", ticked.get());
            rt.block_on(async {
                common::assert_serving(
                    tonic::transport::Channel::from_shared(server.url())
                        .unwrap()
                        .connect()
                        .await
                        .unwrap(),
                    "",
                )
                .await;
                server.shutdown().await.unwrap();
            });
        }
    }
}

/// A `neuropilot serve` of another build on a free port, restarted when a case has killed it.
struct OtherServer {
    bin: String,
    child: Option<std::process::Child>,
    url: String,
}

impl OtherServer {
    /// A client of the running server, starting it (again) when it is not running.
    async fn client(&mut self) -> common::Client {
        if let Some(c) = self.child.as_mut() {
            if c.try_wait().unwrap().is_some() {
                self.child = None;
            }
        }
        if self.child.is_none() {
            let port = std::net::TcpListener::bind("127.0.0.1:0")
                .unwrap()
                .local_addr()
                .unwrap()
                .port();
            let child = std::process::Command::new(&self.bin)
                .args(["serve", "--listen", &format!("127.0.0.1:{port}")])
                .stdout(std::process::Stdio::null())
                .stderr(std::process::Stdio::null())
                .spawn()
                .expect("the other build's server starts");
            self.child = Some(child);
            self.url = format!("http://127.0.0.1:{port}");
        }
        let deadline = tokio::time::Instant::now() + ENDS;
        loop {
            if let Ok(c) =
                proto::controller_client::ControllerClient::connect(self.url.clone()).await
            {
                return c;
            }
            assert!(
                tokio::time::Instant::now() < deadline,
                "the other server never listened"
            );
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
    }

    /// Kills the process; the next [`OtherServer::client`] starts a new one.
    fn stop(&mut self) {
        if let Some(mut c) = self.child.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }

    /// Whether the process is still running.
    fn alive(&mut self) -> bool {
        matches!(self.child.as_mut().map(|c| c.try_wait()), Some(Ok(None)))
    }
}

impl Drop for OtherServer {
    fn drop(&mut self) {
        if let Some(c) = self.child.as_mut() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

/// The status and message the `k`-th hostile request of `kind` got from `c` within [`ENDS`]: a
/// session, a field, a drive's first message or how a Learn ended.
async fn outcome(c: &mut common::Client, kind: &str, id: &str, k: usize) -> (Code, String) {
    let r = tokio::time::timeout(ENDS, async {
        match kind {
            "session" => {
                let req = hostile_sessions().swap_remove(k).1;
                code_of(c.create_session(req).await)
            }
            "field" => {
                let req = hostile_fields(id).swap_remove(k).1;
                code_of(c.get_field(req).await)
            }
            "learn" => {
                // the suite's refusals, then a Learn whose every babbled move leaves the box
                let mut cases = hostile_learns(id);
                cases.push((
                    "an amplitude of 1e9",
                    proto::LearnRequest {
                        session_id: id.to_string(),
                        samples: 100,
                        amplitude: 1e9,
                        ..Default::default()
                    },
                    Code::InvalidArgument,
                    "amplitude",
                ));
                let req = cases.swap_remove(k).1;
                let r = match c.learn(req).await {
                    Ok(s) => match common::end_of(&mut s.into_inner()).await {
                        Some(e) => Err(e),
                        None => Ok(()),
                    },
                    Err(e) => Err(e),
                };
                code_of(r)
            }
            _ => {
                let req = hostile_drives(id).swap_remove(k).1;
                let r = match c.drive(req).await {
                    Ok(s) => s.into_inner().message().await.map(|_| ()),
                    Err(e) => Err(e),
                };
                code_of(r)
            }
        }
    })
    .await;
    r.unwrap_or_else(|_| (Code::DeadlineExceeded, "no answer within the bound".into()))
}

/// The hostile sessions, fields and drives against another build's server
/// (`NEUROPILOT_REPLAY_BIN`, a `neuropilot` binary, e.g. one built from the code before the
/// limits): one JSON line per case with the status it got, its message's size, whether the
/// message names the field, whether a good session could then be created and ticked within
/// [`ANSWERS`] and whether the process survived. A record, not a check: it asserts nothing about
/// the other build.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
#[ignore = "NEUROPILOT_REPLAY_BIN=path cargo test --test hostile replay -- --ignored --nocapture"]
async fn replay_hostile_requests_against_another_build() {
    let bin = std::env::var("NEUROPILOT_REPLAY_BIN").expect("NEUROPILOT_REPLAY_BIN");
    let mut other = OtherServer {
        bin,
        child: None,
        url: String::new(),
    };
    let expected: Vec<(&str, &str, Code, &str)> = (hostile_sessions().into_iter())
        .map(|(what, _, want, field)| ("session", what, want, field))
        .chain(
            hostile_fields("x")
                .into_iter()
                .map(|(what, _, want, field)| ("field", what, want, field)),
        )
        .chain(
            hostile_drives("x")
                .into_iter()
                .map(|(what, _, want, field)| ("drive", what, want, field)),
        )
        .chain(
            hostile_learns("x")
                .into_iter()
                .map(|(what, _, want, field)| ("learn", what, want, field)),
        )
        .chain([(
            "learn",
            "an amplitude of 1e9",
            Code::InvalidArgument,
            "amplitude",
        )])
        .collect();
    let (mut held, mut total, mut index) = (0, 0, [0usize; 4]);
    for (kind, what, want, field) in expected {
        let slot = ["session", "field", "drive", "learn"]
            .iter()
            .position(|k| *k == kind)
            .unwrap();
        let k = index[slot];
        index[slot] += 1;
        let mut c = other.client().await;
        // a session of the other server's for the fields, drives and learns to name
        let spec = match kind {
            "learn" => learning_session(),
            _ => good_session(),
        };
        let id = match c.create_session(spec).await {
            Ok(r) => r.into_inner().session_id,
            Err(_) => String::new(),
        };
        let t0 = std::time::Instant::now();
        let (code, msg) = outcome(&mut c, kind, &id, k).await;
        let seconds = t0.elapsed().as_secs_f64();
        // afterwards: a good session created and ticked, all within ANSWERS
        let good = tokio::time::timeout(ANSWERS, async {
            let id = c
                .create_session(good_session())
                .await?
                .into_inner()
                .session_id;
            let (tx, rx) = mpsc::channel(4);
            let _ = tx.send(good_tick(&id, 0)).await;
            let mut replies = c
                .stream_control(ReceiverStream::new(rx))
                .await?
                .into_inner();
            replies.message().await
        })
        .await;
        let ticked = matches!(good, Ok(Ok(Some(_))));
        let alive = other.alive();
        let ok = code == want && msg.len() <= 1024 && msg.contains(field) && ticked && alive;
        held += ok as usize;
        total += 1;
        if !ok {
            // whatever the case left running (a Learn that never ends) stops with the process
            other.stop();
        }
        println!(
            "{}",
            serde_json::json!({
                "kind": kind, "case": what, "want": format!("{want:?}"), "got": format!("{code:?}"),
                "seconds": seconds, "message_bytes": msg.len(), "names_field": msg.contains(field),
                "good_session_ticked": ticked, "server_alive": alive, "as_required": ok,
            })
        );
    }
    println!("{held} of {total} cases as required");
}
