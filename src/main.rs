//! The `neuropilot` command line: thin dispatch to the library (see [`cli`]).

mod cli;

use clap::Parser;

fn main() -> anyhow::Result<()> {
    cli::Cli::parse().run()
}
