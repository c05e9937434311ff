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

    /// Whether a save under `name` may go ahead under `rules`, asked before a Learn starts:
    /// [`ServiceError::AlreadyExists`] when the name holds weights and the rules do not
    /// overwrite, [`ServiceError::Limit`] when it is a new name past `rules.max_names`.
    fn check_save(&self, _name: &str, _rules: SaveRules) -> Result<(), ServiceError> {
        Ok(())
    }

    /// Saves `weights` under `name` (atomically) and publishes them to the sessions following
    /// the name, under `rules` (checked again as the save happens); returns the new version.
    fn publish(
        &self,
        name: &str,
        _weights: crate::formats::weights::Weights,
        _rules: SaveRules,
    ) -> Result<u64, ServiceError> {
        Err(ServiceError::NoWeights(format!(
            "cannot save weights {name:?}: this server keeps no weights directory \
             (start it with `neuropilot serve --weights DIR`)"
        )))
    }
}

/// What a save may do to the names a store holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SaveRules {
    /// Replace weights already saved under the name.
    pub overwrite: bool,
    /// Names the store may hold at most (`limits.max_weights_names`).
    pub max_names: usize,
}

impl SaveRules {
    /// Replace anything, no bound on names (the command-line tools').
    pub const ANY: SaveRules = SaveRules {
        overwrite: true,
        max_names: usize::MAX,
    };
}

fn exists_error(name: &str) -> ServiceError {
    ServiceError::AlreadyExists(format!(
        "weights called {name:?} exist already; set overwrite to replace them"
    ))
}

fn too_many_names(count: usize, max: usize) -> ServiceError {
    ServiceError::Limit(format!(
        "the weights store holds {count} names; limits.max_weights_names allows {max}: \
         overwrite an existing name or remove one"
    ))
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

    fn check_save(&self, name: &str, rules: SaveRules) -> Result<(), ServiceError> {
        if self.tables.contains_key(name) {
            return if rules.overwrite {
                Ok(())
            } else {
                Err(exists_error(name))
            };
        }
        let count = self.tables.len();
        if count >= rules.max_names {
            return Err(too_many_names(count, rules.max_names));
        }
        Ok(())
    }

    fn publish(
        &self,
        name: &str,
        weights: crate::formats::weights::Weights,
        rules: SaveRules,
    ) -> Result<u64, ServiceError> {
        // checked again under the map's lock of this name, so two saves cannot both pass
        let count = self.tables.len();
        match self.tables.entry(name.to_string()) {
            dashmap::Entry::Occupied(mut e) => {
                if !rules.overwrite {
                    return Err(exists_error(name));
                }
                e.insert(weights.commands);
            }
            dashmap::Entry::Vacant(e) => {
                if count >= rules.max_names {
                    return Err(too_many_names(count, rules.max_names));
                }
                e.insert(weights.commands);
            }
        }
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

    fn check_save(&self, name: &str, rules: SaveRules) -> Result<(), ServiceError> {
        crate::formats::weights::WeightsDir::check_save(
            self,
            name,
            rules.overwrite,
            rules.max_names,
        )
        .map_err(|e| save_error(name, e))
    }

    fn publish(
        &self,
        name: &str,
        weights: crate::formats::weights::Weights,
        rules: SaveRules,
    ) -> Result<u64, ServiceError> {
        crate::formats::weights::WeightsDir::publish_with(
            self,
            name,
            weights,
            rules.overwrite,
            rules.max_names,
        )
        .map_err(|e| save_error(name, e))
    }
}

fn save_error(name: &str, e: crate::formats::weights::WeightsError) -> ServiceError {
    use crate::formats::weights::WeightsError;
    match e {
        WeightsError::Exists { .. } => exists_error(name),
        WeightsError::TooManyNames { count, max } => too_many_names(count, max),
        WeightsError::TooLarge { .. } => {
            ServiceError::Limit(format!("saving weights {name:?}: {e}"))
        }
        e => ServiceError::NoWeights(format!("saving weights {name:?}: {e}")),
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
        let e = s.publish("w", zeros(&need(2)), SaveRules::ANY).unwrap_err();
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
        assert_eq!(s.publish("w", zeros(&need(2)), SaveRules::ANY).unwrap(), 1);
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

    #[test]
    fn memory_weights_keep_names_unless_told_and_bound_their_number() {
        let s = MemoryWeights::new();
        let keep = SaveRules {
            overwrite: false,
            max_names: 2,
        };
        assert_eq!(s.check_save("a", keep), Ok(()));
        s.publish("a", zeros(&need(2)), keep).unwrap();
        for e in [
            s.check_save("a", keep).unwrap_err(),
            s.publish("a", zeros(&need(2)), keep).unwrap_err(),
        ] {
            assert!(matches!(e, ServiceError::AlreadyExists(_)), "{e}");
        }
        s.publish("b", zeros(&need(2)), keep).unwrap();
        for e in [
            s.check_save("c", keep).unwrap_err(),
            s.publish("c", zeros(&need(2)), keep).unwrap_err(),
        ] {
            assert!(
                matches!(&e, ServiceError::Limit(m) if m.contains("max_weights_names")),
                "{e}"
            );
        }
        let replace = SaveRules {
            overwrite: true,
            ..keep
        };
        assert_eq!(s.check_save("a", replace), Ok(()));
        s.publish("a", zeros(&need(2)), replace).unwrap();
        assert_eq!(s.names(), ["a", "b"]);
    }
}
