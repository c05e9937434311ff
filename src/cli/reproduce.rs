//! `neuropilot reproduce`: the experiments of Sec. 4, figure by figure.

use anyhow::{anyhow, Result};
use neuropilot::apps::reproduce::{run as reproduce, ReproduceConfig};
use std::path::PathBuf;

/// Arguments of `neuropilot reproduce`.
#[derive(clap::Args)]
pub struct Args {
    /// Output directory.
    #[arg(long, default_value = "neuropilot-reproduce")]
    out: PathBuf,
    /// Smaller, faster runs (for tests); the figures keep their shape but are noisier.
    #[arg(long)]
    quick: bool,
    /// Seed of every random choice.
    #[arg(long, default_value_t = 1)]
    seed: u64,
}

/// Runs the experiments and prints summary.json.
pub fn run(a: Args) -> Result<()> {
    let cfg = if a.quick {
        ReproduceConfig::quick(a.seed)
    } else {
        ReproduceConfig::full(a.seed)
    };
    let summary = reproduce(&a.out, &cfg, true)
        .map_err(|e| anyhow!(e).context(format!("reproducing into {}", a.out.display())))?;
    println!("{}", serde_json::to_string_pretty(&summary)?);
    Ok(())
}
