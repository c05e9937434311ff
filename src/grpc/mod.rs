//! The gRPC adapter: `neuropilot.v1.Controller` (with health and reflection) on top of the
//! service's registry.
//!
//! - [`proto`]: the generated `neuropilot.v1` messages, client and server;
//! - [`spec`]: requests into the service's plans, with every check the model does not do;
//! - [`server`]: the `Controller` implementation (a thin layer of conversions);
//! - [`status`]: the one place where errors become gRPC status codes;
//! - [`security`]: TLS settings and the bearer token, read and checked at start;
//! - [`transport`]: the port's connections: handshakes with a timeout, the connection cap.
//!
//! [`serve`] runs the server until its shutdown future resolves; then every stream ends with
//! UNAVAILABLE, every session closes, and the call returns.

pub mod security;
pub mod server;
pub mod spec;
pub mod status;
pub mod transport;

/// The generated `neuropilot.v1` protocol.
#[allow(missing_docs, clippy::all)]
pub mod proto {
    tonic::include_proto!("neuropilot.v1");

    /// The encoded file descriptor set of `neuropilot.v1` (for server reflection).
    pub const FILE_DESCRIPTOR_SET: &[u8] =
        include_bytes!(concat!(env!("OUT_DIR"), "/neuropilot_descriptor.bin"));
}

use crate::service::{NoWeights, Registry, ServiceConfig, WeightsStore};
use crate::telemetry::dashboard::HttpListeners;
use proto::controller_server::ControllerServer;
use std::future::Future;
use std::net::SocketAddr;
use std::sync::Arc;
use std::time::Duration;
use tokio::net::TcpListener;
use tokio_util::sync::CancellationToken;

/// How often the server gives freed memory back to the system (glibc).
#[cfg(all(target_os = "linux", target_env = "gnu"))]
const TRIM_EVERY: Duration = Duration::from_secs(10);

/// Failure to run the server at all.
#[derive(Debug, thiserror::Error)]
pub enum ServeError {
    /// The listener's address could not be read.
    #[error("listener: {0}")]
    Listener(#[from] std::io::Error),
    /// The transport failed.
    #[error("transport: {0}")]
    Transport(#[from] tonic::transport::Error),
    /// Reflection could not be built from the descriptor set.
    #[error("reflection: {0}")]
    Reflection(#[from] tonic_reflection::server::Error),
    /// The server task panicked or was cancelled.
    #[error("server task: {0}")]
    Task(String),
    /// The service could not start (its layers runtime).
    #[error(transparent)]
    Service(#[from] crate::service::ServiceError),
    /// The TLS or token files could not be used.
    #[error(transparent)]
    Security(#[from] security::SecurityError),
    /// A telemetry exporter (metrics, dashboard) could not start.
    #[error("telemetry: {0}")]
    Telemetry(#[from] crate::telemetry::TelemetryError),
}

/// Serves `neuropilot.v1.Controller` (plus health and reflection) on `listener` until `shutdown`
/// resolves, with no learned weights.
pub async fn serve(
    listener: TcpListener,
    config: ServiceConfig,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> Result<(), ServeError> {
    serve_with(listener, config, Arc::new(NoWeights), shutdown).await
}

/// [`serve`] with a store of learned weights. The TLS and token files are read and checked
/// before anything else starts.
pub async fn serve_with(
    listener: TcpListener,
    config: ServiceConfig,
    weights: Arc<dyn WeightsStore>,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> Result<(), ServeError> {
    let material = security::Material::load(&config.security)?;
    let http = HttpListeners::bind(&config.telemetry).await?;
    prepare(listener, http, config, weights, material, shutdown)
        .await?
        .await
}

/// [`serve_with`] with the telemetry listeners (`config.telemetry.metrics` / `dashboard`)
/// already bound.
pub async fn serve_bound(
    listener: TcpListener,
    http: HttpListeners,
    config: ServiceConfig,
    weights: Arc<dyn WeightsStore>,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> Result<(), ServeError> {
    let material = security::Material::load(&config.security)?;
    prepare(listener, http, config, weights, material, shutdown)
        .await?
        .await
}

/// Everything that can keep the server from serving (the registry and its runtime, reflection,
/// the telemetry servers), done before it is declared started; what it returns serves until
/// `shutdown`.
async fn prepare(
    listener: TcpListener,
    http: HttpListeners,
    config: ServiceConfig,
    weights: Arc<dyn WeightsStore>,
    material: security::Material,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> Result<impl Future<Output = Result<(), ServeError>> + Send, ServeError> {
    let addr = listener.local_addr()?;
    let token = CancellationToken::new();
    let registry = Arc::new(
        Registry::new(config, weights, token.clone())
            .map_err(|e| ServeError::Task(e.to_string()))?,
    );
    let service = server::ControllerService::new(registry.clone());

    let (health, health_service) = tonic_health::server::health_reporter();
    health
        .set_serving::<ControllerServer<server::ControllerService>>()
        .await;
    let reflection_v1 = tonic_reflection::server::Builder::configure()
        .register_encoded_file_descriptor_set(proto::FILE_DESCRIPTOR_SET)
        .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
        .build_v1()?;
    let reflection_v1alpha = tonic_reflection::server::Builder::configure()
        .register_encoded_file_descriptor_set(proto::FILE_DESCRIPTOR_SET)
        .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
        .build_v1alpha()?;
    let security::Material {
        tls,
        token: bearer_token,
    } = material;
    let bearer = security::Bearer {
        token: bearer_token,
    };
    let authorize: Option<crate::telemetry::dashboard::Authorize> = bearer.token.clone().map(|t| {
        Arc::new(move |h: Option<&str>| security::bearer_matches(h, &t))
            as crate::telemetry::dashboard::Authorize
    });
    http.spawn(
        Arc::new(server::RegistryView(registry.clone())),
        authorize,
        token.clone(),
    )?;
    let grace = Duration::from_millis(registry.config.runtime.shutdown_grace_ms);

    // the caller's signal starts the drain: the Controller's health goes NOT_SERVING at once (a
    // readiness probe takes the replica out of rotation), new sessions are refused, the running
    // streams go on with replies that say `draining` so that their clients move them elsewhere;
    // Learns that save wind up in time to save; when nothing runs any more, or the grace is
    // over, the token is cancelled: what still streams ends UNAVAILABLE, then tonic stops
    let drain_started = Arc::new(std::sync::OnceLock::new());
    {
        let token = token.clone();
        let health = health.clone();
        let registry = registry.clone();
        let drain_started = drain_started.clone();
        tokio::spawn(async move {
            tokio::select! {
                _ = shutdown => {}
                _ = token.cancelled() => {}
            }
            let started = tokio::time::Instant::now();
            let _ = drain_started.set(started);
            health
                .set_not_serving::<ControllerServer<server::ControllerService>>()
                .await;
            registry.draining.cancel();
            tracing::info!(?grace, "draining: new sessions refused, running streams go on until they end or the grace is over");
            let wind_up_at = started + grace.saturating_sub(save_reserve(grace));
            let end_at = started + grace;
            let mut poll = tokio::time::interval(DRAIN_POLL);
            poll.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
            loop {
                tokio::select! {
                    _ = tokio::time::sleep_until(wind_up_at), if !registry.wind_up.is_cancelled() => {
                        registry.wind_up.cancel();
                    }
                    _ = tokio::time::sleep_until(end_at) => break,
                    _ = poll.tick() => if !registry.busy() { break },
                    _ = token.cancelled() => break,
                }
            }
            registry.wind_up.cancel();
            tracing::info!("shutting down: ending streams and closing sessions");
            token.cancel();
        });
    }
    // idle sessions are closed now and then
    {
        let registry = registry.clone();
        let token = token.clone();
        let timeout = registry.config.runtime.idle_timeout_secs;
        if timeout > 0 {
            tokio::spawn(async move {
                let mut every =
                    tokio::time::interval(Duration::from_secs(timeout.div_ceil(4).max(1)));
                loop {
                    tokio::select! {
                        _ = every.tick() => { registry.reap_idle(); }
                        _ = token.cancelled() => break,
                    }
                }
            });
        }
    }

    // memory that finished requests and plant links freed goes back to the system now and then:
    // glibc keeps it in its per-thread arenas otherwise, and RSS climbs with the threads that come
    // and go (each plant link has its own); a trim takes the arenas' locks briefly. The binary
    // allocates with mimalloc, which gives memory back itself; this serves programs that embed
    // the server on glibc's allocator (and what C code allocates)
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        let token = token.clone();
        tokio::spawn(async move {
            let mut every = tokio::time::interval(TRIM_EVERY);
            every.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
            loop {
                tokio::select! {
                    _ = every.tick() => {
                        // SAFETY: malloc_trim only gives free memory back; no pointer is involved
                        let trim = tokio::task::spawn_blocking(|| unsafe { libc::malloc_trim(0) });
                        let _ = trim.await;
                    }
                    _ = token.cancelled() => break,
                }
            }
        });
    }

    Ok(async move {
        tracing::info!(%addr, "neuropilot serving neuropilot.v1.Controller");
        let limits = registry.config.limits.clone();
        let incoming = transport::incoming(
            listener,
            transport::Admission {
                tls,
                handshake_timeout: Duration::from_millis(
                    registry.config.security.handshake_timeout_ms,
                ),
                max_connections: limits.max_connections,
            },
            token.clone(),
        );
        // a silent peer is noticed within keepalive interval + timeout, and its streams end then;
        // concurrency is bounded per connection, high enough for a fleet client's many streams
        // TLS is done by `transport` (with its handshake timeout and the connection cap), so tonic
        // sees established connections only
        let mut builder = tonic::transport::Server::builder()
            .http2_keepalive_interval(Some(Duration::from_secs(20)))
            .http2_keepalive_timeout(Some(Duration::from_secs(10)))
            .max_concurrent_streams(Some(limits.max_streams_per_connection));
        use tonic::service::interceptor::InterceptedService;
        let serving = builder
            .add_service(health_service)
            .add_service(InterceptedService::new(reflection_v1, bearer.clone()))
            .add_service(InterceptedService::new(reflection_v1alpha, bearer.clone()))
            .add_service(InterceptedService::new(
                ControllerServer::new(service)
                    .max_decoding_message_size(limits.max_request_bytes)
                    .max_encoding_message_size(limits.max_reply_bytes),
                bearer.clone(),
            ))
            .serve_with_incoming_shutdown(incoming, token.clone().cancelled_owned());
        // the drain ends by cancelling the token (streams end UNAVAILABLE); a connection that
        // does not close after that gets `STOP_AFTER_DRAIN`, then the server stops whatever its
        // clients do
        let deadline = {
            let token = token.clone();
            async move {
                token.cancelled().await;
                tokio::time::sleep(STOP_AFTER_DRAIN).await;
            }
        };
        let result = tokio::select! {
            r = serving => r,
            _ = deadline => {
                tracing::warn!(?grace, "streams did not end within the grace period; stopping anyway");
                Ok(())
            }
        };
        token.cancel();
        registry.close_all();
        // jobs whose clients left may still be saving what they learned: they get what is left of
        // the grace period (from the signal), no more
        registry.jobs.close();
        let end = drain_started
            .get()
            .copied()
            .unwrap_or_else(tokio::time::Instant::now)
            + grace
            + STOP_AFTER_DRAIN;
        if tokio::time::timeout_at(end, registry.jobs.wait())
            .await
            .is_err()
        {
            tracing::warn!(
                jobs = registry.jobs.len(),
                "jobs still running after the grace period; stopping anyway"
            );
        }
        tracing::info!(%addr, "server stopped");
        result.map_err(ServeError::from)
    })
}

/// How often a draining server looks whether anything still runs.
const DRAIN_POLL: Duration = Duration::from_millis(20);
/// After the drain, how long connections get to close before the server stops anyway.
const STOP_AFTER_DRAIN: Duration = Duration::from_secs(2);

/// The part of the grace period kept for the saves of Learns that wind up: a quarter of it, at
/// most two seconds (a save is one weights file written, synced and renamed).
fn save_reserve(grace: Duration) -> Duration {
    (grace / 4).min(Duration::from_secs(2))
}

/// A server running in the background (tests, benches, embedding).
pub struct RunningServer {
    /// The address it listens on.
    pub addr: SocketAddr,
    /// Where `/metrics` is served, when `config.telemetry.metrics` is set.
    pub metrics_addr: Option<SocketAddr>,
    /// Where the dashboard is served, when `config.telemetry.dashboard` is set.
    pub dashboard_addr: Option<SocketAddr>,
    stop: Option<tokio::sync::oneshot::Sender<()>>,
    join: tokio::task::JoinHandle<Result<(), ServeError>>,
}

impl RunningServer {
    /// A server on a free loopback port with the default configuration and no weights directory
    /// (the in-process server of demos and benches).
    pub async fn start_local() -> Result<Self, ServeError> {
        let addr = SocketAddr::from(([127, 0, 0, 1], 0));
        Self::start(addr, ServiceConfig::default(), Arc::new(NoWeights)).await
    }

    /// Binds `addr` (port 0 = any free port) and serves in a background task. Fails, having
    /// started nothing that goes on, when the server could not serve: unusable TLS or token
    /// files (read first), an address or telemetry port that cannot be bound, a registry that
    /// cannot start.
    pub async fn start(
        addr: SocketAddr,
        config: ServiceConfig,
        weights: Arc<dyn WeightsStore>,
    ) -> Result<Self, ServeError> {
        // the security files first, then the listeners, then everything else that can fail:
        // an Ok here is a server that serves
        let material = security::Material::load(&config.security)?;
        let listener = TcpListener::bind(addr).await?;
        let addr = listener.local_addr()?;
        let http = HttpListeners::bind(&config.telemetry).await?;
        let (metrics_addr, dashboard_addr) = (http.metrics_addr(), http.dashboard_addr());
        let (stop, rx) = tokio::sync::oneshot::channel::<()>();
        let serving = prepare(listener, http, config, weights, material, async move {
            let _ = rx.await;
        })
        .await?;
        let join = tokio::spawn(serving);
        Ok(RunningServer {
            addr,
            metrics_addr,
            dashboard_addr,
            stop: Some(stop),
            join,
        })
    }

    /// `http://addr`, for clients.
    pub fn url(&self) -> String {
        format!("http://{}", self.addr)
    }

    /// Signals shutdown and waits until the server has stopped.
    pub async fn shutdown(mut self) -> Result<(), ServeError> {
        if let Some(s) = self.stop.take() {
            let _ = s.send(());
        }
        match (&mut self.join).await {
            Ok(r) => r,
            Err(e) => Err(ServeError::Task(e.to_string())),
        }
    }
}
