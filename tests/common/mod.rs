//! Helpers shared by the integration tests.
#![allow(dead_code)]

use neuropilot::grpc::proto;
use neuropilot::grpc::proto::controller_client::ControllerClient;
use neuropilot::grpc::RunningServer;
use neuropilot::model::closed_loop::{self, Controller, DriveOptions, Trajectory};
use neuropilot::model::plant::Plant;
use neuropilot::service::{NoWeights, ServiceConfig, WeightsStore};
use std::path::PathBuf;
use std::sync::Arc;
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tonic::transport::Channel;

/// The generated gRPC client.
pub type Client = ControllerClient<Channel>;

/// A server in this process on a free loopback port, and a client connected to it.
pub async fn start(
    config: ServiceConfig,
    weights: Arc<dyn WeightsStore>,
) -> (RunningServer, Client) {
    let server = RunningServer::start("127.0.0.1:0".parse().unwrap(), config, weights)
        .await
        .expect("server starts");
    let client = ControllerClient::connect(server.url())
        .await
        .expect("connects");
    (server, client)
}

/// A server with the default configuration and no weights directory.
pub async fn start_default() -> (RunningServer, Client) {
    start(ServiceConfig::default(), Arc::new(NoWeights)).await
}

/// The test maps (Moving AI format, with provenance in their README).
pub fn maps_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/data/maps")
}

/// The session `req` creates (panics when it is refused).
pub async fn create(c: &mut Client, req: proto::CreateSessionRequest) -> proto::SessionInfo {
    c.create_session(req).await.unwrap().into_inner()
}

/// What GetSession says of session `id` (panics on an error).
pub async fn info(c: &mut Client, id: &str) -> proto::SessionInfo {
    c.get_session(proto::SessionRef {
        session_id: id.into(),
    })
    .await
    .unwrap()
    .into_inner()
}

/// A StreamControl tick of session `id` (an empty `target` keeps the stream's target).
pub fn tick(id: &str, seq: u64, state: &[f64], target: &[f64]) -> proto::ControlRequest {
    proto::ControlRequest {
        session_id: id.into(),
        seq,
        state: state.to_vec(),
        target: target.to_vec(),
        time: None,
    }
}

/// A StreamControl stream whose first request, `first`, is already sent (the channel holds
/// `buffer` requests): its sender and its replies.
pub async fn open_control(
    c: &mut Client,
    first: proto::ControlRequest,
    buffer: usize,
) -> (
    mpsc::Sender<proto::ControlRequest>,
    tonic::Streaming<proto::ControlReply>,
) {
    let (tx, rx) = mpsc::channel(buffer);
    tx.send(first).await.unwrap();
    let replies = c
        .stream_control(ReceiverStream::new(rx))
        .await
        .unwrap()
        .into_inner();
    (tx, replies)
}

/// A server-side Drive of session `id` from `start` to `target` with the session's defaults.
pub fn drive_request(id: &str, start: &[f64], target: &[f64]) -> proto::DriveRequest {
    proto::DriveRequest {
        session_id: id.into(),
        start: start.to_vec(),
        target: target.to_vec(),
        ..Default::default()
    }
}

/// `base` with its commands from the learned weights `name`.
pub fn learned(name: &str, base: proto::CreateSessionRequest) -> proto::CreateSessionRequest {
    proto::CreateSessionRequest {
        controller: Some(proto::ControllerSpec {
            commands: proto::CommandSource::Learned as i32,
            weights: name.into(),
            ..Default::default()
        }),
        ..base
    }
}

/// Every message of a Learn stream up to its end (panics on an error status).
pub async fn progress(s: &mut tonic::Streaming<proto::LearnProgress>) -> Vec<proto::LearnProgress> {
    let mut all = vec![];
    while let Some(p) = s.message().await.unwrap() {
        all.push(p);
    }
    all
}

/// What a stream ends with: its first error status, or `None` when it ends cleanly (messages
/// up to then are passed over).
pub async fn end_of<T>(s: &mut tonic::Streaming<T>) -> Option<tonic::Status> {
    loop {
        match s.message().await {
            Ok(Some(_)) => continue,
            Ok(None) => return None,
            Err(e) => return Some(e),
        }
    }
}

/// The unit square with `cells` neurons per axis and no obstacles.
pub fn square(cells: u32) -> proto::WorldSpec {
    neuropilot::client::world(&[0.0, 0.0], &[1.0, 1.0], &[cells, cells], vec![])
}

/// The replies of a Learn that was accepted (panics when it is refused).
pub async fn learn(
    c: &mut Client,
    req: proto::LearnRequest,
) -> tonic::Streaming<proto::LearnProgress> {
    c.learn(req).await.unwrap().into_inner()
}

/// The steps of a Drive that was accepted (panics when it is refused).
pub async fn drive(c: &mut Client, req: proto::DriveRequest) -> tonic::Streaming<proto::DriveStep> {
    c.drive(req).await.unwrap().into_inner()
}

/// `grpc.health.v1` over `channel` says SERVING for `service` ("" = the server as a whole).
pub async fn assert_serving(channel: Channel, service: &str) {
    let status = tonic_health::pb::health_client::HealthClient::new(channel)
        .check(tonic_health::pb::HealthCheckRequest {
            service: service.into(),
        })
        .await
        .unwrap()
        .into_inner()
        .status;
    assert_eq!(
        status,
        tonic_health::pb::health_check_response::ServingStatus::Serving as i32,
        "health of {service:?}"
    );
}

/// The library's closed loop from `start` to `target` with the default options (panics on an
/// error).
pub fn drive_library(
    c: &mut Controller,
    plant: &dyn Plant,
    start: &[f64],
    target: &[f64],
) -> Trajectory {
    closed_loop::drive(c, plant, start, target, &DriveOptions::default()).unwrap()
}

/// The mean angle in degrees between the velocities `plant` gets from controllers `a` and `b`
/// towards `target`, over 8 × 8 states spread across [0.2, 0.8]² (the speed fields' agreement).
pub fn mean_speed_field_angle(
    plant: &dyn Plant,
    a: &mut Controller,
    b: &mut Controller,
    target: &[f64; 2],
) -> f64 {
    let (mut va, mut vb) = ([0.0; 2], [0.0; 2]);
    let mut sum = 0.0;
    for p in 0..64 {
        let q = [
            0.2 + 0.6 * (p % 8) as f64 / 7.0,
            0.2 + 0.6 * (p / 8) as f64 / 7.0,
        ];
        plant.velocity(&q, &a.tick(&q, Some(target)).unwrap().control, &mut va);
        plant.velocity(&q, &b.tick(&q, Some(target)).unwrap().control, &mut vb);
        let cos = (va[0] * vb[0] + va[1] * vb[1]) / (va[0].hypot(va[1]) * vb[0].hypot(vb[1]));
        sum += cos.clamp(-1.0, 1.0).acos().to_degrees();
    }
    sum / 64.0
}

/// A `neuropilot serve` process on a free loopback port (killed when dropped).
pub struct ServeProcess {
    /// The process.
    pub child: std::process::Child,
    /// `http://ADDR` it serves on.
    pub url: String,
}

impl ServeProcess {
    /// Starts `neuropilot serve --listen 127.0.0.1:0` with `args`, and waits (bounded) for the
    /// log line that says where it serves.
    pub fn start(args: &[&std::ffi::OsStr]) -> ServeProcess {
        use std::io::BufRead;
        let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_neuropilot"))
            .args(["serve", "--listen", "127.0.0.1:0"])
            .args(args)
            .env("RUST_LOG", "neuropilot=info")
            .stderr(std::process::Stdio::piped())
            .stdout(std::process::Stdio::null())
            .spawn()
            .expect("neuropilot serve starts");
        let stderr = child.stderr.take().unwrap();
        let (tx, rx) = std::sync::mpsc::channel();
        // the reader keeps draining the log, so the server never blocks on a full pipe
        std::thread::spawn(move || {
            let mut sent = false;
            let echo = std::env::var_os("NEUROPILOT_TEST_LOG").is_some();
            for line in std::io::BufReader::new(stderr)
                .lines()
                .map_while(Result::ok)
            {
                if echo {
                    eprintln!("[serve] {line}");
                }
                if !sent && line.contains("neuropilot serving") {
                    if let Some(a) = line
                        .split_whitespace()
                        .find_map(|w| w.strip_prefix("addr="))
                    {
                        let _ = tx.send(a.to_string());
                        sent = true;
                    }
                }
            }
        });
        let addr = rx
            .recv_timeout(std::time::Duration::from_secs(60))
            .expect("the server says where it serves");
        ServeProcess {
            child,
            url: format!("http://{addr}"),
        }
    }

    /// Sends the process `signal` (e.g. `libc::SIGKILL`).
    pub fn signal(&self, signal: i32) {
        // SAFETY: kill only sends a signal to our own child's pid
        unsafe { libc::kill(self.child.id() as i32, signal) };
    }
}

impl Drop for ServeProcess {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}
