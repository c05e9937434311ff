//! A session's command connections (Eq. 14), replaceable between ticks.
//!
//! The control layer reads the [`CommandCell`] once per tick; the `Learn` RPC and online
//! adaptation install new connections; a session whose weights come from a store *follows* the
//! name through a [`SharedCommands`] slot, so that a publish by one learner reaches every session
//! using it at its next tick, whole (the cell swaps an `Arc`; nothing is copied).

use crate::model::control::CommandConnections;
use std::sync::Arc;

/// New command connections that do not fit the session (other connection ids or controls).
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[error("new command connections do not fit the session")]
pub struct CommandsMismatch;

/// Command connections that can be replaced while sessions read them.
pub trait SharedCommands: Send + Sync {
    /// The current connections and their version (+1 per publish).
    fn current(&self) -> (u64, Arc<dyn CommandConnections>);
}

impl SharedCommands for crate::formats::weights::WeightsSlot {
    fn current(&self) -> (u64, Arc<dyn CommandConnections>) {
        let (v, w) = crate::formats::weights::WeightsSlot::current(self);
        (v, w.commands.clone() as Arc<dyn CommandConnections>)
    }
}

struct Installed {
    commands: Arc<dyn CommandConnections>,
    source: String,
    follow: Option<(Arc<dyn SharedCommands>, u64)>,
}

/// A session's command connections, replaceable between ticks.
pub struct CommandCell {
    state: std::sync::RwLock<Installed>,
    version: std::sync::atomic::AtomicU64,
    ids: usize,
    controls: usize,
}

impl CommandCell {
    /// Holds `commands` (described by `source`, e.g. "prewired"), following `follow` if given.
    /// `ids` and `controls` are the session's connection ids and control dimension: anything
    /// installed later must fit them.
    pub fn new(
        commands: Arc<dyn CommandConnections>,
        source: impl Into<String>,
        follow: Option<Arc<dyn SharedCommands>>,
        ids: usize,
        controls: usize,
    ) -> Self {
        let follow = follow.map(|f| {
            let (v, _) = f.current();
            (f, v)
        });
        CommandCell {
            state: std::sync::RwLock::new(Installed {
                commands,
                source: source.into(),
                follow,
            }),
            version: std::sync::atomic::AtomicU64::new(1),
            ids,
            controls,
        }
    }

    fn fits(&self, c: &dyn CommandConnections) -> bool {
        c.controls() == self.controls && c.table_ids().is_none_or(|ids| ids == self.ids)
    }

    /// The connections for this tick; picks up a publish of the followed weights first (one
    /// uncontended read lock otherwise).
    pub fn current(&self) -> Arc<dyn CommandConnections> {
        let g = self.state.read().unwrap_or_else(|e| e.into_inner());
        let Some((slot, seen)) = &g.follow else {
            return g.commands.clone();
        };
        let (v, c) = slot.current();
        if v == *seen {
            return g.commands.clone();
        }
        drop(g);
        let mut w = self.state.write().unwrap_or_else(|e| e.into_inner());
        if let Some((_, seen)) = w.follow.as_mut() {
            *seen = v;
        }
        if self.fits(c.as_ref()) {
            w.commands = c;
            self.version
                .fetch_add(1, std::sync::atomic::Ordering::AcqRel);
        } else {
            tracing::warn!(source = %w.source, "published weights do not fit this session; kept the old ones");
        }
        w.commands.clone()
    }

    /// Installs new connections (they must fit: same connection ids and controls); the cell stops
    /// following a store unless `follow` is given. Returns the new version.
    pub fn install(
        &self,
        commands: Arc<dyn CommandConnections>,
        source: impl Into<String>,
        follow: Option<Arc<dyn SharedCommands>>,
    ) -> Result<u64, CommandsMismatch> {
        if !self.fits(commands.as_ref()) {
            return Err(CommandsMismatch);
        }
        let mut w = self.state.write().unwrap_or_else(|e| e.into_inner());
        w.commands = commands;
        w.source = source.into();
        w.follow = follow.map(|f| {
            let (v, _) = f.current();
            (f, v)
        });
        Ok(self
            .version
            .fetch_add(1, std::sync::atomic::Ordering::AcqRel)
            + 1)
    }

    /// Where the connections come from and their version.
    pub fn describe(&self) -> (String, u64) {
        let g = self.state.read().unwrap_or_else(|e| e.into_inner());
        (
            g.source.clone(),
            self.version.load(std::sync::atomic::Ordering::Acquire),
        )
    }
}
