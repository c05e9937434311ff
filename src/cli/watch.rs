//! `neuropilot watch`: the live dashboard with a built-in client driving the rotation plant.

use super::telemetry::TelemetryArgs;
use anyhow::{anyhow, Context, Result};
use neuropilot::apps::watch::{run as watch, DemoConfig};
use neuropilot::telemetry::TelemetryConfig;

/// Arguments of `neuropilot watch`.
#[derive(clap::Args)]
pub struct Args {
    /// Lattice cells per axis.
    #[arg(long, default_value_t = 32)]
    cells: u32,
    /// Milliseconds between ticks.
    #[arg(long, default_value_t = 10)]
    pace_ms: u64,
    #[command(flatten)]
    telemetry: TelemetryArgs,
}

/// Runs until Ctrl-C.
pub fn run(a: Args) -> Result<()> {
    run_watch(a.cells, a.pace_ms, |t| a.telemetry.apply(t))
}

/// The watch demo on `cells`² with ticks `pace_ms` apart, telemetry set by `telemetry`.
pub fn run_watch(
    cells: u32,
    pace_ms: u64,
    telemetry: impl FnOnce(&mut TelemetryConfig),
) -> Result<()> {
    let mut cfg = DemoConfig {
        cells,
        pace: std::time::Duration::from_millis(pace_ms),
        ..Default::default()
    };
    telemetry(&mut cfg.telemetry);
    super::block_on(async move {
        let _guard = neuropilot::telemetry::init(&cfg.telemetry).context("starting telemetry")?;
        watch(cfg, super::shutdown_signal())
            .await
            .map_err(|e| anyhow!(e))
            .context("running the demo")
    })?
}
