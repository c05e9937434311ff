//! `neuropilot bench shm` (coming).

/// Arguments of `neuropilot bench shm`.
#[derive(Debug, Clone, clap::Args)]
pub struct BenchArgs {}

/// Runs the bench.
pub fn main(_args: &BenchArgs) -> anyhow::Result<()> {
    Ok(())
}
