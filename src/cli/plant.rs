//! `neuropilot plant`: a plant simulator process over shared memory, until stopped.

use anyhow::Result;
use neuropilot::shm::plant::{parse_vector, run_plant, PlantConfig, PlantModel};
use neuropilot::shm::ShmError;
use std::time::Duration;

/// Arguments of `neuropilot plant`.
#[derive(Debug, Clone, clap::Args)]
pub struct Args {
    /// The plant's name: its services are `neuropilot/NAME/*`.
    #[arg(long)]
    pub name: String,
    /// The plant model.
    #[arg(long, value_enum, default_value_t = ModelArg::Rotation)]
    pub model: ModelArg,
    /// α_max of the rotation plant (radians).
    #[arg(long, default_value_t = std::f64::consts::FRAC_PI_2)]
    pub alpha_max: f64,
    /// Initial state, comma-separated.
    #[arg(long, allow_hyphen_values = true)]
    pub start: String,
    /// Integration step, simulated seconds.
    #[arg(long, default_value_t = 0.005)]
    pub dt: f64,
    /// Real-time steps per second (default: lock-step, one step per control received).
    #[arg(long)]
    pub rate: Option<f64>,
    /// Seconds without a control after which the plant holds still (zero control).
    #[arg(long, default_value_t = 0.25)]
    pub controller_timeout: f64,
    /// Seconds between heartbeats while nothing else is published.
    #[arg(long, default_value_t = 0.01)]
    pub heartbeat: f64,
    /// Exit after this many integration steps.
    #[arg(long)]
    pub max_steps: Option<u64>,
    /// Exit when the controller says the target is reached.
    #[arg(long)]
    pub exit_when_reached: bool,
    /// Record the round trip of every step and include it in the JSON report.
    #[arg(long)]
    pub record_latency: bool,
    /// Lock-step: microseconds to poll for the control before sleeping (hides the wake-up
    /// latency of a sleeping process; CPU is spent only while a controller answers).
    #[arg(long, default_value_t = 500)]
    pub spin_us: u64,
}

/// `--model` values.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum ModelArg {
    /// The paper's linear plant f0.
    Linear,
    /// The paper's rotation plant (Eq. 17).
    Rotation,
}

impl Args {
    /// The configuration these arguments describe.
    pub fn config(&self) -> Result<PlantConfig, ShmError> {
        let model = match self.model {
            ModelArg::Linear => PlantModel::Linear,
            ModelArg::Rotation => PlantModel::Rotation {
                alpha_max: self.alpha_max,
            },
        };
        let secs = |what: &str, s: f64| {
            if s.is_finite() && s > 0.0 && s < 1e6 {
                Ok(Duration::from_secs_f64(s))
            } else {
                Err(ShmError::Invalid {
                    what: what.into(),
                    reason: format!("{s} is not a positive number of seconds"),
                })
            }
        };
        let mut cfg = PlantConfig::new(
            &self.name,
            model,
            parse_vector("start", &self.start)?,
            self.dt,
        );
        cfg.rate = self.rate;
        cfg.controller_timeout = secs("controller timeout", self.controller_timeout)?;
        cfg.heartbeat = secs("heartbeat", self.heartbeat)?;
        cfg.max_steps = self.max_steps;
        cfg.exit_when_reached = self.exit_when_reached;
        cfg.record_latency = self.record_latency;
        cfg.spin = Duration::from_micros(self.spin_us);
        Ok(cfg)
    }
}

/// Runs the process and prints its report as JSON on exit.
pub fn run(args: &Args) -> Result<()> {
    let cfg = args.config()?;
    let report = run_plant(&cfg)?;
    // the parent may have closed our stdout (it killed us, or stopped reading): not an error
    use std::io::Write as _;
    let _ = writeln!(std::io::stdout(), "{}", serde_json::to_string(&report)?);
    Ok(())
}
