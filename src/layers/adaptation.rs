//! Online adaptation (the paper's command connections "trained ... during control"): a learner
//! beside the three layers that takes the movements the session observes while it controls
//! (state before, control applied, state after, time step), makes the Hebbian update of
//! Sec. 3.4 for each (relaxing between the coded states before and after, as in babbling), and
//! every `refresh` movements installs refreshed command connections in the session's
//! [`CommandCell`]: the learned ones where the plant went, the old ones elsewhere.
//!
//! It is an actor like the layers (a task on the layers runtime; each update relaxes a field) and
//! is fed through a bounded channel with `try_send`: when it falls behind, movements are dropped,
//! never the control loop slowed.

use super::commands::CommandCell;
use crate::model::babbling::Network;
use crate::model::discretizing::Prepared;
use crate::model::field::ExternalFlow;
use crate::model::freespace::FreeSpace;
use crate::model::interneuron::InterneuronOutputs;
use crate::model::learning::{Learner, Movement, Rule, Schedule};
use crate::model::obstacles::Obstacles;
use crate::model::relax::Relaxation;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use tokio::sync::mpsc;

/// Online adaptation of a session's command connections (`ControllerSpec.adapt`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AdaptSettings {
    /// Constant learning rate in (0, 1).
    pub rate: f64,
    /// Observed movements between refreshes of the commands.
    pub refresh: usize,
}

/// Gated activity a connection needs before adaptation overwrites its command.
pub const MIN_MASS: f64 = 2.0;

/// One movement observed while controlling, with the world it happened in.
pub struct Observed {
    /// The movement.
    pub movement: Movement,
    /// Free space at the time.
    pub space: Arc<FreeSpace>,
    /// Obstacles at the time.
    pub obstacles: Arc<Obstacles>,
    /// The world's per-layout work for `space` (shared with the session's ticks).
    pub prepared: Arc<Prepared>,
}

/// Counters of an adaptation actor (refreshes show as the session's commands version).
#[derive(Debug, Default)]
pub struct AdaptStats {
    /// Movements learned from.
    pub learned: AtomicU64,
}

/// What the adaptation actor works with.
pub struct AdaptationInit {
    /// Session id (logs).
    pub session: String,
    /// The session's network (its plant model gives only the control dimension: the movements are
    /// observed).
    pub net: Network,
    /// Rate and refresh interval.
    pub settings: AdaptSettings,
    /// Where refreshed commands go.
    pub commands: Arc<CommandCell>,
    /// Channel capacity.
    pub capacity: usize,
}

/// Handle to a session's adaptation actor; the actor ends when the handle is dropped.
pub struct AdaptationHandle {
    tx: mpsc::Sender<Observed>,
    stats: Arc<AdaptStats>,
}

impl AdaptationHandle {
    /// Spawns the actor on `rt` (the layers runtime).
    pub fn spawn(
        rt: &tokio::runtime::Handle,
        init: AdaptationInit,
    ) -> Result<Self, crate::model::ModelError> {
        let learner = Learner::new(
            init.net.disc.as_ref(),
            init.net.plant.controls(),
            Rule::Regression,
            Schedule::Constant {
                alpha: init.settings.rate,
            },
        )?;
        let (tx, rx) = mpsc::channel::<Observed>(init.capacity.max(1));
        let stats = Arc::new(AdaptStats::default());
        let actor = Adaptation {
            init,
            learner,
            stats: stats.clone(),
        };
        rt.spawn(actor.run(rx));
        Ok(AdaptationHandle { tx, stats })
    }

    /// Offers a movement; false when it was dropped (the learner is busy or gone).
    pub fn offer(&self, obs: Observed) -> bool {
        self.tx.try_send(obs).is_ok()
    }

    /// The counters.
    pub fn stats(&self) -> &AdaptStats {
        &self.stats
    }
}

struct Adaptation {
    init: AdaptationInit,
    learner: Learner,
    stats: Arc<AdaptStats>,
}

impl Adaptation {
    async fn run(self, mut rx: mpsc::Receiver<Observed>) {
        let Adaptation {
            init,
            mut learner,
            stats,
        } = self;
        let mut flow = ExternalFlow::default();
        let mut sigma = Vec::new();
        let mut inter = InterneuronOutputs::default();
        let mut solver: Option<(Arc<FreeSpace>, Box<dyn Relaxation>)> = None;
        let mut since = 0usize;
        let (base_source, _) = init.commands.describe();
        let source = format!("{base_source}+adapting");
        while let Some(obs) = rx.recv().await {
            // the world's solver, sharing its factorization or hierarchy, per layout
            let stale = solver
                .as_ref()
                .is_none_or(|(s, _)| !Arc::ptr_eq(s, &obs.space));
            if stale {
                match obs.prepared.relaxation(&obs.space, &|| false) {
                    Ok(s) => solver = Some((obs.space.clone(), s)),
                    Err(e) => {
                        tracing::warn!(session = %init.session, error = %e, "adaptation: no solver");
                        continue;
                    }
                }
            }
            let Some((_, s)) = solver.as_mut() else {
                continue;
            };
            let mut babbler = init.net.babbler(&obs.space, &obs.obstacles, s.as_mut());
            match babbler.learn_from(
                &mut learner,
                &obs.movement,
                &mut flow,
                &mut sigma,
                &mut inter,
            ) {
                Ok(true) => {
                    stats.learned.fetch_add(1, Ordering::Relaxed);
                    since += 1;
                }
                Ok(false) => {}
                Err(e) => {
                    tracing::debug!(session = %init.session, error = %e, "adaptation: movement not used");
                }
            }
            if since >= init.settings.refresh {
                since = 0;
                let current = init.commands.current();
                let table =
                    learner.commands_over(init.net.disc.as_ref(), current.as_ref(), MIN_MASS);
                match init.commands.install(Arc::new(table), source.clone(), None) {
                    Ok(v) => {
                        tracing::debug!(session = %init.session, version = v, samples = learner.samples(), "adapted commands installed");
                    }
                    Err(e) => tracing::warn!(session = %init.session, error = %e, "adaptation"),
                }
            }
        }
        tracing::debug!(session = %init.session, "adaptation stopped");
    }
}
