//! Learned command connections for `CommandSource::LEARNED` sessions.
//!
//! A [`WeightsStore`] resolves `ControllerSpec.weights` (a name) to command connections that fit
//! the session's lattice and plant: [`crate::formats::weights::WeightsDir`] serves the safetensors files of
//! `neuropilot serve --weights DIR`, [`MemoryWeights`] holds tables in memory (tests, embedders),
//! and without either the server runs with [`NoWeights`] (every LEARNED session fails with
//! FAILED_PRECONDITION).
//!
//! A session holds its command connections in a [`CommandCell`](crate::layers::commands::CommandCell);
//! a store's [`WeightsStore::follow`] slot lets a session follow a name, so that a publish by one
//! learner reaches every session using it at its next tick.

use super::error::ServiceError;
use crate::formats::weights::SessionSpec;
use crate::layers::commands::SharedCommands;
use crate::model::control::{CommandConnections, CommandTable};
use crate::model::grid::Discretization;
use dashmap::DashMap;
use std::sync::Arc;

/// Resolves learned weights by name.
pub trait WeightsStore: Send + Sync {
    /// The command connections called `name` for a session of shape `need`: its lattice and
    /// control neurons, and its receptive field when `need` gives one and the store records the
    /// one the weights were learned with (weights files do). Fails with
    /// [`ServiceError::NoWeights`] (FAILED_PRECONDITION) when there are none or they do not fit.
    fn load(
        &self,
        name: &str,
        need: &SessionSpec,
    ) -> Result<Arc<dyn CommandConnections>, ServiceError>;

    /// Where later publishes of `name` appear, for sessions that follow it.
    fn follow(&self, _name: &str) -> Option<Arc<dyn SharedCommands>> {
        None
    }

    /// True when [`WeightsStore::publish`] can save weights.
    fn can_publish(&self) -> bool {
        false
    }

    /// Saves `weights` under `name` (atomically) and publishes them to the sessions following
    /// the name; returns the new version.
    fn publish(
        &self,
        name: &str,
        _weights: crate::formats::weights::Weights,
    ) -> Result<u64, ServiceError> {
        Err(ServiceError::NoWeights(format!(
            "cannot save weights {name:?}: this server keeps no weights directory \
             (start it with `neuropilot serve --weights DIR`)"
        )))
    }
}

/// No learned weights at all.
#[derive(Debug, Clone, Copy, Default)]
pub struct NoWeights;

impl WeightsStore for NoWeights {
    fn load(
        &self,
        name: &str,
        _: &SessionSpec,
    ) -> Result<Arc<dyn CommandConnections>, ServiceError> {
        Err(ServiceError::NoWeights(format!(
            "LEARNED commands need learned weights, but this server has no weights store (asked for {name:?})"
        )))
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

    /// The names of the tables held, sorted.
    pub fn names(&self) -> Vec<String> {
        let mut known: Vec<String> = self.tables.iter().map(|e| e.key().clone()).collect();
        known.sort();
        known
    }
}

impl WeightsStore for MemoryWeights {
    fn load(
        &self,
        name: &str,
        need: &SessionSpec,
    ) -> Result<Arc<dyn CommandConnections>, ServiceError> {
        let Some(t) = self.tables.get(name).map(|t| t.clone()) else {
            return Err(ServiceError::NoWeights(format!(
                "no learned weights called {name:?} (known: {:?})",
                self.names()
            )));
        };
        let ids = need
            .lattice
            .lattice()
            .map_err(|e| ServiceError::NoWeights(format!("weights {name:?}: {e}")))?
            .connection_ids();
        if t.controls() != need.controls || t.ids() != ids {
            return Err(ServiceError::NoWeights(format!(
                "weights {name:?} have {} connections x {} controls; this session needs {ids} x {}",
                t.ids(),
                t.controls(),
                need.controls
            )));
        }
        Ok(t)
    }

    fn can_publish(&self) -> bool {
        true
    }

    fn publish(
        &self,
        name: &str,
        weights: crate::formats::weights::Weights,
    ) -> Result<u64, ServiceError> {
        self.tables.insert(name.to_string(), weights.commands);
        Ok(1)
    }
}

/// The weights files of a directory (`neuropilot serve --weights DIR`): names are file stems; a
/// file's header is checked against the session's shape; every error of loading or checking
/// becomes FAILED_PRECONDITION with the weights module's message (checksum, mismatched field,
/// unknown name), but a file over the size limit RESOURCE_EXHAUSTED.
impl WeightsStore for crate::formats::weights::WeightsDir {
    fn load(
        &self,
        name: &str,
        need: &SessionSpec,
    ) -> Result<Arc<dyn CommandConnections>, ServiceError> {
        self.commands(name, need)
            .map(|t| t as Arc<dyn CommandConnections>)
            .map_err(|e| match e {
                crate::formats::weights::WeightsError::TooLarge { .. } => {
                    ServiceError::Limit(e.to_string())
                }
                e => ServiceError::NoWeights(e.to_string()),
            })
    }

    fn can_publish(&self) -> bool {
        true
    }

    fn follow(&self, name: &str) -> Option<Arc<dyn SharedCommands>> {
        self.slot(name).ok().map(|s| s as Arc<dyn SharedCommands>)
    }

    fn publish(
        &self,
        name: &str,
        weights: crate::formats::weights::Weights,
    ) -> Result<u64, ServiceError> {
        crate::formats::weights::WeightsDir::publish(self, name, weights).map_err(|e| match e {
            crate::formats::weights::WeightsError::TooLarge { .. } => {
                ServiceError::Limit(format!("saving weights {name:?}: {e}"))
            }
            e => ServiceError::NoWeights(format!("saving weights {name:?}: {e}")),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::formats::weights::{LatticeSpec, Weights, WeightsMeta};
    use crate::model::grid::Lattice;

    fn need(controls: usize) -> SessionSpec {
        let lattice = Lattice::new(&[0.0, 0.0], &[1.0, 1.0], &[4, 4], false).unwrap();
        SessionSpec {
            lattice: LatticeSpec::of(&lattice),
            controls,
            receptive_field: None,
        }
    }

    /// Weights of zeros for `need`: 16 neurons, 4 neighbour ids each.
    fn zeros(need: &SessionSpec) -> Weights {
        Weights {
            meta: WeightsMeta {
                lattice: need.lattice.clone(),
                rf_width: 1.0,
                rf_cutoff: 3.0,
                controls: need.controls,
                plant: "test".into(),
                samples: 0,
                rule: "hebbian".into(),
                schedule: "{}".into(),
                seed: 0,
                created_unix: 0,
            },
            commands: Arc::new(CommandTable::zeros(16 * 4, need.controls)),
            mass: None,
        }
    }

    #[test]
    fn without_a_store_nothing_loads_or_saves() {
        let s = NoWeights;
        assert!(!s.can_publish());
        let e = s.publish("w", zeros(&need(2))).unwrap_err();
        assert!(e.to_string().contains("--weights DIR"), "{e}");
        let e = s.load("w", &need(2)).err().unwrap();
        assert!(e.to_string().contains("\"w\""), "{e}");
        assert!(s.follow("w").is_none());
    }

    #[test]
    fn memory_weights_publish_what_later_sessions_load() {
        let s = MemoryWeights::new();
        assert!(s.can_publish());
        assert!(s.load("w", &need(2)).is_err());
        assert_eq!(s.publish("w", zeros(&need(2))).unwrap(), 1);
        let t = s.load("w", &need(2)).unwrap();
        assert_eq!(t.controls(), 2);
        s.insert("a", CommandTable::zeros(16 * 4, 2));
        assert_eq!(s.names(), ["a", "w"]);
        let e = s.load("b", &need(2)).err().unwrap();
        assert!(e.to_string().contains(r#"(known: ["a", "w"])"#), "{e}");
        // the table fits the lattice but not a plant of three controls
        let e = s.load("w", &need(3)).err().unwrap();
        assert!(e.to_string().contains("needs 64 x 3"), "{e}");
    }
}
