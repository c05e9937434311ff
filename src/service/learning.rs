//! The `Learn` RPC: motor babbling (Sec. 3.4) for one session, against its plant model or a
//! shared-memory plant process, with progress streamed and the result installed in the
//! session's [`crate::service::weights::CommandCell`] (and saved in the weights store).
//!
//! Babbling runs on a thread of its own (every sample relaxes a field, and a shared-memory plant
//! is driven through blocking bridge calls); it reports after every chunk of samples through a
//! bounded channel and checks a cancel flag there, so a cancelled stream stops at a sample
//! boundary with consistent weights.

use super::proto;
use super::session::{Registry, Session};
use super::status::ServiceError;
use crate::learn::{babble_reporting_from, LearnProgress, Truth};
use crate::model::grid::Discretization;
use crate::model::learning::{Babbler, LearnConfig, Learner, Movement, Rule, Schedule};
use crate::model::relax::solver_by_name;
use crate::model::rng::Rng;
use crate::model::ModelError;
use crate::shm::wire::PlantState;
use crate::shm::{BridgeConfig, LinkEvent, PlantLink};
use std::ops::ControlFlow;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;
use tokio::sync::{mpsc, oneshot};
use tonic::Status;

/// Most samples one request may ask for.
pub const MAX_SAMPLES: u64 = 50_000_000;

/// A checked `LearnRequest`.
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
    /// Shared-memory plant to babble against.
    pub shm_plant: Option<String>,
}

/// Checks a request (INVALID_ARGUMENT naming the field otherwise).
pub fn plan(req: &proto::LearnRequest) -> Result<LearnPlan, ServiceError> {
    if req.samples == 0 || req.samples > MAX_SAMPLES {
        return Err(ServiceError::invalid(format!(
            "samples = {} (must be in 1..={MAX_SAMPLES})",
            req.samples
        )));
    }
    let finite = |what: &str, v: f64| {
        if v.is_finite() && v >= 0.0 {
            Ok(v)
        } else {
            Err(ServiceError::from(ModelError::invalid(
                what,
                format!("{v} (0 = default, or positive)"),
            )))
        }
    };
    let rate = finite("rate", req.rate)?;
    let n0 = finite("n0", req.n0)?;
    let amplitude = finite("amplitude", req.amplitude)?;
    let schedule = match req.schedule.as_str() {
        "" => Schedule::RobbinsMonro { n0 },
        name => crate::learn::parse_schedule(name, if rate == 0.0 { 0.05 } else { rate }, n0)?,
    };
    if let Schedule::Constant { alpha } = schedule {
        if !(alpha > 0.0 && alpha < 1.0) {
            return Err(ModelError::invalid("rate", format!("{alpha} (must be in (0, 1))")).into());
        }
    }
    let rule = match req.rule.as_str() {
        "" => Rule::Regression,
        name => crate::learn::parse_rule(name)?,
    };
    if !req.save_as.is_empty() {
        crate::formats::weights::check_name(&req.save_as)
            .map_err(|e| ServiceError::invalid(format!("save_as: {e}")))?;
    }
    let samples = req.samples as usize;
    let report_every = match req.report_every {
        0 => (samples / 20).max(50).min(samples),
        k => (k as usize).min(samples),
    };
    Ok(LearnPlan {
        samples,
        report_every,
        config: LearnConfig {
            rule,
            schedule,
            amplitude: if amplitude == 0.0 { 1.0 } else { amplitude },
            babble_dt: 0.0,
            seed: req.seed,
        },
        save_as: (!req.save_as.is_empty()).then(|| req.save_as.clone()),
        shm_plant: (!req.shm_plant.is_empty()).then(|| req.shm_plant.clone()),
    })
}

fn progress_to_proto(p: &LearnProgress) -> proto::LearnProgress {
    proto::LearnProgress {
        samples_done: p.samples_done,
        samples_total: p.samples_total,
        error_mean: p.command_error.map_or(f64::NAN, |e| e.mean),
        error_max: p.command_error.map_or(f64::NAN, |e| e.max),
        speed_field_deg: p.speed_field_deg.unwrap_or(f64::NAN),
        samples_per_second: p.samples_per_second,
        ..Default::default()
    }
}

/// What the babbling thread hands back.
struct Learned {
    learner: Learner,
    last: Option<LearnProgress>,
}

/// Movements of a shared-memory plant process: reset to a random free state, apply one random
/// control for about one lattice spacing of travel, observe where it went.
struct ShmSource {
    name: String,
    link: PlantLink,
    sender: crate::shm::bridge::ControlSender,
    last: PlantState,
    wait: Duration,
}

/// Most plant steps one babbling control is held for.
const MAX_HOLD_STEPS: usize = 1000;

impl ShmSource {
    fn attach(name: &str, cfg: BridgeConfig, session: &Session) -> Result<ShmSource, ServiceError> {
        let link = PlantLink::attach(name, cfg)?;
        let info = link.info().clone();
        if info.dim != session.disc.dim() || info.controls != session.plant.controls() {
            return Err(ServiceError::invalid(format!(
                "plant {name:?} has {} states and {} controls; session {} has {} and {}",
                info.dim,
                info.controls,
                session.id,
                session.disc.dim(),
                session.plant.controls()
            )));
        }
        let sender = link
            .control_sender()
            .ok_or_else(|| ServiceError::Internal("a commanding link has a sender".into()))?;
        Ok(ShmSource {
            name: name.to_string(),
            link,
            sender,
            last: info.first,
            wait: cfg.fault_timeout,
        })
    }

    fn next_state(&mut self, after: u64) -> Result<PlantState, ServiceError> {
        loop {
            match self.link.blocking_recv_timeout(self.wait) {
                Ok(Some(LinkEvent::State(s))) if s.seq > after => return Ok(s),
                Ok(Some(LinkEvent::State(_))) | Ok(Some(LinkEvent::Step(_))) => {}
                Ok(Some(LinkEvent::Fault(e))) => return Err(e.into()),
                Ok(Some(LinkEvent::Finished { .. })) | Ok(None) => {
                    return Err(ServiceError::PlantUnavailable(format!(
                        "the link to plant {:?} closed",
                        self.name
                    )))
                }
                Err(_) => {
                    return Err(ServiceError::PlantUnavailable(format!(
                        "plant {:?} published no new state within {:?}",
                        self.name, self.wait
                    )))
                }
            }
        }
    }

    fn movement(
        &mut self,
        rng: &mut Rng,
        session: &Session,
        amplitude: f64,
    ) -> Result<Movement, ServiceError> {
        let disc = session.disc.as_ref();
        let world = session.world();
        let (lo, up) = (disc.lower(), disc.upper());
        let before = loop {
            let q: Vec<f64> = (0..disc.dim()).map(|a| rng.range(lo[a], up[a])).collect();
            if !world.obstacles.contains(&q) {
                break q;
            }
        };
        let u: Vec<f64> = (0..session.plant.controls())
            .map(|_| rng.range(-amplitude, amplitude))
            .collect();
        self.sender.reset(self.last.seq, &before)?;
        let s1 = self.next_state(self.last.seq)?;
        self.last = s1;
        // hold the control for about one smallest spacing at unit speed, as model babbling does
        let h = disc.spacing().iter().cloned().fold(f64::INFINITY, f64::min);
        for _ in 0..MAX_HOLD_STEPS {
            self.sender.send(self.last.seq, &u)?;
            self.last = self.next_state(self.last.seq)?;
            if self.last.time - s1.time >= h * (1.0 - 1e-9) {
                break;
            }
        }
        Ok(Movement {
            before: s1.state().to_vec(),
            control: u,
            after: self.last.state().to_vec(),
            dt: self.last.time - s1.time,
        })
    }
}

fn babble(
    session: &Session,
    plan: &LearnPlan,
    bridge: BridgeConfig,
    cancel: &AtomicBool,
    progress: &mpsc::Sender<LearnProgress>,
) -> Result<Learned, ServiceError> {
    let world = session.world();
    let disc = session.disc.clone();
    let mut solver = solver_by_name(&session.solver, &world.space, disc.dim())?;
    let mut learner = Learner::new(
        disc.as_ref(),
        session.plant.controls(),
        plan.config.rule,
        plan.config.schedule,
    )?;
    let mut babbler = Babbler {
        disc: disc.as_ref(),
        space: &world.space,
        obstacles: &world.obstacles,
        coder: session.coder,
        plant: session.plant.as_ref(),
        solver: solver.as_mut(),
        relax: session.relax,
    };
    let truth = Truth {
        disc: disc.clone() as Arc<dyn Discretization>,
        space: world.space.clone(),
        plant: session.plant.clone(),
        speed_field: true,
    };
    let mut shm = match &plan.shm_plant {
        Some(name) => Some(ShmSource::attach(name, bridge, session)?),
        None => None,
    };
    let amplitude = plan.config.amplitude;
    let mut from_shm = |rng: &mut Rng| -> Result<Movement, ServiceError> {
        match shm.as_mut() {
            Some(s) => s.movement(rng, session, amplitude),
            None => Err(ServiceError::Internal("no shared-memory plant".into())),
        }
    };
    let source: Option<&mut crate::model::learning::MovementSource<'_, ServiceError>> =
        if plan.shm_plant.is_some() {
            Some(&mut from_shm)
        } else {
            None
        };
    let mut last = None;
    let mut rng = Rng::new(plan.config.seed);
    babble_reporting_from::<ServiceError>(
        &mut babbler,
        &mut learner,
        plan.samples,
        plan.report_every,
        &plan.config,
        &mut rng,
        Some(&truth),
        source,
        &mut |p| {
            last = Some(p.clone());
            if cancel.load(Ordering::Acquire) || progress.blocking_send(p.clone()).is_err() {
                ControlFlow::Break(())
            } else {
                ControlFlow::Continue(())
            }
        },
    )?;
    Ok(Learned { learner, last })
}

/// Runs a checked plan: babbles, streams progress, installs (and saves) the result.
pub(crate) async fn run(
    registry: Arc<Registry>,
    session: Arc<Session>,
    plan: LearnPlan,
    tx: &mpsc::Sender<Result<proto::LearnProgress, Status>>,
) -> Result<(), ServiceError> {
    let cancel = Arc::new(AtomicBool::new(false));
    let (ptx, mut prx) = mpsc::channel::<LearnProgress>(4);
    let (done_tx, mut done_rx) = oneshot::channel();
    {
        let (session, plan, cancel) = (session.clone(), plan.clone(), cancel.clone());
        let bridge = registry.config.runtime.bridge();
        std::thread::Builder::new()
            .name(format!("learn-{}", session.id))
            .spawn(move || {
                let r = babble(&session, &plan, bridge, &cancel, &ptx);
                let _ = done_tx.send(r);
            })
            .map_err(|e| ServiceError::Internal(format!("starting the learning thread: {e}")))?;
    }
    tracing::info!(session = %session.id, samples = plan.samples, shm_plant = ?plan.shm_plant, "learning started");
    let mut client_gone = false;
    let mut progress_open = true;
    let learned = loop {
        tokio::select! {
            biased;
            // drained even after the client left, so the thread never blocks on a full channel
            p = prx.recv(), if progress_open => match p {
                Some(_) if client_gone => {}
                Some(p) => {
                    if tx.send(Ok(progress_to_proto(&p))).await.is_err() {
                        client_gone = true;
                        cancel.store(true, Ordering::Release);
                    }
                }
                // the thread is done: its result is next
                None => progress_open = false,
            },
            r = &mut done_rx => break r.map_err(|_| ServiceError::Internal("the learning thread died".into()))??,
            _ = tx.closed(), if !client_gone => {
                // cancelled: stop at the next sample boundary, keep what was learned
                client_gone = true;
                cancel.store(true, Ordering::Release);
            }
            _ = session.cancel.cancelled() => {
                cancel.store(true, Ordering::Release);
                return Err(ServiceError::SessionClosed(session.id.clone()));
            }
        }
    };
    // every sample seen is in the learner: these are the last consistent weights
    let disc = session.disc.clone();
    let table = Arc::new(learned.learner.commands(disc.as_ref()));
    let mut last = learned
        .last
        .as_ref()
        .map(progress_to_proto)
        .unwrap_or_default();
    last.done = true;
    match &plan.save_as {
        Some(name) => {
            let w = crate::formats::weights::Weights {
                meta: crate::formats::weights::WeightsMeta::for_learner(
                    &disc,
                    &session.coder,
                    &learned.learner,
                    session.plant.controls(),
                    &match &plan.shm_plant {
                        Some(p) => format!("shm plant {p:?} (model: {})", session.plant.describe()),
                        None => session.plant.describe(),
                    },
                    plan.config.seed,
                ),
                commands: table.clone(),
                mass: Some(learned.learner.mass().to_vec()),
            };
            let store = registry.weights.clone();
            let n = name.clone();
            let version = tokio::task::spawn_blocking(move || store.publish(&n, w))
                .await
                .map_err(|e| ServiceError::Internal(format!("saving weights: {e}")))??;
            session.commands.install(
                table,
                format!("learned:{name}"),
                registry.weights.follow(name),
            )?;
            last.saved_as = name.clone();
            last.version = version;
        }
        None => {
            session.commands.install(table, "learn-rpc", None)?;
        }
    }
    tracing::info!(session = %session.id, samples = learned.learner.samples(), cancelled = client_gone, saved_as = %last.saved_as, "learning ended");
    if !client_gone {
        let _ = tx.send(Ok(last)).await;
    }
    Ok(())
}
