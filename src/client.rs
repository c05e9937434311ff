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
//!         ..Default::default()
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
    /// Times the session moved to another replica on the way (see [`Client::connect_any`]).
    pub failovers: usize,
    /// Each move: where in the loop, and what re-creating the session cost.
    pub moves: Vec<Move>,
}

/// One move of a session to another replica during a closed loop.
#[derive(Debug, Clone, PartialEq)]
pub struct Move {
    /// The index (in `states`, `round_trip_ms`) of the first tick on the new replica.
    pub step: usize,
    /// What creating the session again took, milliseconds (`CreateSession`, and for a
    /// prepared move the priming tick).
    pub recreate_ms: f64,
    /// How long the loop waited for the move, milliseconds (the first tick on the new replica
    /// is `round_trip_ms[step]`).
    pub waited_ms: f64,
    /// Prepared while the draining replica still answered (else: made after it went away).
    pub prepared: bool,
}

impl ClosedLoop {
    fn count_move(&mut self, step: usize, recreate_ms: f64, waited_ms: f64, prepared: bool) {
        self.failovers += 1;
        self.moves.push(Move {
            step,
            recreate_ms,
            waited_ms,
            prepared,
        });
    }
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

/// One replica's clients.
#[derive(Debug, Clone)]
struct Replica {
    url: String,
    inner: RawClient,
    health: tonic_health::pb::health_client::HealthClient<Channel>,
}

impl Replica {
    /// Its health says SERVING for `neuropilot.v1.Controller` (a draining or unreachable
    /// replica is not healthy).
    async fn healthy(&mut self) -> bool {
        let ask = self.health.check(tonic_health::pb::HealthCheckRequest {
            service: CONTROLLER.into(),
        });
        matches!(
            tokio::time::timeout(HEALTH_TIMEOUT, ask).await,
            Ok(Ok(r)) if r.get_ref().status
                == tonic_health::pb::health_check_response::ServingStatus::Serving as i32
        )
    }
}

/// The metadata that names a session on every call of it, for a proxy's session affinity.
pub const SESSION_KEY_HEADER: &str = "x-session-id";

/// The service whose health says whether a replica takes sessions.
pub const CONTROLLER: &str = "neuropilot.v1.Controller";
const HEALTH_TIMEOUT: std::time::Duration = std::time::Duration::from_secs(2);
/// The pause before a drive tries again to make its session elsewhere when no replica took it.
const RETRY_PREPARE: std::time::Duration = std::time::Duration::from_millis(200);
/// How long [`Client::connect_any`] waits for each replica's connection.
const CONNECT_TIMEOUT: std::time::Duration = std::time::Duration::from_secs(5);

/// What the client remembers of a session it created: how to make it again, and where it lives.
#[derive(Debug, Clone)]
struct Remembered {
    request: proto::CreateSessionRequest,
    replica: usize,
    server_id: String,
    /// The session's `x-session-id`: made here before `CreateSession`, sent with every call of
    /// the session (its creation and re-creations too), so a proxy hashing on it routes them all
    /// to one replica.
    key: String,
    /// Its `ControllerSpec.fleet` ("" = none).
    fleet: String,
    /// The last state and target a drive sent for it (where a fleet that moves makes it an
    /// obstacle again).
    last: Option<(Vec<f64>, Vec<f64>)>,
}

/// 64-bit FNV-1a: the same in every client (the Python one's too), so that clients agree on a
/// fleet's replica and key.
fn fnv1a(parts: &[&[u8]]) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in parts.iter().flat_map(|p| p.iter()) {
        h = (h ^ u64::from(*b)).wrapping_mul(0x0100_0000_01b3);
    }
    h
}

/// The `x-session-id` of every session of `fleet`: one key for the whole fleet, so that a proxy
/// hashing on it routes the fleet to one replica (it depends on the name alone).
pub fn fleet_key(fleet: &str) -> String {
    format!(
        "fleet-{:016x}{:016x}",
        fnv1a(&[b"key-a:", fleet.as_bytes()]),
        fnv1a(&[b"key-b:", fleet.as_bytes()])
    )
}

/// Where `fleet` goes among replicas: the one of highest rank that serves (rendezvous hashing),
/// so that clients with the same addresses put a fleet on the same replica, and move it to the
/// same next one.
pub fn fleet_rank(fleet: &str, address: &str) -> u64 {
    // the address as `host:port`, with or without a scheme: the Python client's addresses
    let bare = address
        .strip_prefix("http://")
        .or_else(|| address.strip_prefix("https://"))
        .unwrap_or(address)
        .trim_end_matches('/');
    fnv1a(&[fleet.as_bytes(), b"\0", bare.as_bytes()])
}

/// A new session key: 128 random bits in hex.
fn session_key() -> String {
    use std::hash::{BuildHasher, Hasher};
    static COUNT: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
    let now = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos());
    (0..2)
        .map(|_| {
            // std's RandomState is seeded from the OS once per thread and stepped per instance
            let mut h = std::collections::hash_map::RandomState::new().build_hasher();
            h.write_u64(COUNT.fetch_add(1, std::sync::atomic::Ordering::Relaxed));
            h.write_u128(now);
            format!("{:016x}", h.finish())
        })
        .collect()
}

/// A connected client: to one server, or to replicas of it ([`Client::connect_any`]).
///
/// With replicas the client keeps each session on the replica that created it (session
/// affinity): [`Client::create_session`] takes the healthy replicas in turn and remembers the
/// request. When the replica serving a [`Client::drive`] says `draining`, the session is created
/// again on another healthy replica and primed with a tick while the draining one still
/// answers, then the loop switches to it; when the replica becomes UNAVAILABLE, the same happens
/// at once. Either way the loop carries on from the last state ([`ClosedLoop::failovers`]). With
/// one address (a server, or a proxy in front of replicas) a session is made again through it.
/// Every call of a session, its creation included, carries the metadata `x-session-id`: a key
/// the client makes per session, for an L7 proxy to route on. The sessions of one fleet
/// (`ControllerSpec.fleet`) live on one replica, since they must see each other: the first
/// decides where, and when one moves the others move with it, each made again there and primed
/// with one tick at the last state a drive sent for it. Clients with the same addresses agree on
/// a fleet's replica (rendezvous hashing of the fleet's name over the addresses, [`fleet_rank`]),
/// and every session of a fleet sends one `x-session-id` ([`fleet_key`]), so a fleet whose robots
/// run separate clients, directly or through a proxy, lives on one replica too.
#[derive(Debug, Clone)]
pub struct Client {
    inner: RawClient,
    replicas: Vec<Replica>,
    sessions: std::collections::HashMap<String, Remembered>,
    /// By world id: the last `WorldSpec` sent for it and the replica that holds it.
    worlds: std::collections::HashMap<String, (proto::WorldSpec, usize)>,
    /// By fleet name: the replica its sessions live on.
    fleets: std::collections::HashMap<String, usize>,
    turn: usize,
}

impl Client {
    /// Connects to `url` (e.g. `http://127.0.0.1:50051`).
    pub async fn connect(url: &str) -> Result<Self, ClientError> {
        Client::connect_with(url, &ClientOptions::default()).await
    }

    /// Connects to `url` with a token and, with a root certificate, over TLS (`https://` is
    /// implied then).
    pub async fn connect_with(url: &str, opts: &ClientOptions) -> Result<Self, ClientError> {
        let r = Self::replica(url, opts, true).await?;
        Ok(Client {
            inner: r.inner.clone(),
            replicas: vec![r],
            sessions: Default::default(),
            worlds: Default::default(),
            fleets: Default::default(),
            turn: 0,
        })
    }

    /// Connects to replicas of a server: returns once at least one of `urls` is connected (the
    /// others connect when first used); [`Client::raw`] is the first connected one's.
    pub async fn connect_any(urls: &[&str]) -> Result<Self, ClientError> {
        Client::connect_any_with(urls, &ClientOptions::default()).await
    }

    /// [`Client::connect_any`] with a token and TLS.
    pub async fn connect_any_with(
        urls: &[&str],
        opts: &ClientOptions,
    ) -> Result<Self, ClientError> {
        let mut replicas = Vec::with_capacity(urls.len());
        let mut first = None;
        let mut why = Vec::new();
        for (i, url) in urls.iter().enumerate() {
            match tokio::time::timeout(CONNECT_TIMEOUT, Self::replica(url, opts, true)).await {
                Ok(Ok(r)) => {
                    first.get_or_insert(i);
                    replicas.push(r);
                }
                other => {
                    why.push(match other {
                        Ok(Err(e)) => e.to_string(),
                        _ => format!("{url}: no connection within {CONNECT_TIMEOUT:?}"),
                    });
                    replicas.push(Self::replica(url, opts, false).await?);
                }
            }
        }
        let Some(first) = first else {
            return Err(ClientError::Connect {
                url: urls.join(", "),
                why: if why.is_empty() {
                    "no address given".into()
                } else {
                    why.join("; ")
                },
            });
        };
        Ok(Client {
            inner: replicas[first].inner.clone(),
            replicas,
            sessions: Default::default(),
            worlds: Default::default(),
            fleets: Default::default(),
            turn: first,
        })
    }

    /// The clients of one replica; `eager` connects now, otherwise at first use.
    async fn replica(url: &str, opts: &ClientOptions, eager: bool) -> Result<Replica, ClientError> {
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
        let channel = if eager {
            endpoint.connect().await.map_err(|e| fail(e.to_string()))?
        } else {
            endpoint.connect_lazy()
        };
        let token = match &opts.token {
            Some(t) => Some(
                format!("Bearer {t}")
                    .parse()
                    .map_err(|_| fail("the token is not a valid header value".into()))?,
            ),
            None => None,
        };
        Ok(Replica {
            url: url.to_string(),
            inner: ControllerClient::with_interceptor(channel.clone(), AddToken(token)),
            // health is never behind the token
            health: tonic_health::pb::health_client::HealthClient::new(channel),
        })
    }

    /// The generated client, for every other RPC.
    pub fn raw(&mut self) -> &mut RawClient {
        &mut self.inner
    }

    /// The replicas' URLs.
    pub fn urls(&self) -> Vec<&str> {
        self.replicas.iter().map(|r| r.url.as_str()).collect()
    }

    /// Creates a session; with replicas, on the next healthy one in turn. A request with
    /// `world_ref` (a live world's `world_id` in place of `world`) goes to the replica that holds
    /// that world, and the client remembers the last `WorldSpec` it sent for that id, so that a
    /// session moved to another replica is made there from the spec itself.
    pub async fn create_session(
        &mut self,
        req: proto::CreateSessionRequest,
    ) -> Result<proto::SessionInfo, ClientError> {
        let fleet = req
            .controller
            .as_ref()
            .map_or(String::new(), |c| c.fleet.clone());
        let key = if fleet.is_empty() {
            session_key()
        } else {
            fleet_key(&fleet)
        };
        let held = (!req.world_ref.is_empty())
            .then(|| self.worlds.get(&req.world_ref))
            .flatten()
            .cloned();
        let (info, replica) = match &held {
            // a fleet's sessions live on one replica, the same for every client (rendezvous
            // hashing): the first of the fleet's order that serves
            _ if self.replicas.len() > 1 && !fleet.is_empty() => {
                let order = self.fleet_ranked(&fleet, None);
                create_in_order(self.replicas.clone(), order, &req, &key).await?
            }
            Some((_, at)) if self.replicas.len() > 1 => {
                create_in_order(self.replicas.clone(), vec![*at], &req, &key).await?
            }
            _ => self.create_on_some(&req, &key, None).await?,
        };
        let moved = !fleet.is_empty()
            && self
                .fleets
                .insert(fleet.clone(), replica)
                .is_some_and(|was| was != replica);
        let mut request = req;
        if let Some(w) = &request.world {
            self.worlds
                .insert(info.world_id.clone(), (w.clone(), replica));
        } else if let Some((spec, _)) = held {
            // what makes the session again elsewhere: the spec, which every replica takes
            request.world = Some(spec.clone());
            request.world_ref.clear();
            self.worlds.insert(info.world_id.clone(), (spec, replica));
        }
        self.sessions.insert(
            info.session_id.clone(),
            Remembered {
                request,
                replica,
                server_id: info.session_id.clone(),
                key,
                fleet,
                last: None,
            },
        );
        if moved {
            // the fleet's replica stopped serving: its other sessions here follow
            self.follow_fleet(&info.session_id).await?;
        }
        Ok(info)
    }

    /// The replicas in `fleet`'s order ([`fleet_rank`]), `avoid` last.
    fn fleet_ranked(&self, fleet: &str, avoid: Option<usize>) -> Vec<usize> {
        let mut order: Vec<usize> = (0..self.replicas.len()).collect();
        order.sort_by_key(|&i| {
            (
                std::cmp::Reverse(fleet_rank(fleet, &self.replicas[i].url)),
                i,
            )
        });
        if let Some(a) = avoid {
            order.retain(|&i| i != a);
            order.push(a);
        }
        order
    }

    /// Session `session_id` of a fleet has moved: every other session of its fleet moves to the
    /// same replica, made again there and primed with one tick at the last state a drive sent
    /// for it (so the robots see each other there as they did); what is left on the old replica
    /// is closed in the background.
    async fn follow_fleet(&mut self, session_id: &str) -> Result<(), ClientError> {
        let Some(s) = self.sessions.get(session_id) else {
            return Ok(());
        };
        if s.fleet.is_empty() {
            return Ok(());
        }
        let (fleet, to) = (s.fleet.clone(), s.replica);
        self.fleets.insert(fleet.clone(), to);
        let others: Vec<(String, Remembered)> = self
            .sessions
            .iter()
            .filter(|(id, t)| id.as_str() != session_id && t.fleet == fleet && t.replica != to)
            .map(|(id, t)| (id.clone(), t.clone()))
            .collect();
        for (id, t) in others {
            let (info, at) =
                create_in_order(self.replicas.clone(), vec![to], &t.request, &t.key).await?;
            if let Some((state, target)) = &t.last {
                let prime = proto::ControlRequest {
                    session_id: info.session_id.clone(),
                    state: state.clone(),
                    target: target.clone(),
                    ..Default::default()
                };
                let mut inner = self.replicas[at].inner.clone();
                let call = with_session(tokio_stream::once(prime), &t.key);
                if let Ok(replies) = inner.stream_control(call).await {
                    let _ = replies.into_inner().message().await;
                }
            }
            let mut left = self.replicas[t.replica].inner.clone();
            let (old, key) = (t.server_id.clone(), t.key.clone());
            tokio::spawn(async move {
                let r = with_session(proto::SessionRef { session_id: old }, &key);
                let _ = left.close_session(r).await;
            });
            self.adopt(&id, info, at);
        }
        Ok(())
    }

    /// Creates `req` on a replica, trying them in turn from the next one (`avoid` last):
    /// the session and the replica's index.
    async fn create_on_some(
        &mut self,
        req: &proto::CreateSessionRequest,
        key: &str,
        avoid: Option<usize>,
    ) -> Result<(proto::SessionInfo, usize), ClientError> {
        if self.replicas.len() == 1 {
            // one address (a server, or a proxy in front of replicas): no choice to make here
            let call = with_session(req.clone(), key);
            let info = self.replicas[0].inner.create_session(call).await?;
            return Ok((info.into_inner(), 0));
        }
        let order = self.order(avoid);
        create_in_order(self.replicas.clone(), order, req, key).await
    }

    /// The replicas to try for a new session: in turn from the next one, `avoid` last.
    fn order(&mut self, avoid: Option<usize>) -> Vec<usize> {
        let n = self.replicas.len();
        let mut order: Vec<usize> = (0..n).map(|k| (self.turn + k) % n).collect();
        self.turn = (self.turn + 1) % n;
        if let Some(a) = avoid {
            order.retain(|&i| i != a);
            order.push(a);
        }
        order
    }

    /// Where session `session_id` lives now: its replica, its id there and its key.
    fn locate(&self, session_id: &str) -> (usize, String, String) {
        match self.sessions.get(session_id) {
            Some(s) => (s.replica, s.server_id.clone(), s.key.clone()),
            None => (0, session_id.to_string(), session_id.to_string()),
        }
    }

    /// Creates session `session_id` again on another healthy replica.
    async fn move_session(&mut self, session_id: &str) -> Result<(), ClientError> {
        let (req, from, key, fleet) = match self.sessions.get(session_id) {
            Some(s) => (s.request.clone(), s.replica, s.key.clone(), s.fleet.clone()),
            None => return Err(ClientError::StreamEnded),
        };
        let (info, to) = if fleet.is_empty() || self.replicas.len() == 1 {
            self.create_on_some(&req, &key, Some(from)).await?
        } else {
            // a fleet moves to the next replica of its order, as every client's does
            let order = self.fleet_ranked(&fleet, Some(from));
            create_in_order(self.replicas.clone(), order, &req, &key).await?
        };
        self.adopt(session_id, info, to);
        Ok(())
    }

    /// Session `session_id` lives as `info` on replica `to` from now on.
    fn adopt(&mut self, session_id: &str, info: proto::SessionInfo, to: usize) {
        if let Some(s) = self.sessions.get_mut(session_id) {
            s.replica = to;
            s.server_id = info.session_id;
        }
    }

    /// Moves a driven session whose replica went away: the stream on another replica, whose
    /// first request is state `step`; the move is counted in `run`.
    async fn move_during(
        &mut self,
        run: &mut ClosedLoop,
        session_id: &str,
        step: usize,
    ) -> Result<ControlStream, ClientError> {
        let t0 = Instant::now();
        self.move_session(session_id).await?;
        self.follow_fleet(session_id).await?;
        let stream = self.open_stream_at(session_id, step as u64).await?;
        let ms = t0.elapsed().as_secs_f64() * 1e3;
        run.count_move(step, ms, ms, false);
        Ok(stream)
    }

    /// Starts creating session `session_id` again on another healthy replica, in the
    /// background, while its draining replica still answers: the new session is primed with
    /// one tick at `state` (its world built and its field relaxed for `target`), so the
    /// switch costs the drive about one warm tick.
    fn prepare_move(&mut self, session_id: &str, state: &[f64], target: &[f64]) -> Option<Pending> {
        let s = self.sessions.get(session_id)?;
        let (req, from, key) = (s.request.clone(), s.replica, s.key.clone());
        let order = if s.fleet.is_empty() || self.replicas.len() == 1 {
            self.order(Some(from))
        } else {
            self.fleet_ranked(&s.fleet.clone(), Some(from))
        };
        let replicas = self.replicas.clone();
        let (state, target) = (state.to_vec(), target.to_vec());
        Some(tokio::spawn(async move {
            let t0 = Instant::now();
            let (info, to) = create_in_order(replicas.clone(), order, &req, &key).await?;
            let mut inner = replicas[to].inner.clone();
            let prime = proto::ControlRequest {
                session_id: info.session_id.clone(),
                state,
                target,
                ..Default::default()
            };
            // a failed prime is no loss: the drive's own first tick there says what is wrong
            let call = with_session(tokio_stream::once(prime), &key);
            if let Ok(replies) = inner.stream_control(call).await {
                let _ = replies.into_inner().message().await;
            }
            Ok((info, to, t0.elapsed().as_secs_f64() * 1e3))
        }))
    }

    /// Switches a driven session to the replica a finished [`Client::prepare_move`] created it
    /// on; the session left behind on the draining replica is closed in the background.
    async fn finish_move(
        &mut self,
        run: &mut ClosedLoop,
        session_id: &str,
        step: usize,
        done: (proto::SessionInfo, usize, f64),
        waited: Instant,
    ) -> Result<ControlStream, ClientError> {
        let (info, to, recreate_ms) = done;
        let (from, old, key) = self.locate(session_id);
        let mut left = self.replicas[from].inner.clone();
        tokio::spawn(async move {
            let r = with_session(proto::SessionRef { session_id: old }, &key);
            let _ = left.close_session(r).await;
        });
        self.adopt(session_id, info, to);
        self.follow_fleet(session_id).await?;
        let stream = self.open_stream_at(session_id, step as u64).await?;
        run.count_move(
            step,
            recreate_ms,
            waited.elapsed().as_secs_f64() * 1e3,
            true,
        );
        Ok(stream)
    }

    /// The URL of the replica session `session_id` lives on now (`None` for a session this
    /// client did not create).
    pub fn replica_of(&self, session_id: &str) -> Option<&str> {
        self.sessions
            .get(session_id)
            .map(|s| self.replicas[s.replica].url.as_str())
    }

    /// `UpdateWorld` of a session; the world is remembered, so a session created again
    /// elsewhere gets it.
    pub async fn update_world(
        &mut self,
        session_id: &str,
        world: proto::WorldSpec,
    ) -> Result<proto::SessionInfo, ClientError> {
        let (i, sid, key) = self.locate(session_id);
        let req = with_session(
            proto::UpdateWorldRequest {
                session_id: sid,
                world: Some(world.clone()),
            },
            &key,
        );
        let info = self.replicas[i].inner.update_world(req).await?.into_inner();
        if let Some(s) = self.sessions.get_mut(session_id) {
            s.request.world = Some(world.clone());
            // the session's new world has an id of its own, which world_ref may name
            self.worlds
                .insert(info.world_id.clone(), (world, s.replica));
        }
        Ok(info)
    }

    /// Closes a session.
    pub async fn close(&mut self, session_id: &str) -> Result<proto::SessionInfo, ClientError> {
        let (i, sid, key) = self.locate(session_id);
        let r = with_session(proto::SessionRef { session_id: sid }, &key);
        let info = self.replicas[i].inner.close_session(r).await?.into_inner();
        self.sessions.remove(session_id);
        Ok(info)
    }

    /// Opens a `StreamControl` stream on `session_id`.
    pub async fn open_stream(&mut self, session_id: &str) -> Result<ControlStream, ClientError> {
        self.open_stream_at(session_id, 0).await
    }

    /// A stream on the session's current replica whose first request has sequence number `seq`.
    async fn open_stream_at(
        &mut self,
        session_id: &str,
        seq: u64,
    ) -> Result<ControlStream, ClientError> {
        let (i, sid, key) = self.locate(session_id);
        let (tx, rx) = tokio::sync::mpsc::channel::<proto::ControlRequest>(2);
        let req = with_session(tokio_stream::wrappers::ReceiverStream::new(rx), &key);
        let replies = self.replicas[i]
            .inner
            .stream_control(req)
            .await?
            .into_inner();
        Ok(ControlStream {
            tx,
            replies,
            session_id: sid,
            seq,
            first: seq,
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
        // a session this client made can be made again: on another replica, or through the one
        // address (a proxy in front of replicas) on whichever replica that routes it to
        let movable = self.sessions.contains_key(session_id);
        let max_moves = 4 * self.replicas.len();
        let mut stream = self.open_stream(session_id).await?;
        let mut run = ClosedLoop {
            states: vec![start.to_vec()],
            end: LoopEnd::OutOfSteps,
            round_trip_ms: Vec::new(),
            compute_ms: Vec::new(),
            failovers: 0,
            moves: Vec::new(),
        };
        let mut q = start.to_vec();
        let mut step = 0;
        // a session being created again elsewhere while a draining replica still answers
        let mut pending: Option<Pending> = None;
        let mut tried: Option<Instant> = None;
        while step <= max_steps {
            if pending.as_ref().is_some_and(|p| p.is_finished()) {
                let t0 = Instant::now();
                if let Some(Ok(done)) = joined(pending.take()).await {
                    stream = self
                        .finish_move(&mut run, session_id, step, done, t0)
                        .await?;
                }
                // a failed preparation: the draining replica goes on, and a later reply tries again
            }
            let t0 = Instant::now();
            // a stream's first request carries the target (the first stream's, or the one on
            // the replica the session moved to)
            let first = stream.seq == stream.first;
            if let Some(s) = self.sessions.get_mut(session_id) {
                s.last = Some((q.clone(), target.to_vec()));
            }
            let reply = match stream.tick(&q, first.then_some(target), None).await {
                Ok(r) => r,
                // (NOT_FOUND: the replica no longer knows the session, restarted or, behind a
                // proxy, another replica the session's key is routed to now)
                Err(e)
                    if movable
                        && (e.is_unavailable() || e.is_not_found())
                        && run.failovers < max_moves =>
                {
                    let t0 = Instant::now();
                    // the replica went away: the same state, from another one (the one being
                    // prepared, if any)
                    stream = match joined(pending.take()).await {
                        Some(Ok(done)) => {
                            self.finish_move(&mut run, session_id, step, done, t0)
                                .await?
                        }
                        _ => self.move_during(&mut run, session_id, step).await?,
                    };
                    continue;
                }
                Err(e) => return Err(e),
            };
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
            step += 1;
            let due = tried.is_none_or(|t| t.elapsed() >= RETRY_PREPARE);
            if reply.draining && movable && pending.is_none() && due && run.failovers < max_moves {
                // the replica still answers: the session is made elsewhere meanwhile (again
                // after a pause, if no replica took it: one may become ready)
                tried = Some(Instant::now());
                pending = self.prepare_move(session_id, &q, target);
            }
        }
        if let Some(p) = pending {
            // the drive ended first: the session prepared elsewhere is not needed
            let replicas = self.replicas.clone();
            let (_, _, key) = self.locate(session_id);
            tokio::spawn(async move {
                if let Ok(Ok((info, to, _))) = p.await {
                    let mut c = replicas[to].inner.clone();
                    let r = with_session(
                        proto::SessionRef {
                            session_id: info.session_id,
                        },
                        &key,
                    );
                    let _ = c.close_session(r).await;
                }
            });
        }
        Ok(run)
    }
}

/// A session being created again on another replica: its info, the replica, the time it took.
type Pending = tokio::task::JoinHandle<Result<(proto::SessionInfo, usize, f64), ClientError>>;

/// What a background preparation gave (`None` when there was none, or its task failed).
async fn joined(
    p: Option<Pending>,
) -> Option<Result<(proto::SessionInfo, usize, f64), ClientError>> {
    p?.await.ok()
}

/// Creates `req` on the first of `order` whose health says SERVING and that takes it: the
/// session and the replica's index.
async fn create_in_order(
    mut replicas: Vec<Replica>,
    order: Vec<usize>,
    req: &proto::CreateSessionRequest,
    key: &str,
) -> Result<(proto::SessionInfo, usize), ClientError> {
    let mut last = None;
    for i in order {
        let r = &mut replicas[i];
        if !r.healthy().await {
            continue;
        }
        match r.inner.create_session(with_session(req.clone(), key)).await {
            Ok(info) => return Ok((info.into_inner(), i)),
            // a replica that started draining meanwhile, or went away: the next one
            Err(s) if s.code() == tonic::Code::Unavailable => last = Some(s),
            Err(s) => return Err(s.into()),
        }
    }
    Err(last
        .unwrap_or_else(|| tonic::Status::unavailable("no replica is healthy"))
        .into())
}

/// The server's compute of one tick (the three layers), milliseconds.
pub fn compute_ms(reply: &proto::ControlReply) -> f64 {
    reply.timings.map_or(0.0, |t| {
        (t.discretizing_ns + t.interneuron_ns + t.control_ns) as f64 / 1e6
    })
}

/// `message` with the metadata `x-session-id: session_id` (what an L7 proxy can route a
/// session's calls on; the server ignores it).
fn with_session<T>(message: T, session_id: &str) -> tonic::Request<T> {
    let mut req = tonic::Request::new(message);
    if let Ok(v) = session_id.parse() {
        req.metadata_mut().insert(SESSION_KEY_HEADER, v);
    }
    req
}

impl ClientError {
    /// The server does not know the session (or another thing the request names).
    pub fn is_not_found(&self) -> bool {
        matches!(self, ClientError::Status(s) if s.code() == tonic::Code::NotFound)
    }

    /// The server (or the way to it) is unavailable: another replica may serve. A status the
    /// transport made (a connection reset under a stream: `UNKNOWN` with the transport's error as
    /// its source) counts; one the server sent never has a source.
    pub fn is_unavailable(&self) -> bool {
        match self {
            ClientError::Status(s) => {
                s.code() == tonic::Code::Unavailable
                    || (matches!(s.code(), tonic::Code::Unknown | tonic::Code::Cancelled)
                        && std::error::Error::source(s).is_some())
            }
            ClientError::StreamEnded | ClientError::Connect { .. } => true,
            ClientError::Map(_) => false,
        }
    }
}

/// An open `StreamControl` stream: one reply per state, in order.
#[derive(Debug)]
pub struct ControlStream {
    tx: tokio::sync::mpsc::Sender<proto::ControlRequest>,
    replies: tonic::Streaming<proto::ControlReply>,
    session_id: String,
    seq: u64,
    /// The sequence number of the stream's first request (which carries the session and target).
    first: u64,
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
        let first = self.seq == self.first;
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
        ..Default::default()
    }
}

/// The paper's linear plant f0 (n = 2, m = 4).
pub fn paper_plant() -> proto::PlantSpec {
    proto::PlantSpec {
        kind: Some(proto::plant_spec::Kind::Linear(
            proto::LinearPlant::default(),
        )),
        ..Default::default()
    }
}

/// A session request with the default controller.
pub fn session(world: proto::WorldSpec, plant: proto::PlantSpec) -> proto::CreateSessionRequest {
    proto::CreateSessionRequest {
        world_ref: String::new(),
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
        ..Default::default()
    }
}
