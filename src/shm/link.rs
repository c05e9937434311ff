//! The bridge between async code and a shared-memory plant.
//!
//! iceoryx2 has no async API and its `ipc` ports are not `Send`, so every port lives on a thread
//! of its own that sleeps on an iceoryx2 event (`Listener::timed_wait`) or a channel and wakes
//! only when something arrives, or at the liveness interval to check on a silent plant: no busy
//! spinning. The async side talks to those threads through bounded channels.
//!
//! Three ways to attach to a plant (all give a [`PlantLink`] whose [`LinkEvent`]s arrive on a
//! bounded tokio channel):
//!
//! - [`PlantLink::attach`]: the plant's states come out as [`LinkEvent::State`]; the async side
//!   answers each with [`ControlSender::send`] (a second thread owns the control publisher).
//! - [`PlantLink::attach_with_handler`]: the hot path stays in shared memory: each state is
//!   answered on the receiving thread by a [`ControlHandler`] (e.g. [`ControllerHandler`] around a
//!   [`Controller`]); the async side only watches the [`LinkEvent::Step`]s (dropped, and counted,
//!   when the watcher lags, so a slow watcher never slows the loop).
//! - [`PlantLink::observe`]: watch only, never command.
//!
//! One commanding link per plant ([`ShmError::PlantBusy`] otherwise); observers need none. A
//! handler runs on a plain thread, not a runtime worker, so it may block on channels to async
//! actors (`blocking_send` / `blocking_recv`). Dropping a link joins its threads, which takes up
//! to one liveness interval.
//!
//! **Faults.** When no state (not even a heartbeat) has arrived for [`BridgeConfig::liveness_interval`],
//! the link asks iceoryx2 whether the plant's node is still alive (dead-node detection, by node
//! name and process id); a dead or vanished node ends the link with
//! [`ShmError::PlantDied`]. A plant that is alive but publishes nothing for
//! [`BridgeConfig::fault_timeout`] ends it with [`ShmError::PlantSilent`]; one that announces its
//! exit, with [`ShmError::PlantStopped`]. So a killed plant is noticed within about the liveness
//! interval, any fault within the fault timeout. After a fault the link sends no further command
//! (its threads are gone) and reports [`LinkEvent::Fault`] last; attaching again works as soon as
//! a plant of that name publishes again.

use super::error::ShmError;
use super::wire::{
    self, flags, status, ControlMsg, NodeLiveness, PlantState, ServiceNames, MAX_CONTROLS,
};
use crate::model::closed_loop::Controller;
use iceoryx2::port::listener::ListenerWaitError;
use iceoryx2::prelude::PortFactory;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{mpsc as std_mpsc, Arc};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};
use tokio::sync::mpsc;

/// The default bound on a control's norm (`runtime.shm_max_control_norm`).
pub const DEFAULT_MAX_CONTROL_NORM: f64 = crate::service::config::DEFAULT_SHM_MAX_CONTROL_NORM;

/// `control` scaled down to norm `max` when it is longer (`None`: it is within the bound).
pub fn bound_control(control: &[f64], max: f64) -> Option<Vec<f64>> {
    let norm = control.iter().map(|u| u * u).sum::<f64>().sqrt();
    // a non-finite control is refused where the message is made, not scaled
    (norm.is_finite() && norm > max).then(|| control.iter().map(|u| u * (max / norm)).collect())
}

/// Settings of a link.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BridgeConfig {
    /// A plant that publishes nothing for this long is reported as [`ShmError::PlantSilent`].
    pub fault_timeout: Duration,
    /// After this long without a state the link checks whether the plant's node is alive.
    pub liveness_interval: Duration,
    /// How long [`PlantLink::attach`] waits for the plant's first state.
    pub attach_timeout: Duration,
    /// Capacity of the bounded channels.
    pub channel_capacity: usize,
    /// Largest Euclidean norm of a control sent to the plant: a larger one is scaled down to
    /// it (and counted, [`PlantLink::bounded_controls`]), so no controller error can command a
    /// real actuator without bound.
    pub max_control_norm: f64,
}

impl BridgeConfig {
    /// The settings of the service's `[runtime]` table.
    pub fn from_runtime(r: &crate::service::config::Runtime) -> Self {
        BridgeConfig {
            fault_timeout: Duration::from_millis(r.shm_fault_timeout_ms),
            liveness_interval: Duration::from_millis(r.shm_liveness_ms),
            attach_timeout: Duration::from_millis(r.shm_attach_timeout_ms),
            channel_capacity: 64,
            max_control_norm: r.shm_max_control_norm,
        }
    }
}

impl Default for BridgeConfig {
    fn default() -> Self {
        BridgeConfig {
            fault_timeout: Duration::from_millis(500),
            liveness_interval: Duration::from_millis(50),
            attach_timeout: Duration::from_secs(3),
            channel_capacity: 1024,
            max_control_norm: DEFAULT_MAX_CONTROL_NORM,
        }
    }
}

impl BridgeConfig {
    /// A bridge thread that has not come round its loop for this long is stuck (inside a call
    /// to iceoryx2 or to the controller): the drive ends without it. Far longer than any wait
    /// the loop makes on its own, so that a slow but working tick is never taken for a stuck one.
    pub fn wedge_timeout(&self) -> Duration {
        self.attach_timeout + 10 * self.fault_timeout
    }

    fn validate(&self) -> Result<(), ShmError> {
        if self.liveness_interval.is_zero()
            || self.fault_timeout < self.liveness_interval
            || self.channel_capacity == 0
            || self.max_control_norm.is_nan()
            || self.max_control_norm <= 0.0
        {
            return Err(ShmError::Invalid {
                what: "bridge config".into(),
                reason: format!(
                    "{self:?}: need 0 < liveness interval ≤ fault timeout, a channel capacity and a positive control bound"
                ),
            });
        }
        Ok(())
    }
}

/// What the link learned from the plant's first state.
#[derive(Debug, Clone, PartialEq)]
pub struct PlantInfo {
    /// The plant's name.
    pub name: String,
    /// Its process id.
    pub pid: u32,
    /// State dimension.
    pub dim: usize,
    /// Control dimension.
    pub controls: usize,
    /// The first state received.
    pub first: PlantState,
}

/// What a [`ControlHandler`] answers to one state.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Reply {
    /// The control vector to send (the plant's control dimension).
    pub control: Vec<f64>,
    /// The target counts as reached (sent to the plant as [`flags::REACHED`]).
    pub reached: bool,
    /// Send this control, then end the link with [`LinkEvent::Finished`].
    pub finish: bool,
    /// Distance to the target (for watchers).
    pub distance: f64,
    /// Time in the discretizing, interneuron and control layers, nanoseconds.
    pub layers_ns: [u64; 3],
}

/// Why a [`ControlHandler`] could not answer a state: any error (`?` converts one, or a
/// message).
pub type HandlerError = Box<dyn std::error::Error + Send + Sync>;

/// Computes the control for each state on the bridge's own thread.
pub trait ControlHandler: Send + 'static {
    /// The reply to `state`; an error ends the link with [`ShmError::Controller`] (carrying its
    /// message) and sends nothing.
    fn on_state(&mut self, state: &PlantState) -> Result<Reply, HandlerError>;
}

impl<F: FnMut(&PlantState) -> Result<Reply, HandlerError> + Send + 'static> ControlHandler for F {
    fn on_state(&mut self, state: &PlantState) -> Result<Reply, HandlerError> {
        self(state)
    }
}

/// A [`Controller`] as a handler: one tick per state towards a fixed target; when the target is
/// reached it sends a zero control flagged "reached" and finishes.
pub struct ControllerHandler {
    controller: Controller,
    finish_when_reached: bool,
}

impl ControllerHandler {
    /// Drives towards `target` (checked against the controller's world).
    pub fn new(mut controller: Controller, target: &[f64]) -> Result<Self, ShmError> {
        controller.set_target(target)?;
        Ok(ControllerHandler {
            controller,
            finish_when_reached: true,
        })
    }

    /// Keep ticking after the target is reached (the plant then hovers at the target).
    pub fn keep_going(mut self) -> Self {
        self.finish_when_reached = false;
        self
    }

    /// The controller.
    pub fn controller_mut(&mut self) -> &mut Controller {
        &mut self.controller
    }
}

impl ControlHandler for ControllerHandler {
    fn on_state(&mut self, state: &PlantState) -> Result<Reply, HandlerError> {
        let tick = self.controller.tick(state.state(), None)?;
        let finish = tick.reached && self.finish_when_reached;
        Ok(Reply {
            control: if finish {
                vec![0.0; tick.control.len()]
            } else {
                tick.control
            },
            reached: tick.reached,
            finish,
            distance: tick.distance,
            layers_ns: [
                tick.discretizing.as_nanos() as u64,
                tick.interneuron.as_nanos() as u64,
                tick.control_time.as_nanos() as u64,
            ],
        })
    }
}

/// One step of a loop run by a handler on the bridge's thread.
#[derive(Debug, Clone, PartialEq)]
pub struct StepRecord {
    /// The state received.
    pub state: PlantState,
    /// The control sent back.
    pub control: ControlMsg,
    /// The handler's reply minus the control (reached, distance, layer timings).
    pub reached: bool,
    /// Distance to the target.
    pub distance: f64,
    /// Layer timings of the handler, nanoseconds.
    pub layers_ns: [u64; 3],
    /// Time the handler took, nanoseconds.
    pub handler_ns: u64,
}

/// What a link reports.
#[derive(Debug, Clone)]
pub enum LinkEvent {
    /// A new plant state to answer ([`PlantLink::attach`]) or to watch ([`PlantLink::observe`]).
    State(PlantState),
    /// A step answered by the handler ([`PlantLink::attach_with_handler`]).
    Step(Box<StepRecord>),
    /// The handler finished the run after `steps` answers; the link is closed.
    Finished {
        /// Controls sent.
        steps: u64,
    },
    /// The plant failed (or the handler did); the link is closed and sends nothing more.
    Fault(ShmError),
}

#[derive(Debug, Default)]
struct Shared {
    stop: AtomicBool,
    closed: AtomicBool,
    dropped: AtomicU64,
    sent: AtomicU64,
    /// Controls scaled down to the norm bound.
    bounded: AtomicU64,
    /// [`wire::monotonic_ns`] when the receiving thread last came round its loop (0: not yet).
    alive_ns: AtomicU64,
}

enum TxMsg {
    Control(ControlMsg),
}

/// Sends control vectors to the plant from async (or any) code ([`PlantLink::attach`] only).
#[derive(Clone)]
pub struct ControlSender {
    name: String,
    controls: usize,
    dim: usize,
    max_control_norm: f64,
    tx: std_mpsc::SyncSender<TxMsg>,
    shared: Arc<Shared>,
}

impl ControlSender {
    /// Queues the control answering state `seq` without blocking. Fails once the link is closed
    /// (a fault: no further commands), for a wrong dimension, or when the queue is full.
    pub fn send(&self, seq: u64, control: &[f64]) -> Result<(), ShmError> {
        self.send_flagged(seq, control, 0, 0)
    }

    /// Asks a simulator to jump to `state` ([`flags::RESET`]), answering state `seq`; the plant
    /// publishes `state` as its next step.
    pub fn reset(&self, seq: u64, state: &[f64]) -> Result<(), ShmError> {
        if state.len() != self.dim {
            return Err(ShmError::Dimension {
                what: "reset state".into(),
                max: self.dim,
                got: state.len(),
            });
        }
        self.queue(ControlMsg::new(seq, state, flags::RESET, 0)?)
    }

    fn queue(&self, msg: ControlMsg) -> Result<(), ShmError> {
        if self.shared.closed.load(Ordering::Acquire) {
            return Err(ShmError::LinkClosed {
                name: self.name.clone(),
            });
        }
        self.tx
            .try_send(TxMsg::Control(msg))
            .map_err(|_| ShmError::LinkClosed {
                name: self.name.clone(),
            })
    }

    /// As [`ControlSender::send`] with [`flags`] bits and the controller's compute time.
    pub fn send_flagged(
        &self,
        seq: u64,
        control: &[f64],
        flag_bits: u32,
        tick_ns: u64,
    ) -> Result<(), ShmError> {
        if self.shared.closed.load(Ordering::Acquire) {
            return Err(ShmError::LinkClosed {
                name: self.name.clone(),
            });
        }
        if control.len() != self.controls {
            return Err(ShmError::Dimension {
                what: "control".into(),
                max: self.controls,
                got: control.len(),
            });
        }
        let scaled = bound_control(control, self.max_control_norm);
        if scaled.is_some() {
            self.shared.bounded.fetch_add(1, Ordering::Relaxed);
        }
        let control = scaled.as_deref().unwrap_or(control);
        self.queue(ControlMsg::new(seq, control, flag_bits, tick_ns)?)
    }
}

/// An attached plant: events on a bounded channel, controls through a [`ControlSender`].
/// Dropping it stops its threads (within the liveness interval) and releases its ports.
pub struct PlantLink {
    info: PlantInfo,
    events: mpsc::Receiver<LinkEvent>,
    sender: Option<ControlSender>,
    shared: Arc<Shared>,
    threads: Vec<JoinHandle<()>>,
    runtime: Option<tokio::runtime::Runtime>,
}

#[derive(Clone, Copy, PartialEq)]
enum Mode {
    Forward,
    Observe,
}

impl PlantLink {
    /// Attaches to plant `name`: its states arrive as [`LinkEvent::State`], answer them with
    /// [`PlantLink::control_sender`]. Blocks until the plant's first state (or the attach
    /// timeout: [`ShmError::PlantNotFound`]); from async code call it in `spawn_blocking`.
    pub fn attach(name: &str, cfg: BridgeConfig) -> Result<PlantLink, ShmError> {
        Self::start(name, cfg, Some(Mode::Forward), None)
    }

    /// Attaches to plant `name` and answers every state with `handler` on the bridge's thread.
    pub fn attach_with_handler(
        name: &str,
        cfg: BridgeConfig,
        handler: impl ControlHandler,
    ) -> Result<PlantLink, ShmError> {
        Self::start(name, cfg, None, Some(Box::new(handler)))
    }

    /// Watches plant `name` without commanding it: every new state (and heartbeat) arrives as
    /// [`LinkEvent::State`].
    pub fn observe(name: &str, cfg: BridgeConfig) -> Result<PlantLink, ShmError> {
        Self::start(name, cfg, Some(Mode::Observe), None)
    }

    fn start(
        name: &str,
        cfg: BridgeConfig,
        mode: Option<Mode>,
        handler: Option<Box<dyn ControlHandler>>,
    ) -> Result<PlantLink, ShmError> {
        cfg.validate()?;
        let names = ServiceNames::new(name)?;
        let shared = Arc::new(Shared::default());
        let (ev_tx, ev_rx) = mpsc::channel(cfg.channel_capacity);
        let (ready_tx, ready_rx) = std_mpsc::sync_channel::<Result<PlantInfo, ShmError>>(1);
        let mut threads = vec![];
        let (ctl_tx, ctl_rx) = std_mpsc::sync_channel::<TxMsg>(cfg.channel_capacity);
        let forward = mode == Some(Mode::Forward);
        {
            let names = names.clone();
            let shared = shared.clone();
            let observe = mode == Some(Mode::Observe);
            threads.push(
                std::thread::Builder::new()
                    .name(format!("shm-rx-{name}"))
                    .spawn(move || rx_thread(names, cfg, shared, ev_tx, ready_tx, handler, observe))
                    .map_err(|e| wire::ipc_err("spawning the bridge thread", e))?,
            );
        }
        // the thread's own deadline counts from the end of its set-up, and opening a service
        // whose creator died half-way can keep iceoryx2 waiting: so the wait for the first
        // state is bounded here too, and a thread still setting up is left to end by itself
        let info = match ready_rx.recv_timeout(cfg.attach_timeout + cfg.liveness_interval) {
            Ok(Ok(info)) => info,
            Ok(Err(e)) => {
                for t in threads {
                    let _ = t.join();
                }
                return Err(e);
            }
            Err(std_mpsc::RecvTimeoutError::Timeout) => {
                shared.stop.store(true, Ordering::Release);
                shared.closed.store(true, Ordering::Release);
                return Err(ShmError::PlantNotFound {
                    name: name.to_string(),
                    waited: cfg.attach_timeout,
                });
            }
            Err(std_mpsc::RecvTimeoutError::Disconnected) => {
                return Err(ShmError::LinkClosed {
                    name: name.to_string(),
                })
            }
        };
        let mut sender = None;
        if forward {
            let names = names.clone();
            let shared2 = shared.clone();
            let (tx_ready, tx_ready_rx) = std_mpsc::sync_channel::<Result<(), ShmError>>(1);
            threads.push(
                std::thread::Builder::new()
                    .name(format!("shm-tx-{name}"))
                    .spawn(move || tx_thread(names, cfg, shared2, ctl_rx, tx_ready))
                    .map_err(|e| wire::ipc_err("spawning the bridge thread", e))?,
            );
            // the control publisher is made there: another controller holding the plant is
            // PlantBusy here, not a link that closes later
            let made = tx_ready_rx
                .recv_timeout(cfg.attach_timeout + cfg.liveness_interval)
                .unwrap_or_else(|_| {
                    Err(ShmError::LinkClosed {
                        name: name.to_string(),
                    })
                });
            if let Err(e) = made {
                shared.stop.store(true, Ordering::Release);
                shared.closed.store(true, Ordering::Release);
                return Err(e);
            }
            sender = Some(ControlSender {
                name: name.to_string(),
                controls: info.controls,
                dim: info.dim,
                max_control_norm: cfg.max_control_norm,
                tx: ctl_tx,
                shared: shared.clone(),
            });
        }
        Ok(PlantLink {
            info,
            events: ev_rx,
            sender,
            shared,
            threads,
            runtime: None,
        })
    }

    /// What the link learned about the plant.
    pub fn info(&self) -> &PlantInfo {
        &self.info
    }

    /// Whether the receiving thread has been stuck for at least `bound` (see
    /// [`BridgeConfig::wedge_timeout`]); a thread that ended is not stuck.
    pub fn wedged(&self, bound: Duration) -> bool {
        let alive = self.shared.alive_ns.load(Ordering::Acquire);
        !self.threads.iter().all(|t| t.is_finished())
            && wire::monotonic_ns().saturating_sub(alive) >= bound.as_nanos() as u64
    }

    /// The control sender ([`PlantLink::attach`] only).
    pub fn control_sender(&self) -> Option<ControlSender> {
        self.sender.clone()
    }

    /// The next event; `None` once the link is closed and all events were read.
    pub async fn recv(&mut self) -> Option<LinkEvent> {
        self.events.recv().await
    }

    /// The next event, waiting at most `timeout` (`Err` on timeout, `Ok(None)` when closed).
    /// For synchronous code: must not be called from within a tokio runtime.
    pub fn blocking_recv_timeout(
        &mut self,
        timeout: Duration,
    ) -> Result<Option<LinkEvent>, tokio::time::error::Elapsed> {
        if self.runtime.is_none() {
            self.runtime = Some(
                tokio::runtime::Builder::new_current_thread()
                    .enable_time()
                    .build()
                    .expect("a current-thread tokio runtime"),
            );
        }
        let rt = self.runtime.as_ref().expect("runtime");
        let events = &mut self.events;
        rt.block_on(async { tokio::time::timeout(timeout, events.recv()).await })
    }

    /// True once the link has ended (fault or finish): no further command is sent.
    pub fn is_closed(&self) -> bool {
        self.shared.closed.load(Ordering::Acquire)
    }

    /// Events dropped because the watcher did not keep up.
    pub fn dropped_events(&self) -> u64 {
        self.shared.dropped.load(Ordering::Relaxed)
    }

    /// Controls scaled down to `max_control_norm` before they were sent.
    pub fn bounded_controls(&self) -> u64 {
        self.shared.bounded.load(Ordering::Relaxed)
    }

    /// Control vectors sent to the plant so far.
    pub fn controls_sent(&self) -> u64 {
        self.shared.sent.load(Ordering::Relaxed)
    }
}

impl Drop for PlantLink {
    fn drop(&mut self) {
        let bounded = self.bounded_controls();
        if bounded > 0 {
            tracing::warn!(plant = %self.info.name, bounded, "controls scaled down to runtime.shm_max_control_norm");
        }
        self.shared.stop.store(true, Ordering::Release);
        self.shared.closed.store(true, Ordering::Release);
        self.events.close();
        self.sender = None;
        for t in self.threads.drain(..) {
            let _ = t.join();
        }
    }
}

fn rx_thread(
    names: ServiceNames,
    cfg: BridgeConfig,
    shared: Arc<Shared>,
    events: mpsc::Sender<LinkEvent>,
    ready: std_mpsc::SyncSender<Result<PlantInfo, ShmError>>,
    handler: Option<Box<dyn ControlHandler>>,
    observe: bool,
) {
    let commanding = !observe;
    let end = |e: Option<LinkEvent>| {
        shared.closed.store(true, Ordering::Release);
        if let Some(e) = e {
            let _ = events.blocking_send(e);
        }
    };
    let mut ready = Some(ready);
    shared
        .alive_ns
        .store(wire::monotonic_ns(), Ordering::Release);
    let setup = (|| {
        let node = wire::create_node(&format!("neuropilot-link/{}", names.plant), false)?;
        if commanding {
            // one commanding link per plant (the control service takes one publisher); a killed
            // server's stale publisher does not count
            node.try_cleanup_dead_nodes();
            let control = wire::pubsub::<ControlMsg>(&node, &names.control)?;
            // a quick refusal when another holds it; the publisher's creation below decides
            if control.dynamic_config().number_of_publishers() > 0 {
                return Err(ShmError::PlantBusy {
                    name: names.plant.clone(),
                });
            }
        }
        let sub = wire::subscriber::<PlantState>(&node, &names.state)?;
        let listener = wire::listener(&node, &names.from_plant)?;
        let ports = match handler.is_some() {
            true => Some((
                wire::control_publisher(&node, &names.control, &names.plant)?,
                wire::notifier(&node, &names.to_plant)?,
            )),
            false => None,
        };
        Ok::<_, ShmError>((node, sub, listener, ports))
    })();
    let (_node, sub, listener, ports) = match setup {
        Ok(s) => s,
        Err(e) => {
            shared.closed.store(true, Ordering::Release);
            if let Some(r) = ready.take() {
                let _ = r.send(Err(e));
            }
            return;
        }
    };
    let mut handler = handler;
    let attach_deadline = Instant::now() + cfg.attach_timeout;
    let mut info: Option<PlantInfo> = None;
    let mut last_seen = Instant::now();
    let mut last_check = Instant::now();
    let mut last_answered: Option<u64> = None;
    // when the control answering `last_answered` went out, and the newest state's sequence
    // number: a plant that was answered but publishes only heartbeats of that state is stalled
    let mut answered_at = Instant::now();
    let mut newest: Option<u64> = None;
    let mut last_forwarded: Option<u64> = None;
    let mut steps = 0u64;
    let fault = |f: ShmError| Some(LinkEvent::Fault(f));
    loop {
        shared
            .alive_ns
            .store(wire::monotonic_ns(), Ordering::Release);
        if shared.stop.load(Ordering::Acquire) {
            return end(None);
        }
        let wait = match &info {
            None => attach_deadline
                .saturating_duration_since(Instant::now())
                .min(cfg.liveness_interval),
            Some(_) => cfg.liveness_interval,
        };
        match listener.timed_wait(|_| {}, wait) {
            Ok(_) | Err(ListenerWaitError::InterruptSignal) => {}
            Err(e) => return end(fault(wire::ipc_err("waiting for a state", e))),
        }
        let mut pending: Option<PlantState> = None;
        loop {
            let s = match sub.receive() {
                Ok(Some(s)) => *s,
                Ok(None) => break,
                Err(e) => return end(fault(wire::ipc_err("receiving a state", e))),
            };
            shared
                .alive_ns
                .store(wire::monotonic_ns(), Ordering::Release);
            let now = Instant::now();
            let Some(i) = &info else {
                if s.has(status::STOPPING) {
                    continue;
                }
                if s.dim as usize > wire::MAX_DIM || s.controls as usize > MAX_CONTROLS {
                    continue;
                }
                let i = PlantInfo {
                    name: names.plant.clone(),
                    pid: s.pid,
                    dim: s.dim as usize,
                    controls: s.controls as usize,
                    first: s,
                };
                if let Some(r) = ready.take() {
                    let _ = r.send(Ok(i.clone()));
                }
                info = Some(i);
                last_seen = now;
                pending = Some(s);
                continue;
            };
            if s.pid != i.pid {
                return end(fault(ShmError::PlantReplaced {
                    name: names.plant.clone(),
                    old_pid: i.pid,
                    new_pid: s.pid,
                }));
            }
            last_seen = now;
            if s.has(status::STOPPING) {
                return end(fault(ShmError::PlantStopped {
                    name: names.plant.clone(),
                    pid: i.pid,
                }));
            }
            if observe {
                // watchers get every sample, not just the latest of a batch
                match events.try_send(LinkEvent::State(s)) {
                    Ok(()) => {}
                    Err(mpsc::error::TrySendError::Full(_)) => {
                        shared.dropped.fetch_add(1, Ordering::Relaxed);
                    }
                    Err(mpsc::error::TrySendError::Closed(_)) => return end(None),
                }
                continue;
            }
            pending = Some(s);
        }
        let now = Instant::now();
        let Some(i) = &info else {
            if now >= attach_deadline {
                shared.closed.store(true, Ordering::Release);
                if let Some(r) = ready.take() {
                    let _ = r.send(Err(ShmError::PlantNotFound {
                        name: names.plant.clone(),
                        waited: cfg.attach_timeout,
                    }));
                }
                return;
            }
            continue;
        };
        if let Some(s) = pending {
            newest = Some(s.seq);
            if let (Some(h), Some((publisher, notifier))) = (handler.as_mut(), ports.as_ref()) {
                if last_answered != Some(s.seq) {
                    let t0 = Instant::now();
                    let reply = match h.on_state(&s) {
                        Ok(r) => r,
                        Err(e) => return end(fault(ShmError::Controller(e.to_string()))),
                    };
                    let handler_ns = t0.elapsed().as_nanos() as u64;
                    if reply.control.len() != i.controls {
                        return end(fault(ShmError::Dimension {
                            what: "handler control".into(),
                            max: i.controls,
                            got: reply.control.len(),
                        }));
                    }
                    let bits = if reply.reached { flags::REACHED } else { 0 };
                    let scaled = bound_control(&reply.control, cfg.max_control_norm);
                    if scaled.is_some() {
                        shared.bounded.fetch_add(1, Ordering::Relaxed);
                    }
                    let control = scaled.as_deref().unwrap_or(&reply.control);
                    let msg = match ControlMsg::new(s.seq, control, bits, handler_ns) {
                        Ok(m) => m,
                        Err(e) => return end(fault(e)),
                    };
                    if let Err(e) = wire::send(publisher, notifier, wire::EVENT_CONTROL, msg) {
                        return end(fault(e));
                    }
                    last_answered = Some(s.seq);
                    answered_at = Instant::now();
                    steps += 1;
                    shared.sent.fetch_add(1, Ordering::Relaxed);
                    let rec = StepRecord {
                        state: s,
                        control: msg,
                        reached: reply.reached,
                        distance: reply.distance,
                        layers_ns: reply.layers_ns,
                        handler_ns,
                    };
                    if reply.finish {
                        let _ = events.blocking_send(LinkEvent::Step(Box::new(rec)));
                        return end(Some(LinkEvent::Finished { steps }));
                    }
                    if events.try_send(LinkEvent::Step(Box::new(rec))).is_err() {
                        shared.dropped.fetch_add(1, Ordering::Relaxed);
                    }
                }
            } else {
                // forward each sequence number once (the first state of an observer, too); a
                // state the channel had no room for is offered again with the next heartbeat
                if last_forwarded != Some(s.seq) || observe {
                    match events.try_send(LinkEvent::State(s)) {
                        Ok(()) => last_forwarded = Some(s.seq),
                        Err(mpsc::error::TrySendError::Full(_)) => {
                            shared.dropped.fetch_add(1, Ordering::Relaxed);
                        }
                        Err(mpsc::error::TrySendError::Closed(_)) => return end(None),
                    }
                }
            }
        }
        let silent = now.saturating_duration_since(last_seen);
        if silent >= cfg.liveness_interval && now - last_check >= cfg.liveness_interval {
            last_check = now;
            match wire::node_liveness(&names.plant_node, i.pid, true) {
                Ok(NodeLiveness::Alive) => {}
                Ok(NodeLiveness::Dead) | Ok(NodeLiveness::Gone) => {
                    return end(fault(ShmError::PlantDied {
                        name: names.plant.clone(),
                        pid: i.pid,
                        after: silent,
                    }))
                }
                Err(e) => return end(fault(e)),
            }
        }
        // answered, and nothing newer since: a plant waiting for a slow controller has a newer
        // state unanswered, so it is never taken for a stalled one
        if handler.is_some() && newest.is_some() && newest == last_answered {
            let waited = now.saturating_duration_since(answered_at);
            if waited >= cfg.fault_timeout {
                return end(fault(ShmError::PlantStalled {
                    name: names.plant.clone(),
                    pid: i.pid,
                    seq: newest.unwrap_or_default(),
                    waited,
                    bound: cfg.fault_timeout,
                }));
            }
        }
        if silent >= cfg.fault_timeout {
            return end(fault(ShmError::PlantSilent {
                name: names.plant.clone(),
                pid: i.pid,
                silent,
                bound: cfg.fault_timeout,
            }));
        }
    }
}

fn tx_thread(
    names: ServiceNames,
    cfg: BridgeConfig,
    shared: Arc<Shared>,
    rx: std_mpsc::Receiver<TxMsg>,
    ready: std_mpsc::SyncSender<Result<(), ShmError>>,
) {
    let ports = (|| {
        let node = wire::create_node(&format!("neuropilot-link-tx/{}", names.plant), false)?;
        let publisher = wire::control_publisher(&node, &names.control, &names.plant)?;
        let notifier = wire::notifier(&node, &names.to_plant)?;
        Ok::<_, ShmError>((node, publisher, notifier))
    })();
    let (_node, publisher, notifier) = match ports {
        Ok(p) => {
            let _ = ready.send(Ok(()));
            p
        }
        Err(e) => {
            shared.closed.store(true, Ordering::Release);
            let _ = ready.send(Err(e));
            return;
        }
    };
    loop {
        match rx.recv_timeout(cfg.liveness_interval) {
            Ok(TxMsg::Control(msg)) => {
                if shared.closed.load(Ordering::Acquire) {
                    continue; // after a fault: no further commands
                }
                let mut msg = msg;
                msg.timestamp_ns = wire::monotonic_ns();
                if wire::send(&publisher, &notifier, wire::EVENT_CONTROL, msg).is_ok() {
                    shared.sent.fetch_add(1, Ordering::Relaxed);
                }
            }
            Err(std_mpsc::RecvTimeoutError::Timeout) => {
                if shared.stop.load(Ordering::Acquire) || shared.closed.load(Ordering::Acquire) {
                    return;
                }
            }
            Err(std_mpsc::RecvTimeoutError::Disconnected) => return,
        }
    }
}
