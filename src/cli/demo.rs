//! `neuropilot demo`: the plant process driven over shared memory by the in-process service.

use anyhow::{bail, Result};
use neuropilot::apps::demo::{run as run_demo, DemoOptions};
use std::path::PathBuf;

/// Arguments of `neuropilot demo`.
#[derive(Debug, Clone, clap::Args)]
pub struct Args {
    /// Output directory.
    #[arg(long, default_value = "neuropilot-demo")]
    pub out: PathBuf,
    /// Neurons per axis.
    #[arg(long, default_value_t = 32)]
    pub cells: usize,
    /// Integration step of the plant process (simulated seconds).
    #[arg(long, default_value_t = 0.005)]
    pub dt: f64,
    /// Step budget.
    #[arg(long, default_value_t = 20_000)]
    pub max_steps: u64,
    /// No progress bar.
    #[arg(long)]
    pub quiet: bool,
    /// Instead, serve the live dashboard at http://ADDR/ and drive the plant through the
    /// in-process service until Ctrl-C (the same as `neuropilot watch --dashboard ADDR`).
    #[arg(long, value_name = "ADDR")]
    pub dashboard: Option<std::net::SocketAddr>,
}

/// Runs the demo (or, with `--dashboard`, the live dashboard's watch demo).
pub fn run(args: &Args) -> Result<()> {
    if let Some(addr) = args.dashboard {
        return super::watch::run_watch(32, 10, |t| t.dashboard = Some(addr));
    }
    let opts = DemoOptions {
        out: args.out.clone(),
        cells: args.cells,
        dt: args.dt,
        max_steps: args.max_steps,
        quiet: args.quiet,
    };
    let s = run_demo(&opts)?;
    println!(
        "{}: {} steps, {:.2} s simulated in {:.2} s, path {:.3} (straight line {:.3}), \
         layers {:.0}/{:.0}/{:.0} µs per tick (discretizing/interneuron/control), \
         shm round trip p50 {:.1} µs (gRPC client -> in-process service -> shared memory)",
        s["outcome"].as_str().unwrap_or(""),
        s["steps"],
        s["simulated_seconds"].as_f64().unwrap_or(0.0),
        s["wall_seconds"].as_f64().unwrap_or(0.0),
        s["path_length"].as_f64().unwrap_or(0.0),
        s["straight_line"].as_f64().unwrap_or(0.0),
        s["mean_layer_us"]["discretizing"].as_f64().unwrap_or(0.0),
        s["mean_layer_us"]["interneuron"].as_f64().unwrap_or(0.0),
        s["mean_layer_us"]["control"].as_f64().unwrap_or(0.0),
        s["shm_round_trip"]["p50_us"].as_f64().unwrap_or(0.0),
    );
    println!("wrote {}", opts.out.display());
    if s["reached"] != true {
        bail!("the target was not reached: {}", s["outcome"]);
    }
    Ok(())
}
