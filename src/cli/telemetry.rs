//! Telemetry flags shared by `serve` and `watch`.

use std::net::SocketAddr;
use std::path::PathBuf;

/// Telemetry flags; each overrides the `[telemetry]` table of `--config`.
#[derive(clap::Args, Debug, Default)]
pub struct TelemetryArgs {
    /// Log line format on stderr (`RUST_LOG` filters, default `info`).
    #[arg(long, value_enum)]
    log_format: Option<neuropilot::telemetry::LogFormat>,
    /// Write a Chrome/Perfetto trace of every tick to FILE (open it in ui.perfetto.dev).
    #[arg(long, value_name = "FILE")]
    trace_file: Option<PathBuf>,
    /// Serve Prometheus metrics at http://ADDR/metrics.
    #[arg(long, value_name = "ADDR")]
    metrics: Option<SocketAddr>,
    /// Serve the live dashboard at http://ADDR/.
    #[arg(long, value_name = "ADDR")]
    dashboard: Option<SocketAddr>,
    /// Export spans by OTLP/gRPC to URL (build with `--features otel`).
    #[arg(long, value_name = "URL")]
    otlp_endpoint: Option<String>,
    /// tokio-console instrumentation (build with `--features console`).
    #[arg(long)]
    console: bool,
}

impl TelemetryArgs {
    /// Applies the flags given over `t`.
    pub fn apply(self, t: &mut neuropilot::telemetry::TelemetryConfig) {
        if let Some(f) = self.log_format {
            t.log_format = f;
        }
        if self.trace_file.is_some() {
            t.trace_file = self.trace_file;
        }
        if self.metrics.is_some() {
            t.metrics = self.metrics;
        }
        if self.dashboard.is_some() {
            t.dashboard = self.dashboard;
        }
        if self.otlp_endpoint.is_some() {
            t.otlp_endpoint = self.otlp_endpoint;
        }
        t.console |= self.console;
    }
}
