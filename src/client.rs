//! A Rust client of `neuropilot serve`: connecting, session requests for worlds read from map
//! files, and the closed loop over `StreamControl` with the caller's own plant step.
//!
//! ```no_run
//! # async fn run() -> Result<(), Box<dyn std::error::Error>> {
//! use neuropilot::client::{holonomic_plant, world_from_movingai, Client};
//! use neuropilot::grpc::proto;
//! let mut client = Client::connect("http://127.0.0.1:50051").await?;
//! let world = world_from_movingai("tests/data/maps/arena.map".as_ref())?;
//! let info = client
//!     .create_session(proto::CreateSessionRequest {
//!         world: Some(world),
//!         plant: Some(holonomic_plant(2)),
//!         controller: Some(proto::ControllerSpec { speed: 4.0, tolerance: 0.5, ..Default::default() }),
//!     })
//!     .await?;
//! // Euler steps of q' = u
//! let step = |q: &[f64], u: &[f64], dt: f64| q.iter().zip(u).map(|(x, v)| x + dt * v).collect();
//! let run = client.drive(&info.session_id, &[1.5, 11.5], &[17.5, 13.5], step, 0.1, 10_000).await?;
//! assert_eq!(run.end, neuropilot::client::LoopEnd::Reached);
//! # Ok(()) }
//! ```

use crate::grpc::proto;
use crate::grpc::proto::controller_client::ControllerClient;
use crate::model::obstacles::OccupancyGrid;
use crate::model::ModelError;
use std::path::Path;
use std::time::Instant;
use tokio_stream::StreamExt;
use tonic::transport::Channel;

/// What can go wrong on the client side.
#[derive(Debug, thiserror::Error)]
pub enum ClientError {
    /// The connection could not be made.
    #[error("cannot connect to {url}: {why}")]
    Connect {
        /// The server's URL.
        url: String,
        /// Why.
        why: String,
    },
    /// The server answered with an error status.
    #[error("{0}")]
    Status(#[from] tonic::Status),
    /// The server ended the stream without an answer.
    #[error("the server ended the control stream early")]
    StreamEnded,
    /// A map could not be read.
    #[error(transparent)]
    Map(#[from] ModelError),
}

/// How a closed loop ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum LoopEnd {
    /// The server said `reached`.
    Reached,
    /// The server said `stalled`.
    Stalled,
    /// The step budget ran out.
    OutOfSteps,
}

/// A closed loop's record.
#[derive(Debug, Clone)]
pub struct ClosedLoop {
    /// The states sent, starting with the start.
    pub states: Vec<Vec<f64>>,
    /// How it ended.
    pub end: LoopEnd,
    /// Round trip of each tick (send → reply), milliseconds.
    pub round_trip_ms: Vec<f64>,
    /// The server's compute per tick (the three layers), milliseconds.
    pub compute_ms: Vec<f64>,
}

impl ClosedLoop {
    /// Length of the path travelled.
    pub fn path_length(&self) -> f64 {
        self.states
            .windows(2)
            .map(|w| crate::model::closed_loop::dist(&w[0], &w[1]))
            .sum()
    }
}

/// How to reach a server that wants TLS or a token.
#[derive(Debug, Clone, Default)]
pub struct ClientOptions {
    /// The bearer token to send with every request.
    pub token: Option<String>,
    /// PEM certificate of the CA that signed the server's certificate: connect over TLS.
    pub root_cert: Option<Vec<u8>>,
    /// PEM certificate and key of this client, for servers that want mutual TLS.
    pub identity: Option<(Vec<u8>, Vec<u8>)>,
}

/// Adds `authorization: Bearer <token>` to every request.
#[derive(Debug, Clone, Default)]
pub struct AddToken(Option<tonic::metadata::MetadataValue<tonic::metadata::Ascii>>);

impl tonic::service::Interceptor for AddToken {
    fn call(&mut self, mut req: tonic::Request<()>) -> Result<tonic::Request<()>, tonic::Status> {
        if let Some(v) = &self.0 {
            req.metadata_mut().insert("authorization", v.clone());
        }
        Ok(req)
    }
}

/// The generated client with the token interceptor.
pub type RawClient =
    ControllerClient<tonic::service::interceptor::InterceptedService<Channel, AddToken>>;

/// A connected client.
#[derive(Debug, Clone)]
pub struct Client {
    inner: RawClient,
}

impl Client {
    /// Connects to `url` (e.g. `http://127.0.0.1:50051`).
    pub async fn connect(url: &str) -> Result<Self, ClientError> {
        Client::connect_with(url, &ClientOptions::default()).await
    }

    /// Connects to `url` with a token and, with a root certificate, over TLS (`https://` is
    /// implied then).
    pub async fn connect_with(url: &str, opts: &ClientOptions) -> Result<Self, ClientError> {
        let fail = |why: String| ClientError::Connect {
            url: url.to_string(),
            why,
        };
        let url = match (&opts.root_cert, url.strip_prefix("http://")) {
            (Some(_), Some(rest)) => format!("https://{rest}"),
            _ => url.to_string(),
        };
        let mut endpoint = tonic::transport::Endpoint::from_shared(url.clone())
            .map_err(|e| fail(e.to_string()))?;
        if let Some(ca) = &opts.root_cert {
            let mut tls = tonic::transport::ClientTlsConfig::new()
                .ca_certificate(tonic::transport::Certificate::from_pem(ca));
            if let Some((cert, key)) = &opts.identity {
                tls = tls.identity(tonic::transport::Identity::from_pem(cert, key));
            }
            endpoint = endpoint.tls_config(tls).map_err(|e| fail(e.to_string()))?;
        }
        let channel = endpoint.connect().await.map_err(|e| fail(e.to_string()))?;
        let token = match &opts.token {
            Some(t) => Some(
                format!("Bearer {t}")
                    .parse()
                    .map_err(|_| fail("the token is not a valid header value".into()))?,
            ),
            None => None,
        };
        Ok(Client {
            inner: ControllerClient::with_interceptor(channel, AddToken(token)),
        })
    }

    /// The generated client, for every other RPC.
    pub fn raw(&mut self) -> &mut RawClient {
        &mut self.inner
    }

    /// Creates a session.
    pub async fn create_session(
        &mut self,
        req: proto::CreateSessionRequest,
    ) -> Result<proto::SessionInfo, ClientError> {
        Ok(self.inner.create_session(req).await?.into_inner())
    }

    /// Closes a session.
    pub async fn close(&mut self, session_id: &str) -> Result<proto::SessionInfo, ClientError> {
        let r = proto::SessionRef {
            session_id: session_id.to_string(),
        };
        Ok(self.inner.close_session(r).await?.into_inner())
    }

    /// Opens a `StreamControl` stream on `session_id`.
    pub async fn open_stream(&mut self, session_id: &str) -> Result<ControlStream, ClientError> {
        let (tx, rx) = tokio::sync::mpsc::channel::<proto::ControlRequest>(2);
        let replies = self
            .inner
            .stream_control(tokio_stream::wrappers::ReceiverStream::new(rx))
            .await?
            .into_inner();
        Ok(ControlStream {
            tx,
            replies,
            session_id: session_id.to_string(),
            seq: 0,
        })
    }

    /// The closed loop over `StreamControl`: sends the state, applies the control it gets with
    /// `plant_step(state, control, dt)` and sends the next state, until the server says
    /// `reached` or `stalled`, or `max_steps` steps are taken.
    pub async fn drive(
        &mut self,
        session_id: &str,
        start: &[f64],
        target: &[f64],
        mut plant_step: impl FnMut(&[f64], &[f64], f64) -> Vec<f64>,
        dt: f64,
        max_steps: usize,
    ) -> Result<ClosedLoop, ClientError> {
        let mut stream = self.open_stream(session_id).await?;
        let mut run = ClosedLoop {
            states: vec![start.to_vec()],
            end: LoopEnd::OutOfSteps,
            round_trip_ms: Vec::new(),
            compute_ms: Vec::new(),
        };
        let mut q = start.to_vec();
        for step in 0..=max_steps {
            let t0 = Instant::now();
            let reply = stream.tick(&q, (step == 0).then_some(target), None).await?;
            run.round_trip_ms.push(t0.elapsed().as_secs_f64() * 1e3);
            run.compute_ms.push(compute_ms(&reply));
            if reply.reached {
                run.end = LoopEnd::Reached;
                break;
            }
            if reply.stalled {
                run.end = LoopEnd::Stalled;
                break;
            }
            if step == max_steps {
                break;
            }
            q = plant_step(&q, &reply.control, dt);
            run.states.push(q.clone());
        }
        Ok(run)
    }
}

/// The server's compute of one tick (the three layers), milliseconds.
pub fn compute_ms(reply: &proto::ControlReply) -> f64 {
    reply.timings.map_or(0.0, |t| {
        (t.discretizing_ns + t.interneuron_ns + t.control_ns) as f64 / 1e6
    })
}

/// An open `StreamControl` stream: one reply per state, in order.
#[derive(Debug)]
pub struct ControlStream {
    tx: tokio::sync::mpsc::Sender<proto::ControlRequest>,
    replies: tonic::Streaming<proto::ControlReply>,
    session_id: String,
    seq: u64,
}

impl ControlStream {
    /// Sends `state` (with a new `target` when given; the first request must carry one, and
    /// `time` for online adaptation) and waits for the reply.
    pub async fn tick(
        &mut self,
        state: &[f64],
        target: Option<&[f64]>,
        time: Option<f64>,
    ) -> Result<proto::ControlReply, ClientError> {
        let first = self.seq == 0;
        let req = proto::ControlRequest {
            session_id: if first {
                self.session_id.clone()
            } else {
                String::new()
            },
            seq: self.seq,
            state: state.to_vec(),
            target: target.map(<[f64]>::to_vec).unwrap_or_default(),
            time,
        };
        self.seq += 1;
        // a closed stream's status comes with the next reply
        let _ = self.tx.send(req).await;
        Ok(self
            .replies
            .next()
            .await
            .ok_or(ClientError::StreamEnded)??)
    }
}

/// A world over the box `lower..upper` with `cells` neurons per axis and `obstacles`.
pub fn world(
    lower: &[f64],
    upper: &[f64],
    cells: &[u32],
    obstacles: Vec<proto::Obstacle>,
) -> proto::WorldSpec {
    proto::WorldSpec {
        lower: lower.to_vec(),
        upper: upper.to_vec(),
        cells: cells.to_vec(),
        obstacles,
        ..Default::default()
    }
}

/// A ball obstacle.
pub fn ball(center: &[f64], radius: f64) -> proto::Obstacle {
    proto::Obstacle {
        shape: Some(proto::obstacle::Shape::Ball(proto::Ball {
            center: center.to_vec(),
            radius,
        })),
    }
}

/// A box obstacle.
pub fn boxed(lower: &[f64], upper: &[f64]) -> proto::Obstacle {
    proto::Obstacle {
        shape: Some(proto::obstacle::Shape::Box(proto::Box {
            lower: lower.to_vec(),
            upper: upper.to_vec(),
        })),
    }
}

/// The paper's rotation plant (Eq. 17).
pub fn rotation_plant(alpha_max: f64) -> proto::PlantSpec {
    proto::PlantSpec {
        kind: Some(proto::plant_spec::Kind::Rotation(proto::RotationPlant {
            alpha_max,
        })),
    }
}

/// The paper's linear plant f0 (n = 2, m = 4).
pub fn paper_plant() -> proto::PlantSpec {
    proto::PlantSpec {
        kind: Some(proto::plant_spec::Kind::Linear(
            proto::LinearPlant::default(),
        )),
    }
}

/// A session request with the default controller.
pub fn session(world: proto::WorldSpec, plant: proto::PlantSpec) -> proto::CreateSessionRequest {
    proto::CreateSessionRequest {
        world: Some(world),
        plant: Some(plant),
        controller: None,
    }
}

/// A world over the box `lower..upper` covered by `grid`, with `cells` left empty: the service
/// lays one neuron per grid cell and chooses the clearance.
pub fn world_from_grid(grid: &OccupancyGrid, lower: &[f64], upper: &[f64]) -> proto::WorldSpec {
    proto::WorldSpec {
        lower: lower.to_vec(),
        upper: upper.to_vec(),
        cells: Vec::new(),
        occupancy: Some(proto::OccupancyGrid {
            shape: grid.shape().iter().map(|&k| k as u32).collect(),
            occupied: grid.occupied().iter().map(|&o| u8::from(o)).collect(),
        }),
        ..Default::default()
    }
}

/// A Moving AI `.map` as a world at the map's own resolution: box `[0, W] × [0, H]`, cell
/// `(x, y)` of the file covering `[x, x+1] × [y, y+1]` (so a scenario's cell has its centre at
/// `(x + 0.5, y + 0.5)`).
pub fn world_from_movingai(path: &Path) -> Result<proto::WorldSpec, ModelError> {
    let grid = crate::formats::maps::read_movingai(path)?;
    let (w, h) = (grid.shape()[0] as f64, grid.shape()[1] as f64);
    Ok(world_from_grid(&grid, &[0.0, 0.0], &[w, h]))
}

/// A ROS map_server map (the YAML file and the image it names) as a world over the box it covers
/// (`origin` to `origin + size · resolution`); unknown cells are blocked.
pub fn world_from_ros(yaml_path: &Path) -> Result<proto::WorldSpec, ModelError> {
    let map = crate::formats::maps::read_ros(yaml_path)?;
    Ok(world_from_grid(&map.grid, &map.lower, &map.upper))
}

/// A holonomic plant `q' = u` in `n` dimensions (a linear plant with F = I).
pub fn holonomic_plant(n: usize) -> proto::PlantSpec {
    let mut f = vec![0.0; n * n];
    for i in 0..n {
        f[i * n + i] = 1.0;
    }
    proto::PlantSpec {
        kind: Some(proto::plant_spec::Kind::Linear(proto::LinearPlant {
            controls: n as u32,
            f,
        })),
    }
}
