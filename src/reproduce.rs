//! The experiments of Sec. 4, figure by figure.

use crate::model::ModelError;
use std::path::Path;

/// Sizes and seeds of a reproduction run.
#[derive(Debug, Clone)]
pub struct ReproduceConfig {
    /// Seed.
    pub seed: u64,
}

impl ReproduceConfig {
    /// The full run.
    pub fn full(seed: u64) -> Self {
        ReproduceConfig { seed }
    }
    /// A quick run.
    pub fn quick(seed: u64) -> Self {
        ReproduceConfig { seed }
    }
}

/// Runs the experiments into `out`.
pub fn run(_out: &Path, _cfg: &ReproduceConfig, _progress: bool) -> Result<serde_json::Value, ModelError> {
    Err(ModelError::invalid("reproduce", "not written yet"))
}
