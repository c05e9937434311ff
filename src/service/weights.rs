//! Learned command connections for `CommandSource::LEARNED` sessions.
//!
//! A [`WeightsStore`] resolves `ControllerSpec.weights` (a name) to command connections that fit
//! the session's lattice and plant. Files of learned weights come with a later issue; until then
//! the server runs with [`NoWeights`] (every LEARNED session fails with FAILED_PRECONDITION) and
//! tests or embedders can register tables in a [`MemoryWeights`].

use super::status::ServiceError;
use crate::model::control::{CommandConnections, CommandTable};
use crate::model::grid::Discretization;
use dashmap::DashMap;
use std::sync::Arc;

/// Resolves learned weights by name.
pub trait WeightsStore: Send + Sync {
    /// The command connections called `name` for a lattice `disc` and `controls` control neurons.
    /// Fails with [`ServiceError::NoWeights`] (FAILED_PRECONDITION) when there are none or they
    /// do not fit.
    fn load(
        &self,
        name: &str,
        disc: &dyn Discretization,
        controls: usize,
    ) -> Result<Arc<dyn CommandConnections>, ServiceError>;

    /// The names this store knows (for messages and listings).
    fn names(&self) -> Vec<String>;
}

/// No learned weights at all.
#[derive(Debug, Clone, Copy, Default)]
pub struct NoWeights;

impl WeightsStore for NoWeights {
    fn load(
        &self,
        name: &str,
        _disc: &dyn Discretization,
        _controls: usize,
    ) -> Result<Arc<dyn CommandConnections>, ServiceError> {
        Err(ServiceError::NoWeights(format!(
            "LEARNED commands need learned weights, but this server has no weights store (asked for {name:?})"
        )))
    }

    fn names(&self) -> Vec<String> {
        vec![]
    }
}

/// Learned weights held in memory, registered by name.
#[derive(Default)]
pub struct MemoryWeights {
    tables: DashMap<String, Arc<CommandTable>>,
}

impl MemoryWeights {
    /// An empty store.
    pub fn new() -> Self {
        Self::default()
    }

    /// Registers (or replaces) a table under `name`.
    pub fn insert(&self, name: impl Into<String>, table: CommandTable) {
        self.tables.insert(name.into(), Arc::new(table));
    }
}

impl WeightsStore for MemoryWeights {
    fn load(
        &self,
        name: &str,
        disc: &dyn Discretization,
        controls: usize,
    ) -> Result<Arc<dyn CommandConnections>, ServiceError> {
        if name.is_empty() {
            return Err(ServiceError::NoWeights(
                "LEARNED commands need ControllerSpec.weights to name the learned weights".into(),
            ));
        }
        let Some(t) = self.tables.get(name).map(|t| t.clone()) else {
            let mut known = self.names();
            known.sort();
            return Err(ServiceError::NoWeights(format!(
                "no learned weights called {name:?} (known: {known:?})"
            )));
        };
        if t.controls() != controls || t.ids() != disc.connection_ids() {
            return Err(ServiceError::NoWeights(format!(
                "weights {name:?} have {} connections x {} controls; this session needs {} x {controls}",
                t.ids(),
                t.controls(),
                disc.connection_ids()
            )));
        }
        Ok(t)
    }

    fn names(&self) -> Vec<String> {
        self.tables.iter().map(|e| e.key().clone()).collect()
    }
}
