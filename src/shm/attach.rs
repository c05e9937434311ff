//! A session attached to a plant process over shared memory: `Drive` with `shm_plant`
//! ([`drive`], through [`crate::shm::PlantLink::attach_with_handler`]) and babbling against a
//! plant process ([`babbling_source`], for `Learn` with `shm_plant`).
//!
//! The hot path stays off gRPC: each state the plant publishes is answered on the link's own
//! thread (iceoryx2 ports are not `Send`), which borrows the session's discretizing layer and runs
//! the three stages of the tick there ([`crate::layers::discretizing::LentLayers`]), then
//! publishes the control vector back over shared memory. The gRPC stream only
//! watches: the handler hands its steps over in small batches (see `Watch`) with `try_send`, so
//! a slow client skips steps instead of slowing the plant (the last step always goes out). A fault of the plant
//! (dead, silent, stopped) ends the link, so no further command is sent, and the stream ends with
//! UNAVAILABLE; attaching again works once a plant of that name publishes again.

use super::link::{BridgeConfig, ControlSender, Reply};
use super::wire::PlantState;
use super::ShmError;
use super::{ControlHandler, HandlerError, LinkEvent, PlantLink};
use crate::layers::discretizing::LentLayers;
use crate::model::closed_loop::{dist, LoopMonitor};
use crate::model::grid::Discretization;
use crate::model::learning::Movement;
use crate::model::rng::Rng;
use crate::service::drive::DriveStep;
use crate::service::learning::{MovementSource, SourceFactory};
use crate::service::session::Session;
use crate::service::ServiceError;
use std::future::Future;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;
use tokio::sync::mpsc;

/// Answers a plant's states through the session's layers (on the link's thread).
struct SessionHandler {
    session: Arc<Session>,
    rt: tokio::runtime::Handle,
    /// The session's discretizing layer, lent to this (the link's) thread; None: another
    /// borrower holds it, so ticks go through the layer actors.
    lease: Option<LentLayers>,
    plant: String,
    target: Vec<f64>,
    watch: Watch,
    error: Arc<Mutex<Option<ServiceError>>>,
    monitor: LoopMonitor,
    prev: Option<(Vec<f64>, Vec<f64>, f64, f64)>,
    step: u64,
    max_steps: u32,
}

impl SessionHandler {
    /// Borrows the session's layer while this drive is the session's only stream, and gives it
    /// back as soon as another stream starts (whose ticks wait for the layer meanwhile). Lent
    /// only once the plant has published, so a plant that never comes holds up nobody.
    fn follow_company(&mut self) {
        let alone = self.session.streams() <= 1;
        match (&self.lease, alone) {
            (None, true) => {
                self.lease = spin_then_block(&self.rt, self.session.lend_layers());
            }
            (Some(_), false) => self.lease = None,
            _ => {}
        }
    }

    fn fail(&self, e: ServiceError) -> HandlerError {
        let msg = e.to_string();
        *self.error.lock().unwrap_or_else(|p| p.into_inner()) = Some(e);
        msg.into()
    }

    fn answer(&mut self, s: &PlantState) -> Result<Reply, ServiceError> {
        let disc = self.session.net.disc.clone();
        if s.dim as usize != disc.dim() || s.controls as usize != self.session.net.plant.controls()
        {
            return Err(ServiceError::invalid(format!(
                "plant {:?} has {} states and {} controls; session {} has {} and {}",
                self.plant,
                s.dim,
                s.controls,
                self.session.id,
                disc.dim(),
                self.session.net.plant.controls()
            )));
        }
        let q = s.state().to_vec();
        let world = self.session.world();
        if let Err(e) = world.check_point(&disc, "plant state", &q) {
            return Err(ServiceError::DriveAborted(format!(
                "collision: at step {} plant {:?} is at {q:?}: {e}",
                self.step, self.plant
            )));
        }
        if let Some((before, control, t, to_go)) = &self.prev {
            self.session
                .observe_movement(before, control, &q, s.time - t);
            if let Some(verdict) = self.monitor.observe(before, &q, *to_go) {
                return Err(ServiceError::DriveAborted(format!(
                    "{verdict:?} after {} steps, {:.4} from the target",
                    self.step,
                    dist(&q, &self.target)
                )));
            }
        }
        if self.step >= self.max_steps as u64 {
            return Err(ServiceError::OutOfSteps(format!(
                "{} steps were not enough; {:.4} from the target",
                self.max_steps,
                dist(&q, &self.target)
            )));
        }
        if s.round_trip_ns > 0 {
            crate::telemetry::metrics::record_shm_round_trip(s.round_trip_ns as f64 * 1e-9);
        }
        let span = tracing::trace_span!(
            parent: &self.session.span,
            "bridge",
            session = %self.session.id,
            seq = self.step,
            plant = %self.plant,
            plant_seq = s.seq,
            round_trip_ns = s.round_trip_ns
        );
        let _entered = span.enter();
        self.follow_company();
        let reply = match self.lease.as_mut() {
            Some(lease) => {
                self.session
                    .tick_lent(lease, self.step, q.clone(), self.target.clone())?
            }
            None => spin_then_block(
                &self.rt,
                self.session.tick(self.step, q.clone(), self.target.clone()),
            )?,
        };
        drop(_entered);
        self.session.touch();
        let out = Reply {
            control: if reply.reached {
                vec![0.0; reply.control.len()]
            } else {
                reply.control.clone()
            },
            reached: reply.reached,
            finish: reply.reached,
            distance: reply.distance,
            layers_ns: reply.timings_ns,
        };
        self.prev = Some((q.clone(), out.control.clone(), s.time, reply.distance_to_go));
        let step = DriveStep {
            step: self.step,
            time: s.time,
            state: q,
            reply,
            shm_round_trip_ns: s.round_trip_ns,
            shm_published_ns: s.timestamp_ns,
        };
        self.step += 1;
        self.watch.push(step, out.finish);
        Ok(out)
    }
}

/// Steps for the watching stream, handed to it in batches: waking the stream's task (and
/// tonic's encoder and the socket behind it) once per step competes with the loop for the cores
/// at kilohertz rates, while the watcher gains nothing from seeing a step sooner than a
/// millisecond. A batch leaves when a millisecond has passed since the last one (so a slow plant's
/// every step goes out at once), at [`WATCH_BATCH`] steps, on the last step, and when the link
/// ends (drop).
struct Watch {
    tx: mpsc::Sender<Vec<DriveStep>>,
    pending: Vec<DriveStep>,
    last_flush: Option<std::time::Instant>,
    skipped: Arc<AtomicU64>,
    /// The last batch when the channel was full: the bridge thread never waits for a watcher
    /// (one that stopped reading would wedge it), and the drive collects this at the end.
    last: Arc<Mutex<Option<Vec<DriveStep>>>>,
}

/// Most steps in one batch for the watching stream.
const WATCH_BATCH: usize = 64;
/// Longest a step waits for its batch (while the plant keeps publishing).
const WATCH_FLUSH: std::time::Duration = std::time::Duration::from_millis(1);

impl Watch {
    fn push(&mut self, step: DriveStep, last: bool) {
        self.pending.push(step);
        if last {
            // the last step is never skipped: sent now, or kept for the drive to collect
            let batch = std::mem::take(&mut self.pending);
            if let Err(mpsc::error::TrySendError::Full(batch)) = self.tx.try_send(batch) {
                *self.last.lock().unwrap_or_else(|p| p.into_inner()) = Some(batch);
            }
        } else if self.pending.len() >= WATCH_BATCH
            || self.last_flush.is_none_or(|t| t.elapsed() >= WATCH_FLUSH)
        {
            self.flush();
        }
    }

    fn flush(&mut self) {
        if self.pending.is_empty() {
            return;
        }
        self.last_flush = Some(std::time::Instant::now());
        let batch = std::mem::take(&mut self.pending);
        if let Err(e) = self.tx.try_send(batch) {
            let lost = match e {
                mpsc::error::TrySendError::Full(b) | mpsc::error::TrySendError::Closed(b) => b,
            };
            self.skipped.fetch_add(lost.len() as u64, Ordering::Relaxed);
        }
    }
}

impl Drop for Watch {
    fn drop(&mut self) {
        self.flush();
    }
}

impl ControlHandler for SessionHandler {
    fn on_state(&mut self, s: &PlantState) -> Result<Reply, HandlerError> {
        self.answer(s).map_err(|e| self.fail(e))
    }
}

/// Runs `fut` to completion on this (non-runtime) thread: polls it, yielding the core between
/// polls, for up to [`SPIN`], then parks in `block_on`. A tick through the layer actors takes
/// tens of microseconds; parking the bridge thread for it would add the wake-up latency of a
/// sleeping thread (large on a VM) to every round trip.
fn spin_then_block<F: std::future::Future>(rt: &tokio::runtime::Handle, fut: F) -> F::Output {
    let mut fut = std::pin::pin!(fut);
    let mut cx = std::task::Context::from_waker(std::task::Waker::noop());
    let until = std::time::Instant::now() + SPIN;
    while std::time::Instant::now() < until {
        if let std::task::Poll::Ready(out) = fut.as_mut().poll(&mut cx) {
            return out;
        }
        std::thread::yield_now();
    }
    rt.block_on(fut)
}

/// How long the bridge thread polls a tick before parking.
const SPIN: std::time::Duration = std::time::Duration::from_micros(500);

/// Drives `plant` (a shared-memory plant process) towards `target` with `session`, handing the
/// steps to `emit` in batches (false: the listener left) until the target is reached (Ok), the
/// listener leaves (Ok, or when `gone` resolves), or an error.
#[allow(clippy::too_many_arguments)]
pub async fn drive<F, Fut>(
    session: Arc<Session>,
    plant: String,
    target: Vec<f64>,
    max_steps: u32,
    stall_window: usize,
    cfg: BridgeConfig,
    mut emit: F,
    gone: impl Future<Output = ()>,
) -> Result<(), ServiceError>
where
    F: FnMut(Vec<DriveStep>) -> Fut,
    Fut: Future<Output = bool>,
{
    let h_min = session.h_min();
    let (steps_tx, mut steps_rx) = mpsc::channel(1024);
    let error = Arc::new(Mutex::new(None));
    let skipped = Arc::new(AtomicU64::new(0));
    let last_batch = Arc::new(Mutex::new(None));
    let handler = SessionHandler {
        session: session.clone(),
        rt: tokio::runtime::Handle::current(),
        lease: None,
        plant: plant.clone(),
        target,
        watch: Watch {
            tx: steps_tx,
            pending: Vec::with_capacity(WATCH_BATCH),
            last_flush: None,
            skipped: skipped.clone(),
            last: last_batch.clone(),
        },
        error: error.clone(),
        monitor: LoopMonitor::new(stall_window, 0.01 * h_min),
        prev: None,
        step: 0,
        max_steps,
    };
    let name = plant.clone();
    let mut link =
        tokio::task::spawn_blocking(move || PlantLink::attach_with_handler(&name, cfg, handler))
            .await
            .map_err(|e| ServiceError::Internal(format!("attaching to a plant: {e}")))??;
    tracing::info!(session = %session.id, plant = %plant, pid = link.info().pid, "attached to a shared-memory plant");
    let taken = |error: &Mutex<Option<ServiceError>>| {
        error.lock().unwrap_or_else(|p| p.into_inner()).take()
    };
    // a batch up to the step that reached the target, and whether the listener is still there
    let mut forward = |batch: Vec<DriveStep>| {
        let last = batch.iter().position(|s| s.reply.reached);
        let batch = match last {
            Some(i) => batch.into_iter().take(i + 1).collect(),
            None => batch,
        };
        let sent = emit(batch);
        async move { (sent.await, last.is_some()) }
    };
    let mut gone = std::pin::pin!(gone);
    // the handler's channel closes when the link's thread ends; the link's last event (fault or
    // finish) says why, so keep reading that
    let mut handler_gone = false;
    // one timer for the whole drive, not one per batch
    let mut stuck_check = tokio::time::interval(cfg.fault_timeout);
    stuck_check.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
    let result = loop {
        tokio::select! {
            biased;
            batch = steps_rx.recv(), if !handler_gone => {
                let Some(batch) = batch else {
                    handler_gone = true;
                    continue;
                };
                match tokio::select! {
                    r = forward(batch) => Ok(r),
                    _ = session.cancel.cancelled() => Err(ServiceError::SessionClosed(session.id.clone())),
                } {
                    Ok((true, false)) => {}
                    // the target is reached, or the listener went away
                    Ok(_) => break Ok(()),
                    Err(e) => break Err(e),
                }
            }
            ev = link.recv() => match ev {
                Some(LinkEvent::Finished { .. }) | None => {
                    // the reached step is already queued: forward what is left
                    while let Ok(batch) = steps_rx.try_recv() {
                        if !forward(batch).await.0 {
                            break;
                        }
                    }
                    let kept = last_batch.lock().unwrap_or_else(|p| p.into_inner()).take();
                    if let Some(batch) = kept {
                        forward(batch).await;
                    }
                    break match taken(&error) {
                        Some(e) => Err(e),
                        None => Ok(()),
                    };
                }
                Some(LinkEvent::Fault(f)) => {
                    while let Ok(batch) = steps_rx.try_recv() {
                        if !forward(batch).await.0 {
                            break;
                        }
                    }
                    break Err(taken(&error).unwrap_or_else(|| f.into()));
                }
                Some(_) => {}
            },
            _ = &mut gone => break Ok(()),
            _ = session.cancel.cancelled() => break Err(ServiceError::SessionClosed(session.id.clone())),
            // a bridge thread stuck in a call never sends its last event: end the drive without it
            _ = stuck_check.tick() => {
                if link.wedged(cfg.wedge_timeout()) {
                    break Err(ShmError::LinkStuck {
                        name: plant.clone(),
                        waited: cfg.wedge_timeout(),
                    }
                    .into());
                }
            }
        }
    };
    let skipped = skipped.load(Ordering::Relaxed);
    tracing::info!(session = %session.id, plant = %plant, skipped, ok = result.is_ok(), "detached from the shared-memory plant");
    // joining the link's threads takes up to one liveness interval, not on a runtime worker; a
    // stuck thread is left to end by itself rather than holding the drive's answer back
    let join = tokio::task::spawn_blocking(move || drop(link));
    if tokio::time::timeout(cfg.wedge_timeout(), join)
        .await
        .is_err()
    {
        tracing::warn!(session = %session.id, plant = %plant, "the plant link's threads did not stop; left to end by themselves");
    }
    result
}

/// Movements of a shared-memory plant process: reset to a random free state, apply one random
/// control for about one lattice spacing of travel, observe where it went.
struct ShmSource {
    name: String,
    link: PlantLink,
    sender: ControlSender,
    last: PlantState,
    wait: Duration,
}

/// Most plant steps one babbling control is held for.
const MAX_HOLD_STEPS: usize = 1000;

impl ShmSource {
    fn attach(name: &str, cfg: BridgeConfig, session: &Session) -> Result<ShmSource, ServiceError> {
        let link = PlantLink::attach(name, cfg)?;
        let info = link.info().clone();
        if info.dim != session.net.disc.dim() || info.controls != session.net.plant.controls() {
            return Err(ServiceError::invalid(format!(
                "plant {name:?} has {} states and {} controls; session {} has {} and {}",
                info.dim,
                info.controls,
                session.id,
                session.net.disc.dim(),
                session.net.plant.controls()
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
}

impl MovementSource for ShmSource {
    fn movement(
        &mut self,
        rng: &mut Rng,
        session: &Session,
        amplitude: f64,
    ) -> Result<Movement, ServiceError> {
        let disc = session.net.disc.as_ref();
        let world = session.world();
        let (lo, up) = (disc.lower(), disc.upper());
        let mut before = None;
        for _ in 0..crate::model::learning::MAX_DRAWS {
            let q: Vec<f64> = (0..disc.dim()).map(|a| rng.range(lo[a], up[a])).collect();
            if !world.obstacles.contains(&q) {
                before = Some(q);
                break;
            }
        }
        let before = before.ok_or_else(|| {
            ServiceError::invalid("babbling: no random state in free space was found")
        })?;
        let u: Vec<f64> = (0..session.net.plant.controls())
            .map(|_| rng.range(-amplitude, amplitude))
            .collect();
        self.sender.reset(self.last.seq, &before)?;
        let s1 = self.next_state(self.last.seq)?;
        self.last = s1;
        // hold the control for about one smallest spacing at unit speed, as model babbling does
        let h = disc.spacing().iter().cloned().fold(f64::INFINITY, f64::min);
        for _ in 0..MAX_HOLD_STEPS {
            let t = self.last.time;
            self.sender.send(self.last.seq, &u)?;
            self.last = self.next_state(self.last.seq)?;
            // a movement is timed by the plant's clock: one that stands still or is not a
            // number would make the velocity infinite and poison the weights
            if !(self.last.time > t && self.last.time.is_finite()) {
                return Err(ServiceError::PlantUnavailable(format!(
                    "plant {:?}'s clock did not advance (time {} after {t}): its movements \
                     cannot be learned from",
                    self.name, self.last.time
                )));
            }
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

/// A [`SourceFactory`] for `Learn` against the plant process `name`: it attaches on the
/// babbling thread, repositions the plant before each sample (the simulator's reset) and applies
/// one random control for about one spacing of travel.
pub fn babbling_source(name: String, cfg: BridgeConfig) -> SourceFactory {
    Box::new(move |session: &Session| {
        ShmSource::attach(&name, cfg, session).map(|s| Box::new(s) as Box<dyn MovementSource>)
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn step(k: u64, reached: bool) -> DriveStep {
        DriveStep {
            step: k,
            time: 0.0,
            state: vec![],
            reply: crate::layers::TickReply {
                seq: k,
                control: vec![],
                planned_velocity: vec![],
                distance: 0.0,
                distance_to_go: 0.0,
                reached,
                stalled: false,
                timings_ns: [0; 3],
                solve: crate::model::relax::SolveStats::new("none", 0, 0.0),
            },
            shm_round_trip_ns: 0,
            shm_published_ns: 0,
        }
    }

    fn watch(capacity: usize) -> (Watch, mpsc::Receiver<Vec<DriveStep>>) {
        let (tx, rx) = mpsc::channel(capacity);
        let w = Watch {
            tx,
            pending: Vec::new(),
            last_flush: None,
            skipped: Arc::new(AtomicU64::new(0)),
            last: Arc::new(Mutex::new(None)),
        };
        (w, rx)
    }

    #[test]
    fn watched_steps_arrive_in_order_batched_and_the_rest_on_drop() {
        let (mut w, mut rx) = watch(1024);
        for k in 0..200 {
            w.push(step(k, false), false);
        }
        // the first step goes at once (nothing sent yet), the others at most WATCH_BATCH apart
        let first = rx.try_recv().unwrap();
        assert_eq!(first.len(), 1);
        let skipped = w.skipped.clone();
        drop(w);
        let mut got: Vec<u64> = first.iter().map(|s| s.step).collect();
        while let Ok(b) = rx.try_recv() {
            assert!(!b.is_empty() && b.len() <= WATCH_BATCH);
            got.extend(b.iter().map(|s| s.step));
        }
        assert_eq!(got, (0..200).collect::<Vec<_>>());
        assert_eq!(skipped.load(Ordering::Relaxed), 0);
    }

    #[test]
    fn a_full_watcher_skips_steps_but_never_the_last() {
        let (mut w, mut rx) = watch(1);
        for k in 0..(3 * WATCH_BATCH as u64) {
            w.push(step(k, false), false);
        }
        let skipped = w.skipped.load(Ordering::Relaxed);
        assert!(skipped > 0, "a channel of one batch must overflow");
        let seen = rx.try_recv().unwrap();
        let last = 3 * WATCH_BATCH as u64;
        w.push(step(last, true), true);
        let tail = rx.try_recv().unwrap();
        assert_eq!(tail.last().unwrap().step, last);
        assert_eq!(
            seen.len() as u64 + tail.len() as u64 + w.skipped.load(Ordering::Relaxed),
            last + 1,
            "every step is either watched or counted as skipped"
        );
    }

    #[test]
    fn a_watcher_that_stopped_reading_never_blocks_the_bridge() {
        // the channel is full and nobody reads it: the last step must not wait for room
        let (mut w, rx) = watch(1);
        w.push(step(0, false), false);
        let (done_tx, done_rx) = std::sync::mpsc::channel();
        let last = w.last.clone();
        let bridge = std::thread::spawn(move || {
            w.push(step(1, true), true);
            let _ = done_tx.send(());
            w
        });
        done_rx
            .recv_timeout(std::time::Duration::from_secs(10))
            .expect("the bridge thread returned from the last step");
        let w = bridge.join().unwrap();
        let kept = last.lock().unwrap().take().expect("the last step is kept");
        assert_eq!(kept.last().unwrap().step, 1);
        drop((w, rx));
    }
}
