//! The plant simulator process (`neuropilot plant`): integrates a plant with RK4, publishes its
//! state over shared memory and applies the control vectors that come back.
//!
//! **Lock-step** (default): the plant publishes state `seq = k` and integrates one `dt` only when
//! the control answering `k` arrives, so a run is reproducible whatever the machine's load.
//! **Real time** (`--rate HZ`): one `dt` per `1/HZ` seconds with the latest control received.
//! In both modes a heartbeat repeats the current state (flag [`status::HEARTBEAT`]) while nothing
//! else is published, so the controller side can tell a waiting plant from a dead one; when no
//! control has arrived for `controller_timeout` the plant holds still (zero control, flag
//! [`status::HOLDING`]; in real time it also holds until the first control arrives). All waiting is on an iceoryx2 event (`…/to_plant`) with a timeout: no
//! busy polling.
//!
//! At start the process removes the stale resources of dead iceoryx2 nodes (a plant or server
//! killed earlier) and refuses to run when a live plant already has the name.

use super::error::ShmError;
use super::stats::LatencyStats;
use super::wire::{self, status, ControlMsg, PlantState, ServiceNames, MAX_CONTROLS, MAX_DIM};
use crate::model::plant::{rk4_step, LinearPlant, Plant, RotationPlant};
use iceoryx2::port::listener::ListenerWaitError;
use serde::Serialize;
use std::time::{Duration, Instant};

/// Which plant to simulate.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum PlantModel {
    /// The paper's linear plant f0 (2 states, 4 controls).
    Linear,
    /// The paper's rotation plant (Eq. 17) with this α_max.
    Rotation {
        /// α_max (the paper uses π/2).
        alpha_max: f64,
    },
}

impl PlantModel {
    /// The plant itself.
    pub fn build(&self) -> Result<Box<dyn Plant>, ShmError> {
        Ok(match *self {
            PlantModel::Linear => Box::new(LinearPlant::paper()),
            PlantModel::Rotation { alpha_max } => Box::new(RotationPlant::new(alpha_max)?),
        })
    }
}

/// Settings of a plant process.
#[derive(Debug, Clone, PartialEq)]
pub struct PlantConfig {
    /// The plant's name; service names derive from it.
    pub name: String,
    /// The model.
    pub model: PlantModel,
    /// Initial state.
    pub start: Vec<f64>,
    /// Integration step (simulated seconds).
    pub dt: f64,
    /// Real-time steps per second; `None` = lock-step.
    pub rate: Option<f64>,
    /// Silence of the controller after which the plant holds still.
    pub controller_timeout: Duration,
    /// Interval of heartbeats while nothing else is published.
    pub heartbeat: Duration,
    /// Exit after this many integration steps.
    pub max_steps: Option<u64>,
    /// Exit when a control carries the "reached" flag.
    pub exit_when_reached: bool,
    /// Record the round trip "state published → its control received" of every step.
    pub record_latency: bool,
    /// Lock-step only: after publishing a state while a controller is answering, poll for its
    /// control this long before sleeping on the event. A sleeping process (and, on a VM, its
    /// halted virtual CPU) takes tens of microseconds to wake once the controller's tick has run
    /// for a while; a bounded spin hides that, and costs CPU only while a controller is active
    /// (at idle the plant sleeps as before). Zero = always sleep.
    pub spin: Duration,
}

impl PlantConfig {
    /// Defaults around the required fields.
    pub fn new(name: &str, model: PlantModel, start: Vec<f64>, dt: f64) -> Self {
        PlantConfig {
            name: name.to_string(),
            model,
            start,
            dt,
            rate: None,
            controller_timeout: wire::DEFAULT_CONTROLLER_TIMEOUT,
            heartbeat: wire::DEFAULT_HEARTBEAT,
            max_steps: None,
            exit_when_reached: false,
            record_latency: false,
            spin: Duration::from_micros(500),
        }
    }

    fn validate(&self, plant: &dyn Plant) -> Result<(), ShmError> {
        wire::validate_name(&self.name)?;
        let inv = |what: &str, reason: String| {
            Err(ShmError::Invalid {
                what: what.into(),
                reason,
            })
        };
        if plant.dim() > MAX_DIM || plant.controls() > MAX_CONTROLS {
            return inv(
                "plant",
                format!(
                    "{} states / {} controls; at most {MAX_DIM} / {MAX_CONTROLS} fit the payload",
                    plant.dim(),
                    plant.controls()
                ),
            );
        }
        if self.start.len() != plant.dim() {
            return Err(ShmError::Dimension {
                what: "start".into(),
                max: plant.dim(),
                got: self.start.len(),
            });
        }
        if self.start.iter().any(|x| !x.is_finite()) {
            return inv("start", format!("{:?} is not finite", self.start));
        }
        if !(self.dt.is_finite() && self.dt > 0.0) {
            return inv(
                "dt",
                format!("{} must be a positive number of seconds", self.dt),
            );
        }
        if let Some(r) = self.rate {
            if !(r.is_finite() && r > 0.0 && r <= 1e6) {
                return inv("rate", format!("{r} must be in (0, 1e6] Hz"));
            }
        }
        if self.heartbeat.is_zero() || self.controller_timeout.is_zero() {
            return inv(
                "timeouts",
                "heartbeat and controller timeout must be positive".into(),
            );
        }
        Ok(())
    }
}

/// Why the plant process ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum PlantExit {
    /// The step budget was spent.
    MaxSteps,
    /// A control said "reached" and `exit_when_reached` was set.
    Reached,
    /// SIGINT or SIGTERM.
    Signal,
}

/// What the plant process reports when it ends (printed as JSON by the command).
#[derive(Debug, Clone, Serialize)]
pub struct PlantReport {
    /// The plant's name.
    pub name: String,
    /// The model's description.
    pub model: String,
    /// Lock-step or real time.
    pub mode: String,
    /// Why it ended.
    pub exit: PlantExit,
    /// Integration steps taken.
    pub steps: u64,
    /// Simulated time at the end.
    pub time: f64,
    /// Final state.
    pub state: Vec<f64>,
    /// Controls applied (answers to a published state).
    pub controls_applied: u64,
    /// Controls ignored (stale sequence number or wrong dimension).
    pub controls_ignored: u64,
    /// Resets received ([`wire::flags::RESET`]).
    pub resets: u64,
    /// Raw pings echoed (bench).
    pub pings: u64,
    /// Heartbeats published.
    pub heartbeats: u64,
    /// Wall time from the first control to the end, seconds.
    pub active_seconds: f64,
    /// Steps per wall-clock second over `active_seconds`.
    pub loop_hz: f64,
    /// Round trips "state published → its control received" (when recorded).
    pub round_trip: Option<LatencyStats>,
    /// Dead iceoryx2 nodes whose stale resources were removed at start.
    pub stale_nodes_removed: u64,
}

/// Runs a plant process until its step budget is spent, it is told the target is reached (with
/// `exit_when_reached`) or it receives SIGINT/SIGTERM.
pub fn run_plant(cfg: &PlantConfig) -> Result<PlantReport, ShmError> {
    let plant = cfg.model.build()?;
    cfg.validate(plant.as_ref())?;
    let names = ServiceNames::new(&cfg.name)?;
    let node = wire::create_node(&names.plant_node, true)?;
    let cleanup = node.try_cleanup_dead_nodes();
    let me = std::process::id();
    if let Some(pid) = wire::live_nodes_named(&names.plant_node)?
        .into_iter()
        .find(|&p| p != me)
    {
        return Err(ShmError::PlantAlreadyRunning {
            name: cfg.name.clone(),
            pid,
        });
    }
    let state_pub = wire::publisher::<PlantState>(&node, &names.state)?;
    let wake_ctrl = wire::notifier(&node, &names.from_plant)?;
    let control_sub = wire::subscriber::<ControlMsg>(&node, &names.control)?;
    let ping_sub = wire::subscriber::<PlantState>(&node, &names.ping)?;
    let pong_pub = wire::publisher::<PlantState>(&node, &names.pong)?;
    let listener = wire::listener(&node, &names.to_plant)?;

    let (n, m) = (plant.dim(), plant.controls());
    let mut msg = PlantState {
        pid: me,
        dim: n as u32,
        controls: m as u32,
        ..PlantState::ZERO
    };
    msg.state[..n].copy_from_slice(&cfg.start);
    let mut q = cfg.start.clone();
    let mut next = vec![0.0; n];
    let zero = vec![0.0; m];
    let mut u = zero.clone();
    let mut report = PlantReport {
        name: cfg.name.clone(),
        model: plant.describe(),
        mode: match cfg.rate {
            None => "lock-step".into(),
            Some(r) => format!("real-time {r} Hz"),
        },
        exit: PlantExit::Signal,
        steps: 0,
        time: 0.0,
        state: q.clone(),
        controls_applied: 0,
        controls_ignored: 0,
        resets: 0,
        pings: 0,
        heartbeats: 0,
        active_seconds: 0.0,
        loop_hz: 0.0,
        round_trip: None,
        stale_nodes_removed: cleanup.cleanups,
    };
    let mut rtt = Vec::new();
    let period = cfg.rate.map(|r| Duration::from_secs_f64(1.0 / r));
    let started = Instant::now();
    let mut last_heard = started; // the controller's last control (start counts as heard)
    let mut first_control: Option<Instant> = None;
    let mut published_at = Instant::now();
    let mut next_step = period.map(|p| started + p);
    let mut have_control = false;

    eprintln!(
        "neuropilot plant {:?}: {} ({}), pid {me}, services neuropilot/{}/*, {} stale node(s) removed",
        cfg.name, report.model, report.mode, cfg.name, cleanup.cleanups
    );
    let publish = |msg: &mut PlantState, at: &mut Instant| -> Result<(), ShmError> {
        msg.timestamp_ns = wire::monotonic_ns();
        *at = Instant::now();
        wire::send(&state_pub, &wake_ctrl, wire::EVENT_STATE, *msg)
    };
    publish(&mut msg, &mut published_at)?;

    let exit = 'run: loop {
        let now = Instant::now();
        let mut deadline = published_at + cfg.heartbeat;
        if let Some(t) = next_step {
            deadline = deadline.min(t);
        }
        if have_control {
            // wake when the controller's silence turns into "holding"
            let hold_at = last_heard + cfg.controller_timeout;
            if hold_at > now {
                deadline = deadline.min(hold_at);
            }
        }
        let wait = deadline.saturating_duration_since(now);
        let mut woke = false;
        if have_control && period.is_none() && !cfg.spin.is_zero() && !wait.is_zero() {
            let until = now + cfg.spin.min(wait);
            while !woke && Instant::now() < until {
                match listener.try_wait(|_| woke = true) {
                    Ok(_) => {}
                    Err(e) => return Err(wire::ipc_err("polling for a control", e)),
                }
                // yield rather than burn: on a loaded machine the controller gets the core
                std::thread::yield_now();
            }
        }
        if woke {
        } else if !wait.is_zero() {
            match listener.timed_wait(|_| {}, wait) {
                Ok(_) | Err(ListenerWaitError::InterruptSignal) => {}
                Err(e) => return Err(wire::ipc_err("waiting for a control", e)),
            }
        } else {
            let _ = listener.try_wait(|_| {});
        }
        if node.wait(Duration::ZERO).is_err() {
            break 'run PlantExit::Signal;
        }
        while let Some(p) = ping_sub
            .receive()
            .map_err(|e| wire::ipc_err("receiving a ping", e))?
        {
            wire::send(&pong_pub, &wake_ctrl, wire::EVENT_PONG, *p)?;
            report.pings += 1;
        }
        // the latest control answering the current state (lock-step) or any (real time)
        let mut fresh: Option<ControlMsg> = None;
        while let Some(c) = control_sub
            .receive()
            .map_err(|e| wire::ipc_err("receiving a control", e))?
        {
            let c = *c;
            let expected = if c.flags & wire::flags::RESET != 0 {
                n
            } else {
                m
            };
            let usable = c.dim as usize == expected
                && c.control().iter().all(|x| x.is_finite())
                && (period.is_some() || c.seq == msg.seq);
            if usable {
                fresh = Some(c);
            } else {
                report.controls_ignored += 1;
            }
        }
        let now = Instant::now();
        if let Some(c) = fresh {
            if c.seq == msg.seq {
                let ns = (now - published_at).as_nanos() as u64;
                msg.round_trip_ns = ns;
                if cfg.record_latency {
                    rtt.push(ns);
                }
            }
            last_heard = now;
            first_control.get_or_insert(now);
            if c.flags & wire::flags::RESET != 0 {
                // the simulator's reset: jump to the given state, publish it as the next step
                q.copy_from_slice(c.control());
                u.copy_from_slice(&zero);
                have_control = true;
                report.resets += 1;
                msg.seq += 1;
                msg.state[..n].copy_from_slice(&q);
                msg.status = 0;
                publish(&mut msg, &mut published_at)?;
                continue 'run;
            }
            u.copy_from_slice(c.control());
            have_control = true;
            report.controls_applied += 1;
            if cfg.exit_when_reached && c.flags & wire::flags::REACHED != 0 {
                break 'run PlantExit::Reached;
            }
        }
        if have_control && now - last_heard > cfg.controller_timeout {
            have_control = false;
            u.copy_from_slice(&zero);
        }
        let step_now = match next_step {
            None => fresh.is_some(),
            Some(t) => now >= t,
        };
        if step_now {
            let applied = if have_control { &u } else { &zero };
            rk4_step(plant.as_ref(), &q, applied, cfg.dt, &mut next);
            std::mem::swap(&mut q, &mut next);
            report.steps += 1;
            msg.seq += 1;
            msg.time += cfg.dt;
            msg.state[..n].copy_from_slice(&q);
            if let (Some(t), Some(p)) = (next_step.as_mut(), period) {
                *t += p;
                if *t < now {
                    *t = now + p; // fell behind: do not try to catch up in a burst
                }
            }
            msg.status = if have_control { 0 } else { status::HOLDING };
            publish(&mut msg, &mut published_at)?;
            if cfg.max_steps.is_some_and(|k| report.steps >= k) {
                break 'run PlantExit::MaxSteps;
            }
        } else if now - published_at >= cfg.heartbeat {
            let silent = now - last_heard > cfg.controller_timeout;
            msg.status = status::HEARTBEAT | if silent { status::HOLDING } else { 0 };
            publish(&mut msg, &mut published_at)?;
            report.heartbeats += 1;
        }
    };
    msg.status = status::STOPPING;
    let _ = publish(&mut msg, &mut published_at);
    report.exit = exit;
    report.time = msg.time;
    report.state = q;
    if let Some(t0) = first_control {
        report.active_seconds = t0.elapsed().as_secs_f64();
        if report.active_seconds > 0.0 {
            report.loop_hz = report.steps as f64 / report.active_seconds;
        }
    }
    if cfg.record_latency {
        report.round_trip = Some(LatencyStats::from_ns(&rtt));
    }
    Ok(report)
}

/// Parses `"x,y,…"` into numbers.
pub fn parse_vector(what: &str, s: &str) -> Result<Vec<f64>, ShmError> {
    s.split(',')
        .map(|p| {
            p.trim().parse::<f64>().map_err(|e| ShmError::Invalid {
                what: what.into(),
                reason: format!("{s:?}: {e}"),
            })
        })
        .collect()
}
