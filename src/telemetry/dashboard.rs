//! The HTTP side of telemetry: `--metrics ADDR` (Prometheus text at `/metrics`) and
//! `--dashboard ADDR` (the live page at `/`, plus the JSON and server-sent-events endpoints it
//! reads). Both are axum routers on their own listeners, stopped with the server.
//!
//! Dashboard endpoints:
//!
//! - `GET /` — the page ([`PAGE`], self-contained: no CDN, no external script or font);
//! - `GET /events?session=ID` — server-sent events, one `snapshot` every 500 ms: the cumulative
//!   [`Totals`](super::hub::Totals), the open sessions and the chosen session's path and target;
//! - `GET /api/sessions` — open sessions (JSON);
//! - `GET /api/snapshot?session=ID` — one snapshot, as `/events` sends them (the page reads one
//!   before its load event, so that a screenshot taken at load shows data);
//! - `GET /api/field?session=ID` — that session's equilibrium field at its last state and target
//!   (activity with `null` at inactive neurons = obstacles), box, path and target (JSON);
//! - `GET /metrics` — also served here when metrics are on.

use crate::model::field::EquilibriumMap;
use crate::telemetry::hub::Hub;
use crate::telemetry::TelemetryConfig;
use axum::extract::{Query, State};
use axum::http::{header, StatusCode};
use axum::response::sse::{Event, KeepAlive, Sse};
use axum::response::{Html, IntoResponse, Response};
use axum::routing::get;
use axum::{Json, Router};
use metrics_exporter_prometheus::PrometheusHandle;
use serde::Deserialize;
use serde_json::json;
use std::convert::Infallible;
use std::net::SocketAddr;
use std::sync::Arc;
use std::time::Duration;
use tokio::net::TcpListener;
use tokio_stream::wrappers::ReceiverStream;
use tokio_util::sync::CancellationToken;

/// One open session, as the dashboard lists it.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct SessionSummary {
    /// Session id.
    pub id: String,
    /// State dimension.
    pub dimensions: usize,
    /// Discretizing neurons.
    pub neurons: usize,
    /// Solver name.
    pub solver: String,
    /// Streams running.
    pub streams: u32,
}

/// A session's equilibrium, as the dashboard draws it.
#[derive(Debug, Clone, PartialEq)]
pub struct FieldView {
    /// The equilibrium.
    pub map: EquilibriumMap,
    /// Box lower corner.
    pub lower: Vec<f64>,
    /// Box upper corner.
    pub upper: Vec<f64>,
}

/// Why the field of a session could not be computed (the server's own error).
pub type FieldError = Box<dyn std::error::Error + Send + Sync>;

/// The field of a session, computed off the async workers.
pub type FieldFuture<'a> =
    std::pin::Pin<Box<dyn std::future::Future<Output = Result<FieldView, FieldError>> + Send + 'a>>;

/// What the dashboard reads of a server: the narrow interface the server implements over its
/// sessions, so that telemetry depends on nothing above it.
pub trait Observatory: Send + Sync + 'static {
    /// The ticks recorded for the dashboard.
    fn hub(&self) -> &Hub;
    /// The open sessions.
    fn sessions(&self) -> Vec<SessionSummary>;
    /// The equilibrium of `session` for `state` and `target`.
    fn field(&self, session: &str, state: Vec<f64>, target: Vec<f64>) -> FieldFuture<'_>;
}

/// The dashboard page (embedded).
pub const PAGE: &str = include_str!("dashboard.html");

/// The telemetry listeners of one server, bound before it starts (so that port 0 works and the
/// addresses are known).
#[derive(Debug, Default)]
pub struct HttpListeners {
    metrics: Option<TcpListener>,
    dashboard: Option<TcpListener>,
}

impl HttpListeners {
    /// Binds what `cfg` asks for (nothing by default).
    pub async fn bind(cfg: &TelemetryConfig) -> std::io::Result<Self> {
        let metrics = match cfg.metrics {
            Some(a) => Some(TcpListener::bind(a).await?),
            None => None,
        };
        let dashboard = match cfg.dashboard {
            Some(a) => Some(TcpListener::bind(a).await?),
            None => None,
        };
        Ok(HttpListeners { metrics, dashboard })
    }

    /// The bound metrics address.
    pub fn metrics_addr(&self) -> Option<SocketAddr> {
        self.metrics.as_ref().and_then(|l| l.local_addr().ok())
    }

    /// The bound dashboard address.
    pub fn dashboard_addr(&self) -> Option<SocketAddr> {
        self.dashboard.as_ref().and_then(|l| l.local_addr().ok())
    }

    /// Starts the servers in background tasks; they stop when `token` is cancelled.
    /// With `authorize`, a request passes only when it says yes to the request's
    /// `Authorization` header, or (for the page opened in a browser) to `Bearer <t>` for a
    /// `token=<t>` query parameter.
    pub fn spawn(
        self,
        registry: Arc<dyn Observatory>,
        authorize: Option<Authorize>,
        token: CancellationToken,
    ) -> Result<(), super::TelemetryError> {
        let handle = if self.metrics.is_some() || self.dashboard.is_some() {
            // the dashboard's /metrics works when the recorder can be installed at all
            match super::metrics::install() {
                Ok(h) => Some(h),
                Err(e) if self.metrics.is_some() => return Err(e),
                Err(_) => None,
            }
        } else {
            None
        };
        if let Some(h) = &handle {
            let h = h.clone();
            let token = token.clone();
            tokio::spawn(async move {
                let mut every = tokio::time::interval(Duration::from_secs(5));
                loop {
                    tokio::select! {
                        _ = every.tick() => h.run_upkeep(),
                        _ = token.cancelled() => break,
                    }
                }
            });
        }
        let state = DashState {
            registry,
            metrics: handle,
            token: token.clone(),
        };
        if let Some(l) = self.metrics {
            let app = Router::new()
                .route("/metrics", get(metrics))
                .route("/", get(|| async { "neuropilot: see /metrics\n" }))
                .with_state(state.clone())
                .layer(axum::middleware::from_fn_with_state(
                    authorize.clone(),
                    check_token,
                ));
            spawn_server("metrics", l, app, token.clone());
        }
        if let Some(l) = self.dashboard {
            let app = Router::new()
                .route("/", get(|| async { Html(PAGE) }))
                .route("/events", get(events))
                .route("/api/sessions", get(sessions))
                .route("/api/snapshot", get(snapshot_now))
                .route("/api/field", get(field))
                .route("/metrics", get(metrics))
                .with_state(state)
                .layer(axum::middleware::from_fn_with_state(authorize, check_token));
            spawn_server("dashboard", l, app, token);
        }
        Ok(())
    }
}

/// Says whether an `Authorization` value may see the telemetry (the server's token check).
pub type Authorize = Arc<dyn Fn(Option<&str>) -> bool + Send + Sync>;

/// Lets a request through when the server checks nothing or the request is authorized.
async fn check_token(
    State(authorize): State<Option<Authorize>>,
    req: axum::extract::Request,
    next: axum::middleware::Next,
) -> Response {
    if let Some(ok) = &authorize {
        let header = req
            .headers()
            .get(header::AUTHORIZATION)
            .and_then(|v| v.to_str().ok());
        let in_query = req.uri().query().is_some_and(|q| {
            q.split('&')
                .filter_map(|kv| kv.strip_prefix("token="))
                .any(|t| ok(Some(&format!("Bearer {t}"))))
        });
        if !(ok(header) || in_query) {
            return (StatusCode::UNAUTHORIZED, "this server needs a token\n").into_response();
        }
    }
    next.run(req).await
}

fn spawn_server(what: &'static str, l: TcpListener, app: Router, token: CancellationToken) {
    let addr = l.local_addr().ok();
    tracing::info!(?addr, "{what} listening");
    tokio::spawn(async move {
        let r = axum::serve(l, app)
            .with_graceful_shutdown(token.cancelled_owned())
            .await;
        if let Err(e) = r {
            tracing::warn!(error = %e, "{what} server failed");
        }
    });
}

#[derive(Clone)]
struct DashState {
    registry: Arc<dyn Observatory>,
    metrics: Option<PrometheusHandle>,
    token: CancellationToken,
}

async fn metrics(State(s): State<DashState>) -> Response {
    match &s.metrics {
        Some(h) => (
            [(
                header::CONTENT_TYPE,
                "text/plain; version=0.0.4; charset=utf-8",
            )],
            h.render(),
        )
            .into_response(),
        None => (StatusCode::NOT_FOUND, "metrics are off\n").into_response(),
    }
}

#[derive(Deserialize)]
struct Which {
    session: Option<String>,
}

fn session_list(reg: &dyn Observatory) -> Vec<serde_json::Value> {
    reg.sessions()
        .iter()
        .map(|s| serde_json::to_value(s).unwrap_or_default())
        .collect()
}

async fn sessions(State(s): State<DashState>) -> Json<serde_json::Value> {
    Json(json!({ "sessions": session_list(s.registry.as_ref()) }))
}

fn snapshot(s: &DashState, session: Option<&str>) -> serde_json::Value {
    let hub = s.registry.hub();
    let list = session_list(s.registry.as_ref());
    // default: the first session that has ticked
    let chosen = session
        .map(str::to_string)
        .or_else(|| hub.sessions().into_iter().next());
    let track = chosen.as_deref().and_then(|id| hub.track(id));
    json!({
        "totals": hub.totals(),
        "sessions": list,
        "session": chosen,
        "track": track,
    })
}

async fn snapshot_now(
    State(s): State<DashState>,
    Query(w): Query<Which>,
) -> Json<serde_json::Value> {
    Json(snapshot(&s, w.session.as_deref()))
}

async fn events(State(s): State<DashState>, Query(w): Query<Which>) -> impl IntoResponse {
    let (tx, rx) = tokio::sync::mpsc::channel::<Result<Event, Infallible>>(4);
    let token = s.token.clone();
    tokio::spawn(async move {
        let mut every = tokio::time::interval(Duration::from_millis(500));
        loop {
            tokio::select! {
                _ = every.tick() => {}
                _ = token.cancelled() => break,
            }
            let data = snapshot(&s, w.session.as_deref()).to_string();
            let ev = Event::default().event("snapshot").data(data);
            if tx.send(Ok(ev)).await.is_err() {
                break; // the page went away
            }
        }
    });
    Sse::new(ReceiverStream::new(rx)).keep_alive(KeepAlive::default())
}

async fn field(State(s): State<DashState>, Query(w): Query<Which>) -> Response {
    let hub = s.registry.hub();
    let Some(id) = w.session.or_else(|| hub.sessions().into_iter().next()) else {
        return (StatusCode::NOT_FOUND, "no session has ticked yet\n").into_response();
    };
    let Some(track) = hub.track(&id) else {
        return (StatusCode::NOT_FOUND, "the session has not ticked yet\n").into_response();
    };
    let Some(state) = track.path.back().cloned() else {
        return (StatusCode::NOT_FOUND, "no state yet\n").into_response();
    };
    match s.registry.field(&id, state, track.target.clone()).await {
        Ok(f) => Json(json!({
            "session": id,
            "cells": f.map.cells,
            "activity": f.map.activity,
            "active": f.map.active,
            "lower": f.lower,
            "upper": f.upper,
            "path": track.path,
            "target": track.target,
        }))
        .into_response(),
        Err(e) => (StatusCode::CONFLICT, format!("{e}\n")).into_response(),
    }
}
