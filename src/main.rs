//! The `neuropilot` command line: thin dispatch to the library.

use anyhow::Result;
use clap::{Parser, Subcommand};
use std::path::PathBuf;

#[derive(Parser)]
#[command(name = "neuropilot", version, about = "Neural motion control and path planning (Szepesvári & Lőrincz 1998)")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Run the experiments of Sec. 4 and write fig2..fig9 (CSV + PNG) and summary.json.
    Reproduce {
        /// Output directory.
        #[arg(long, default_value = "neuropilot-reproduce")]
        out: PathBuf,
        /// Smaller, faster runs (for tests); the figures keep their shape but are noisier.
        #[arg(long)]
        quick: bool,
        /// Seed of every random choice.
        #[arg(long, default_value_t = 1)]
        seed: u64,
    },
    /// Drive the paper's rotation plant, simulated in a separate process, over shared memory
    /// around an obstacle; writes trajectory.csv, demo.png and summary.json.
    Demo(neuropilot::demo::DemoArgs),
    /// Run a plant simulator process over shared memory (iceoryx2) until stopped.
    Plant(neuropilot::shm::plant_process::PlantArgs),
    /// Benchmarks, printing JSON.
    Bench {
        #[command(subcommand)]
        what: BenchWhat,
    },
}

#[derive(Subcommand)]
enum BenchWhat {
    /// Plant in the loop over shared memory: bridge round trip next to a raw iceoryx2 ping-pong.
    Shm(neuropilot::shm::bench::BenchArgs),
}

fn main() -> Result<()> {
    let cli = Cli::parse();
    match cli.command {
        Command::Reproduce { out, quick, seed } => {
            let cfg = if quick {
                neuropilot::reproduce::ReproduceConfig::quick(seed)
            } else {
                neuropilot::reproduce::ReproduceConfig::full(seed)
            };
            let summary = neuropilot::reproduce::run(&out, &cfg, true)
                .map_err(|e| anyhow::anyhow!(e))
                .map_err(|e| e.context(format!("reproducing into {}", out.display())))?;
            println!("{}", serde_json::to_string_pretty(&summary)?);
            Ok(())
        }
        Command::Demo(args) => neuropilot::demo::main(&args),
        Command::Plant(args) => neuropilot::shm::plant_process::main(&args),
        Command::Bench {
            what: BenchWhat::Shm(args),
        } => neuropilot::shm::bench::main(&args),
    }
}
