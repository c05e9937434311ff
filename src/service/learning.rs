//! The `Learn` job: motor babbling (Sec. 3.4) for one session, against its plant model or
//! another [`MovementSource`] (a plant process over shared memory), with progress reported as it
//! goes and the result installed in the session's command cell (and saved in the weights store).
//!
//! Babbling runs on the layers runtime's blocking pool (every sample relaxes a field, and a plant
//! process is driven through blocking calls); it reports after every chunk of samples and checks
//! a cancel flag there, so a cancelled run stops at a sample boundary with consistent weights.

use super::config::Limits;
use super::error::ServiceError;
use super::registry::Registry;
use super::session::Session;
use super::weights::SaveRules;
use crate::model::babbling::{babble_reporting, report_work, sample_work, LearnProgress, Truth};
use crate::model::grid::Discretization;
use crate::model::learning::{LearnConfig, Learner, Movement};
use crate::model::rng::Rng;
use std::future::Future;
use std::ops::ControlFlow;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use tokio::sync::{mpsc, oneshot};

/// Most samples one request may ask for.
pub const MAX_SAMPLES: u64 = 50_000_000;

/// A checked learning request.
#[derive(Debug, Clone)]
pub struct LearnPlan {
    /// Samples.
    pub samples: usize,
    /// Samples per progress message.
    pub report_every: usize,
    /// Rule, schedule, amplitude, seed.
    pub config: LearnConfig,
    /// Name to save under.
    pub save_as: Option<String>,
    /// Whether the save may replace weights already saved under `save_as`.
    pub overwrite: bool,
    /// The plant process babbled against, if not the model (for the weights' description).
    pub shm_plant: Option<String>,
    /// Whether `report_every` was asked for (else it is lowered to fit the work limit).
    pub report_every_asked: bool,
    /// Whether progress reports measure the speed field (set by [`LearnPlan::fit`]).
    pub speed_field: bool,
}

/// Speed-field measures of a report cost at most this much work (in the units of
/// [`sample_work`]); beyond, reports leave `speed_field_deg` out.
const SPEED_FIELD_WORK: u64 = 1 << 24;

impl LearnPlan {
    /// Fits the plan to `session` and `limits` before any work starts: the work of one sample
    /// and of one report must be within the limits (RESOURCE_EXHAUSTED otherwise; a default
    /// `report_every` is lowered to fit), and the reports measure the speed field only when
    /// that is cheap.
    pub fn fit(mut self, session: &Session, limits: &Limits) -> Result<Self, ServiceError> {
        let disc = session.net.disc.as_ref();
        let m = session.net.plant.controls();
        let per_sample = sample_work(disc, m);
        if per_sample > limits.max_learn_work_per_sample {
            return Err(ServiceError::Limit(format!(
                "one Learn sample on this session is {per_sample} units of work (neurons x \
                 (dimensions + controls + 1)); this server allows {}",
                limits.max_learn_work_per_sample
            )));
        }
        self.speed_field =
            report_work(disc, m, true) - report_work(disc, m, false) <= SPEED_FIELD_WORK;
        let report = report_work(disc, m, self.speed_field);
        let budget = limits.max_learn_work_per_report;
        let fits = |every: usize| {
            (every as u64)
                .saturating_mul(per_sample)
                .saturating_add(report)
                <= budget
        };
        if !fits(self.report_every) {
            let room = budget.saturating_sub(report) / per_sample.max(1);
            if self.report_every_asked || room == 0 {
                return Err(ServiceError::Limit(format!(
                    "report_every = {} is {} units of work per report on this session; this \
                     server allows {budget} (at most {room} samples per report)",
                    self.report_every,
                    (self.report_every as u64)
                        .saturating_mul(per_sample)
                        .saturating_add(report)
                )));
            }
            self.report_every = (room as usize).min(self.samples).max(1);
        }
        Ok(self)
    }
}

/// Where babbled movements come from when not from the session's plant model.
pub trait MovementSource {
    /// One movement: a random free state, a random control in `[-amplitude, amplitude]` applied
    /// for about one spacing of travel, and where the plant went.
    fn movement(
        &mut self,
        rng: &mut Rng,
        session: &Session,
        amplitude: f64,
    ) -> Result<Movement, ServiceError>;
}

/// Makes a [`MovementSource`] on the babbling thread (sources such as shared-memory links are
/// tied to the thread that made them).
pub type SourceFactory =
    Box<dyn FnOnce(&Session) -> Result<Box<dyn MovementSource>, ServiceError> + Send>;

/// A report of a running job.
#[derive(Debug, Clone, PartialEq)]
pub struct LearnReport {
    /// Progress so far.
    pub progress: LearnProgress,
    /// The last report: the weights are installed.
    pub done: bool,
    /// The last report with `save_as`: the name saved under and the published version.
    pub saved: Option<(String, u64)>,
    /// The last report with `save_as` when saving failed: why (the weights are installed).
    pub save_error: Option<String>,
}

/// Sets the babbling thread's cancel flag when dropped.
struct StopOnDrop(Arc<AtomicBool>);

impl Drop for StopOnDrop {
    fn drop(&mut self) {
        self.0.store(true, Ordering::Release);
    }
}

/// What the babbling thread hands back.
struct Learned {
    learner: Learner,
    last: Option<LearnProgress>,
    /// The learned command table, built on the job's thread (not on an async worker).
    table: Arc<crate::model::control::CommandTable>,
}

fn babble(
    session: &Session,
    plan: &LearnPlan,
    source: Option<SourceFactory>,
    cancel: &AtomicBool,
    progress: &mpsc::Sender<LearnProgress>,
) -> Result<Learned, ServiceError> {
    let world = session.world();
    let disc = session.net.disc.clone();
    // the world's prepared solver (made now, within the world's budget, for a descent world
    // whose ticks use the screened one)
    let mut solver = world
        .prepared
        .relaxation(&world.space, &|| cancel.load(Ordering::Relaxed))?;
    let mut learner = Learner::new(
        disc.as_ref(),
        session.net.plant.controls(),
        plan.config.rule,
        plan.config.schedule,
    )?;
    let mut babbler = session
        .net
        .babbler(&world.space, &world.obstacles, solver.as_mut());
    let truth = Truth {
        disc: disc.clone() as Arc<dyn Discretization>,
        space: world.space.clone(),
        plant: session.net.plant.clone(),
        speed_field: plan.speed_field,
    };
    let mut source = match source {
        Some(make) => Some(make(session)?),
        None => None,
    };
    let amplitude = plan.config.amplitude;
    let mut from_source = |rng: &mut Rng| -> Result<Movement, ServiceError> {
        match source.as_mut() {
            Some(s) => s.movement(rng, session, amplitude),
            None => Err(ServiceError::Internal("no movement source".into())),
        }
    };
    let external: Option<&mut crate::model::learning::MovementSource<'_, ServiceError>> =
        if plan.shm_plant.is_some() {
            Some(&mut from_source)
        } else {
            None
        };
    let mut last = None;
    let mut rng = Rng::new(plan.config.seed);
    babble_reporting::<ServiceError>(
        &mut babbler,
        &mut learner,
        plan.samples,
        plan.report_every,
        &plan.config,
        &mut rng,
        Some(&truth),
        external,
        &mut |p| {
            last = Some(p.clone());
            if cancel.load(Ordering::Acquire) || progress.blocking_send(p.clone()).is_err() {
                ControlFlow::Break(())
            } else {
                ControlFlow::Continue(())
            }
        },
        // asked before every sample, so a cancelled run stops within one sample
        &|| cancel.load(Ordering::Acquire),
    )?;
    let table = Arc::new(learner.commands(session.net.disc.as_ref()));
    Ok(Learned {
        learner,
        last,
        table,
    })
}

/// Runs a checked plan: babbles (from `source` when given, else the plant model), hands each
/// report to `emit` (false: the listener left, the job stops at the next sample boundary and
/// keeps what it learned), installs (and saves) the result. `gone` resolves when the listener
/// goes away.
pub async fn run<F, Fut>(
    registry: Arc<Registry>,
    session: Arc<Session>,
    plan: LearnPlan,
    source: Option<SourceFactory>,
    mut emit: F,
    gone: impl Future<Output = ()>,
) -> Result<(), ServiceError>
where
    F: FnMut(LearnReport) -> Fut,
    Fut: Future<Output = bool>,
{
    // a place among the server's and the session's running jobs, before anything else: the
    // job's thread gives it back when it ends
    let slot = registry.learn_slot(&session)?;
    // counted until it has saved, so that a server stopping waits (within its grace) for it
    let _job = registry.jobs.token();
    // the learner's tables count against the server's memory while the job runs
    let _reservation = registry.reserve_bytes(Learner::bytes_for(
        session.net.disc.as_ref(),
        session.net.plant.controls(),
        plan.config.rule,
    ))?;
    let cancel = Arc::new(AtomicBool::new(false));
    // the thread stops at its next sample however this task ends (a dropped task included)
    let _stop = StopOnDrop(cancel.clone());
    let (ptx, mut prx) = mpsc::channel::<LearnProgress>(4);
    let (done_tx, mut done_rx) = oneshot::channel();
    {
        let (session, plan, cancel) = (session.clone(), plan.clone(), cancel.clone());
        registry.spawn_blocking(move || {
            let r = babble(&session, &plan, source, &cancel, &ptx);
            // the job's places are free before anyone hears it ended
            drop(slot);
            let _ = done_tx.send(r);
        });
    }
    tracing::info!(session = %session.id, samples = plan.samples, shm_plant = ?plan.shm_plant, "learning started");
    let mut client_gone = false;
    // the session closed (CloseSession, or the server stopping) under a run that saves: it
    // stops, saves what it learned, then ends with the session's error
    let mut closed = false;
    // a draining server winds up the runs that save, early enough for their saves to end
    // within the grace period: they stop babbling, save, report it and end UNAVAILABLE
    let mut wound_up = false;
    let mut progress_open = true;
    let mut gone = std::pin::pin!(gone);
    let learned = loop {
        tokio::select! {
            biased;
            // drained even after the client left, so the thread never blocks on a full channel
            p = prx.recv(), if progress_open => match p {
                Some(_) if client_gone => {}
                Some(progress) => {
                    let report = LearnReport { progress, done: false, saved: None, save_error: None };
                    if !emit(report).await {
                        client_gone = true;
                        cancel.store(true, Ordering::Release);
                    }
                }
                // the thread is done: its result is next
                None => progress_open = false,
            },
            r = &mut done_rx => break r.map_err(|_| ServiceError::Internal("the learning thread died".into()))??,
            _ = &mut gone, if !client_gone => {
                // cancelled: stop at the next sample boundary, keep what was learned
                client_gone = true;
                cancel.store(true, Ordering::Release);
            }
            _ = registry.wind_up.cancelled(), if plan.save_as.is_some() && !wound_up => {
                tracing::info!(session = %session.id, "the server is draining: learning stops to save");
                cancel.store(true, Ordering::Release);
                wound_up = true;
            }
            _ = session.cancel.cancelled(), if !closed => {
                cancel.store(true, Ordering::Release);
                if plan.save_as.is_none() {
                    return Err(ServiceError::SessionClosed(session.id.clone()));
                }
                // the thread stops at its next sample; its result is saved below
                closed = true;
            }
        }
    };
    // every sample seen is in the learner: these are the last consistent weights
    let disc = session.net.disc.clone();
    let table = learned.table.clone();
    let mut last = LearnReport {
        progress: learned.last.clone().unwrap_or(LearnProgress {
            samples_done: 0,
            samples_total: plan.samples as u64,
            command_error: None,
            speed_field_deg: None,
            samples_per_second: 0.0,
            observed_error_deg: None,
        }),
        done: true,
        saved: None,
        save_error: None,
    };
    let mismatch =
        |e: crate::layers::commands::CommandsMismatch| ServiceError::Internal(e.to_string());
    match &plan.save_as {
        Some(name) => {
            let w = crate::formats::weights::Weights {
                meta: crate::formats::weights::WeightsMeta::for_learner(
                    &disc,
                    &session.net.coder,
                    &learned.learner,
                    session.net.plant.controls(),
                    &match &plan.shm_plant {
                        Some(p) => {
                            format!("shm plant {p:?} (model: {})", session.net.plant.describe())
                        }
                        None => session.net.plant.describe(),
                    },
                    plan.config.seed,
                ),
                commands: table.clone(),
                mass: Some(learned.learner.mass().to_vec()),
            };
            // one save of a name at a time, from the file through the sessions' install, so
            // the file on disk and what sessions use always agree
            let lock = registry.save_lock(name);
            let _saving = lock.lock().await;
            let store = registry.weights.clone();
            let n = name.clone();
            let rules = SaveRules {
                overwrite: plan.overwrite,
                max_names: registry.config.limits.max_weights_names,
            };
            match registry
                .compute(move || store.publish(&n, w, rules))
                .await?
            {
                Ok(version) => {
                    session
                        .commands
                        .install(
                            table,
                            format!("learned:{name}"),
                            registry.weights.follow(name),
                        )
                        .map_err(mismatch)?;
                    last.saved = Some((name.clone(), version));
                }
                Err(e) => {
                    // the learned weights stay installed; the final message says why they
                    // were not saved
                    session
                        .commands
                        .install(table, "learn-rpc", None)
                        .map_err(mismatch)?;
                    tracing::warn!(session = %session.id, name = %name, error = %e, "learned weights installed but not saved");
                    last.save_error = Some(super::error::short_message(&e.to_string()));
                }
            }
        }
        None => {
            session
                .commands
                .install(table, "learn-rpc", None)
                .map_err(mismatch)?;
        }
    }
    tracing::info!(session = %session.id, samples = learned.learner.samples(), cancelled = client_gone, closed, saved_as = ?last.saved, "learning ended");
    if !client_gone {
        emit(last).await;
    }
    if closed {
        return Err(ServiceError::SessionClosed(session.id.clone()));
    }
    if wound_up {
        // cut short by the server stopping: the client has the save, and learns why it ended
        return Err(ServiceError::ShuttingDown);
    }
    Ok(())
}
