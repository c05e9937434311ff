//! Observability: spans per layer per tick, structured logs, a Chrome/Perfetto trace
//! file, a Prometheus endpoint, a live dashboard page, and (behind cargo features) OTLP export
//! and tokio-console.
//!
//! ## Spans
//!
//! Every tick produces, with stable names (targets under `neuropilot::`):
//!
//! ```text
//! session{session}                                   INFO, one per session (the trace's track)
//! └─ grpc{session, seq, rpc}                         TRACE, one per StreamControl/Drive tick
//!    ├─ discretizing{session, seq, solver, iterations, residual, blob}
//!    ├─ interneuron{session, seq, units}
//!    └─ control{session, seq, distance}
//! ```
//!
//! Per-tick events are at TRACE; session and stream lifecycle at INFO. `RUST_LOG` filters the
//! log output (an `EnvFilter`, default `info`); the trace file has its own filter
//! ([`TelemetryConfig::trace_filter`], default `neuropilot=trace`) so that it records every tick
//! without making the logs verbose.
//!
//! ## Exporters
//!
//! All are off by default and switched on by [`TelemetryConfig`] (the `[telemetry]` table of the
//! service's TOML file, or the `serve` flags):
//!
//! - [`chrome`]: `--trace-file FILE`, Chrome trace-event JSON for ui.perfetto.dev;
//! - [`metrics`]: `--metrics ADDR`, Prometheus text at `/metrics`;
//! - [`dashboard`]: `--dashboard ADDR`, a self-contained live page (server-sent events);
//! - `otel` feature: `--otlp-endpoint URL`, OTLP/gRPC span export;
//! - `console` feature: `--console`, tokio-console instrumentation.

pub mod chrome;
pub mod dashboard;
pub mod hub;
pub mod metrics;

pub use hub::Hub;

use serde::{Deserialize, Serialize};
use std::net::SocketAddr;
use std::path::PathBuf;
use tracing_subscriber::layer::SubscriberExt;
use tracing_subscriber::util::SubscriberInitExt;
use tracing_subscriber::{EnvFilter, Layer};

/// How log lines are written to stderr.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize, Serialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum LogFormat {
    /// Human-readable lines.
    #[default]
    Text,
    /// One JSON object per line (fields, span context).
    Json,
}

/// The `[telemetry]` table: which exporters run. Everything is off by default.
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(default, deny_unknown_fields)]
pub struct TelemetryConfig {
    /// Log line format.
    pub log_format: LogFormat,
    /// Write a Chrome/Perfetto trace of every tick to this file.
    pub trace_file: Option<PathBuf>,
    /// Which spans and events the trace file records (an `EnvFilter` directive).
    pub trace_filter: String,
    /// Serve Prometheus text at `http://ADDR/metrics`.
    pub metrics: Option<SocketAddr>,
    /// Serve the live dashboard at `http://ADDR/`.
    pub dashboard: Option<SocketAddr>,
    /// Ticks of path kept per session for the dashboard.
    pub dashboard_path_points: usize,
    /// OTLP/gRPC endpoint for span export (cargo feature `otel`), e.g. `http://127.0.0.1:4317`.
    pub otlp_endpoint: Option<String>,
    /// tokio-console instrumentation (cargo feature `console`; the console connects to 127.0.0.1:6669).
    pub console: bool,
}

impl Default for TelemetryConfig {
    fn default() -> Self {
        TelemetryConfig {
            log_format: LogFormat::Text,
            trace_file: None,
            trace_filter: "neuropilot=trace".into(),
            metrics: None,
            dashboard: None,
            dashboard_path_points: 2000,
            otlp_endpoint: None,
            console: false,
        }
    }
}

/// Keeps the exporters that need flushing alive; drop it (after the server stopped) to finish
/// the trace file and flush the OTLP exporter.
#[must_use = "dropping the guard finishes the trace file"]
#[derive(Default)]
pub struct TelemetryGuard {
    chrome: Option<chrome::ChromeGuard>,
    #[cfg(feature = "otel")]
    otel: Option<opentelemetry_sdk::trace::SdkTracerProvider>,
}

impl TelemetryGuard {
    /// The trace file's guard, when a trace file is written.
    pub fn chrome(&self) -> Option<&chrome::ChromeGuard> {
        self.chrome.as_ref()
    }
}

impl Drop for TelemetryGuard {
    fn drop(&mut self) {
        #[cfg(feature = "otel")]
        if let Some(p) = self.otel.take() {
            let _ = p.shutdown();
        }
    }
}

/// Why telemetry could not start.
#[derive(Debug, thiserror::Error)]
pub enum TelemetryError {
    /// A filter directive did not parse.
    #[error("filter: {0}")]
    Filter(String),
    /// The trace file could not be created.
    #[error("trace file {path}: {source}")]
    TraceFile {
        /// The file.
        path: PathBuf,
        /// Why.
        source: std::io::Error,
    },
    /// A global subscriber or recorder was already installed.
    #[error("already installed: {0}")]
    AlreadyInstalled(String),
    /// An exporter asked for is not compiled in or failed to start.
    #[error("{0}")]
    Exporter(String),
}

/// Installs the process-wide `tracing` subscriber described by `cfg`: the log layer (`RUST_LOG`,
/// default `info`, text or JSON on stderr), and when configured the trace file, OTLP export and
/// tokio-console. Metrics and the dashboard are started by the server itself
/// ([`crate::grpc::serve_with`]) since they need its registry.
///
/// Must be called once, from inside a tokio runtime when `otlp_endpoint` or `console` is set.
pub fn init(cfg: &TelemetryConfig) -> Result<TelemetryGuard, TelemetryError> {
    let env = EnvFilter::try_from_default_env().unwrap_or_else(|_| EnvFilter::new("info"));
    // colour codes only for a terminal, never into a file or a pipe
    let ansi = std::io::IsTerminal::is_terminal(&std::io::stderr());
    let fmt = match cfg.log_format {
        LogFormat::Text => tracing_subscriber::fmt::layer()
            .with_ansi(ansi)
            .with_writer(std::io::stderr)
            .with_filter(env)
            .boxed(),
        LogFormat::Json => tracing_subscriber::fmt::layer()
            .json()
            .with_current_span(true)
            .with_span_list(false)
            .with_writer(std::io::stderr)
            .with_filter(env)
            .boxed(),
    };
    let mut layers: Vec<Box<dyn Layer<tracing_subscriber::Registry> + Send + Sync>> = vec![fmt];
    let mut guard = TelemetryGuard::default();
    if let Some(path) = &cfg.trace_file {
        let (layer, g) = chrome::layer(path, &cfg.trace_filter)?;
        layers.push(layer);
        guard.chrome = Some(g);
    }
    if let Some(endpoint) = &cfg.otlp_endpoint {
        #[cfg(feature = "otel")]
        {
            let (layer, provider) = otel_layer(endpoint)?;
            layers.push(layer);
            guard.otel = Some(provider);
        }
        #[cfg(not(feature = "otel"))]
        return Err(TelemetryError::Exporter(format!(
            "OTLP export to {endpoint} needs a build with `--features otel`"
        )));
    }
    if cfg.console {
        #[cfg(feature = "console")]
        layers.push(console_subscriber::spawn().boxed());
        #[cfg(not(feature = "console"))]
        return Err(TelemetryError::Exporter(
            "tokio-console needs a build with `--features console` (and RUSTFLAGS=\"--cfg tokio_unstable\")"
                .into(),
        ));
    }
    tracing_subscriber::registry()
        .with(layers)
        .try_init()
        .map_err(|e| TelemetryError::AlreadyInstalled(e.to_string()))?;
    Ok(guard)
}

#[cfg(feature = "otel")]
fn otel_layer(
    endpoint: &str,
) -> Result<
    (
        Box<dyn Layer<tracing_subscriber::Registry> + Send + Sync>,
        opentelemetry_sdk::trace::SdkTracerProvider,
    ),
    TelemetryError,
> {
    use opentelemetry::trace::TracerProvider as _;
    use opentelemetry_otlp::WithExportConfig;
    let exporter = opentelemetry_otlp::SpanExporter::builder()
        .with_tonic()
        .with_endpoint(endpoint)
        .build()
        .map_err(|e| TelemetryError::Exporter(format!("OTLP exporter: {e}")))?;
    let provider = opentelemetry_sdk::trace::SdkTracerProvider::builder()
        .with_batch_exporter(exporter)
        .with_resource(
            opentelemetry_sdk::Resource::builder()
                .with_service_name("neuropilot")
                .build(),
        )
        .build();
    let tracer = provider.tracer("neuropilot");
    let filter = EnvFilter::new("neuropilot=trace");
    let layer = tracing_opentelemetry::layer()
        .with_tracer(tracer)
        .with_filter(filter)
        .boxed();
    Ok((layer, provider))
}
