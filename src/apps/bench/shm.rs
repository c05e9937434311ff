//! `neuropilot bench shm`: the round trip "plant publishes its state → the control vector arrives
//! at the plant" through the bridge, next to a raw iceoryx2 ping-pong between the same two
//! processes in the same run.
//!
//! One plant process (`neuropilot plant`, lock-step, the rotation plant) serves four phases:
//!
//! 1. **raw**: this process publishes a 112-byte payload on `…/ping` and wakes the plant with an
//!    event; the plant echoes it on `…/pong` and wakes us. Measured here, per ping.
//! 2. **bridge, no-op handler**: as 3 with a handler that answers zeros at once: the bridge's
//!    own transport cost, without the tick.
//! 3. **bridge, handler**: [`PlantLink::attach_with_handler`] with a prewired [`Controller`] on a
//!    k×k world ticking on the bridge's thread (no async hop in the loop).
//! 4. **bridge, channels**: [`PlantLink::attach`]; a tokio task receives each state from the
//!    bounded channel, ticks, and sends the control back through the [`ControlSender`](crate::shm::link::ControlSender) (the path
//!    the service's layer actors take).
//!
//! 5. **service**: the path users take: an in-process gRPC server, a session's layer actors,
//!    `Drive` with `shm_plant` (the loop closes on the server's bridge thread; gRPC watches).
//!    "Tick" there is the layers' compute; hops between the actors count as overhead.
//! 6. **bridge, handler, plant without spin**: phase 3 against a second plant process started
//!    with `--spin-us 0`, to show what the plant's bounded spin before sleeping buys.
//!
//! In phases 2–6 the plant measures each round trip itself (from publishing state k to
//! receiving the control answering k; reported in state k+1) and the controller side measures the
//! tick; "bridge overhead" is the round trip's median minus the tick's median. The target moves
//! between two corners so the loop runs for as many steps as asked.

use crate::model::closed_loop::Controller;
use crate::model::closed_loop::ControllerConfig;
use crate::model::control::PrewiredCommands;
use crate::model::grid::{Discretization, Lattice};
use crate::model::obstacles::Obstacles;
use crate::model::plant::{Plant, RotationPlant};
use crate::model::ModelError;
use crate::shm::error::ShmError;
use crate::shm::link::{BridgeConfig, ControlHandler, HandlerError, LinkEvent, PlantLink, Reply};
use crate::shm::stats::LatencyStats;
use crate::shm::wire::{self, PlantState, ServiceNames};
use serde::Serialize;
use serde_json::json;
use std::process::{Child, Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// Settings of `neuropilot bench shm`.
#[derive(Debug, Clone)]
pub struct BenchOptions {
    /// Neurons per axis of the square world.
    pub cells: usize,
    /// Control steps measured per bridge phase.
    pub steps: usize,
    /// Raw pings measured.
    pub pings: usize,
    /// Unmeasured warm-up iterations before each phase.
    pub warmup: usize,
    /// Spin (µs) of the plant process before it sleeps (`neuropilot plant --spin-us`); a second
    /// plant with no spin runs the handler phase once more for comparison.
    pub spin_us: u64,
    /// CPU time (µs) the no-op handler burns per state: a stand-in for a tick that touches no
    /// memory, to tell the transport's cost from effects of a long tick on wake-ups.
    pub noop_busy_us: u64,
}

const CORNERS: [[f64; 2]; 2] = [[0.1, 0.1], [0.9, 0.9]];

fn plant() -> Arc<dyn Plant> {
    Arc::new(RotationPlant::new(std::f64::consts::FRAC_PI_2).expect("alpha_max"))
}

fn controller(cells: usize) -> Result<Controller, ShmError> {
    let l: Arc<dyn Discretization> = Arc::new(Lattice::unit(2, cells)?);
    let obs = Obstacles::none(l.as_ref());
    Ok(Controller::new(
        l,
        obs,
        Arc::new(PrewiredCommands::new(plant())),
        ControllerConfig::default(),
    )?)
}

/// Ticks towards alternating corners; records tick times and the plant's round trips.
struct Recorder {
    controller: Controller,
    corner: usize,
    noop: bool,
    busy_us: u64,
    warmup: usize,
    limit: usize,
    seen: usize,
    prev_tick: Option<u64>,
    samples: Arc<Mutex<Samples>>,
}

/// What a phase measured (shared with the bench's thread when the recorder runs on the bridge's).
#[derive(Default)]
struct Samples {
    ticks: Vec<u64>,
    rtts: Vec<u64>,
    overheads: Vec<u64>,
    started: Option<Instant>,
}

impl Recorder {
    fn tick(&mut self, s: &PlantState) -> Result<(Vec<f64>, u64), ModelError> {
        let t0 = Instant::now();
        let control = if self.noop {
            let spin = Duration::from_micros(self.busy_us);
            while t0.elapsed() < spin {
                std::hint::spin_loop();
            }
            vec![0.0; 4]
        } else {
            let mut tick = self.controller.tick(s.state(), None)?;
            if tick.reached {
                self.corner ^= 1;
                tick = self
                    .controller
                    .tick(s.state(), Some(&CORNERS[self.corner]))?;
            }
            tick.control
        };
        let ns = t0.elapsed().as_nanos() as u64;
        // state k+1 carries the plant's round trip of state k: pair it with k's tick
        let mut samples = self.samples.lock().expect("lock");
        if self.seen == self.warmup + 1 {
            samples.started = Some(Instant::now());
        }
        if self.seen > self.warmup && self.seen <= self.limit {
            if let (Some(prev), true) = (self.prev_tick, s.round_trip_ns > 0) {
                samples.rtts.push(s.round_trip_ns);
                samples.ticks.push(prev);
                samples.overheads.push(s.round_trip_ns.saturating_sub(prev));
            }
        }
        self.prev_tick = Some(ns);
        self.seen += 1;
        Ok((control, ns))
    }
}

impl ControlHandler for Recorder {
    fn on_state(&mut self, s: &PlantState) -> Result<Reply, HandlerError> {
        let (control, _) = self.tick(s)?;
        Ok(Reply {
            control,
            finish: self.seen > self.limit,
            ..Reply::default()
        })
    }
}

fn recorder(cells: usize, warmup: usize, steps: usize, noop: bool) -> Result<Recorder, ShmError> {
    let mut controller = controller(cells)?;
    controller.set_target(&CORNERS[0])?;
    Ok(Recorder {
        controller,
        corner: 0,
        noop,
        busy_us: 0,
        warmup,
        limit: warmup + steps,
        seen: 0,
        prev_tick: None,
        samples: Arc::default(),
    })
}

/// The plant process, stopped (SIGTERM) when dropped.
struct PlantChild(Child);

impl Drop for PlantChild {
    fn drop(&mut self) {
        // SAFETY: kill(2) on our own child's pid.
        unsafe { libc::kill(self.0.id() as i32, libc::SIGTERM) };
        let _ = self.0.wait();
    }
}

fn raw_ping_pong(names: &ServiceNames, warmup: usize, pings: usize) -> Result<Vec<u64>, ShmError> {
    let node = wire::create_node("neuropilot-bench", false)?;
    let ping = wire::publisher::<PlantState>(&node, &names.ping)?;
    let wake_plant = wire::notifier(&node, &names.to_plant)?;
    let pong = wire::subscriber::<PlantState>(&node, &names.pong)?;
    let listener = wire::listener(&node, &names.from_plant)?;
    let mut out = Vec::with_capacity(pings);
    for i in 0..(warmup + pings) as u64 {
        let msg = PlantState {
            seq: i,
            ..PlantState::ZERO
        };
        let t0 = Instant::now();
        wire::send(&ping, &wake_plant, wire::EVENT_PING, msg)?;
        let deadline = t0 + Duration::from_secs(2);
        'wait: loop {
            while let Some(p) = pong.receive().map_err(|e| wire::ipc_err("pong", e))? {
                if p.seq == i {
                    break 'wait;
                }
            }
            let left = deadline.saturating_duration_since(Instant::now());
            if left.is_zero() {
                return Err(ShmError::PlantSilent {
                    name: names.plant.clone(),
                    pid: 0,
                    silent: Duration::from_secs(2),
                    bound: Duration::from_secs(2),
                });
            }
            listener
                .timed_wait(|_| {}, left)
                .map_err(|e| wire::ipc_err("waiting for a pong", e))?;
        }
        if i as usize >= warmup {
            out.push(t0.elapsed().as_nanos() as u64);
        }
    }
    Ok(out)
}

#[derive(Serialize)]
struct Phase {
    /// The plant's round trip per step (tick included).
    round_trip: LatencyStats,
    /// The controller's tick per step.
    tick: LatencyStats,
    /// Per step: round trip minus that step's tick (transport, wake-ups, channels).
    overhead: LatencyStats,
    bridge_overhead_p50_us: f64,
    loop_hz: f64,
    steps: usize,
    /// Service phase: the plant's period between consecutive published states within one drive.
    #[serde(skip_serializing_if = "Option::is_none")]
    loop_period: Option<LatencyStats>,
    /// Service phase: drives (attach, corner to corner, detach) the steps took.
    #[serde(skip_serializing_if = "Option::is_none")]
    drives: Option<usize>,
    /// Service phase: steps per second of wall time with the attaches and detaches in between.
    #[serde(skip_serializing_if = "Option::is_none")]
    loop_hz_with_attach: Option<f64>,
}

fn phase(samples: &Mutex<Samples>, steps: usize, ended: Instant) -> Phase {
    let samples = samples.lock().expect("lock");
    let seconds = (ended - samples.started.unwrap_or(ended)).as_secs_f64();
    let round_trip = LatencyStats::from_ns(&samples.rtts);
    let overhead = LatencyStats::from_ns(&samples.overheads);
    let tick = LatencyStats::from_ns(&samples.ticks);
    Phase {
        bridge_overhead_p50_us: overhead.p50_us,
        loop_hz: steps as f64 / seconds,
        steps,
        loop_period: None,
        drives: None,
        loop_hz_with_attach: None,
        overhead,
        round_trip,
        tick,
    }
}

fn handler_phase(
    name: &str,
    args: &BenchOptions,
    cfg: BridgeConfig,
    noop: bool,
) -> Result<Phase, ShmError> {
    let mut rec = recorder(args.cells, args.warmup, args.steps, noop)?;
    rec.busy_us = args.noop_busy_us;
    let samples = rec.samples.clone();
    let mut link = PlantLink::attach_with_handler(name, cfg, rec)?;
    let ended = loop {
        match link.blocking_recv_timeout(Duration::from_secs(120)) {
            Ok(Some(LinkEvent::Finished { .. })) => break Instant::now(),
            Ok(Some(LinkEvent::Fault(e))) => return Err(e),
            Ok(Some(_)) => {}
            Ok(None) | Err(_) => {
                return Err(ShmError::LinkClosed {
                    name: name.to_string(),
                })
            }
        }
    };
    Ok(phase(&samples, args.steps, ended))
}

fn channel_phase(name: &str, args: &BenchOptions, cfg: BridgeConfig) -> Result<Phase, ShmError> {
    let mut link = PlantLink::attach(name, cfg)?;
    let tx = link
        .control_sender()
        .expect("a forwarding link has a sender");
    let mut rec = recorder(args.cells, args.warmup, args.steps, false)?;
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_time()
        .build()
        .map_err(|e| wire::ipc_err("tokio runtime", e))?;
    let name = name.to_string();
    let ended = rt.block_on(async {
        loop {
            let ev = tokio::time::timeout(Duration::from_secs(10), link.recv()).await;
            let s = match ev {
                Ok(Some(LinkEvent::State(s))) => s,
                Ok(Some(LinkEvent::Fault(e))) => return Err(e),
                Ok(Some(_)) => continue,
                Ok(None) | Err(_) => return Err(ShmError::LinkClosed { name: name.clone() }),
            };
            let (control, ns) = rec.tick(&s)?;
            if rec.seen > rec.limit {
                return Ok(Instant::now());
            }
            tx.send_flagged(s.seq, &control, 0, ns)?;
        }
    })?;
    Ok(phase(&rec.samples, args.steps, ended))
}

fn machine() -> serde_json::Value {
    let cpuinfo = std::fs::read_to_string("/proc/cpuinfo").unwrap_or_default();
    let model = cpuinfo
        .lines()
        .find(|l| l.starts_with("model name"))
        .and_then(|l| l.split(':').nth(1))
        .map(|s| s.trim().to_string())
        .unwrap_or_default();
    json!({
        "cpu": model,
        "cores": std::thread::available_parallelism().map(|n| n.get()).unwrap_or(0),
        "profile": if cfg!(debug_assertions) { "debug" } else { "release" },
        "loadavg": std::fs::read_to_string("/proc/loadavg").unwrap_or_default().trim(),
    })
}

fn spawn_plant(name: &str, spin_us: u64) -> Result<PlantChild, ShmError> {
    let exe = std::env::current_exe().map_err(|e| wire::ipc_err("current exe", e))?;
    let child = Command::new(exe)
        .args(["plant", "--name", name, "--model", "rotation"])
        .args(["--start", "0.9,0.9", "--dt", "0.002"])
        .args(["--controller-timeout", "1", "--heartbeat", "0.05"])
        .args(["--spin-us", &spin_us.to_string()])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .map_err(|e| wire::ipc_err("spawning the plant process", e))?;
    Ok(PlantChild(child))
}

/// The service's path: an in-process gRPC server, a session (its three layer actors), `Drive`
/// with `shm_plant` between the corners; the plant's own round trips (carried by the steps)
/// against the layers' compute of the step they answer.
fn service_phase(name: &str, args: &BenchOptions) -> Result<Phase, ShmError> {
    use crate::grpc::proto;
    use crate::grpc::proto::controller_client::ControllerClient;
    let err = |what: &str, e: String| wire::ipc_err(what, e);
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .map_err(|e| wire::ipc_err("tokio runtime", e))?;
    let k = args.cells as u32;
    rt.block_on(async {
        let server = crate::grpc::RunningServer::start_local()
            .await
            .map_err(|e| err("starting the service", e.to_string()))?;
        let mut c = ControllerClient::connect(server.url())
            .await
            .map_err(|e| err("connecting", e.to_string()))?;
        let info = c
            .create_session(crate::apps::bench::grpc::rotation_session(k))
            .await
            .map_err(|e| err("CreateSession", e.to_string()))?
            .into_inner();
        let mut samples = Samples::default();
        let (mut seen, mut corner) = (0usize, 0usize);
        let limit = args.warmup + args.steps;
        let mut ended = Instant::now();
        let (mut periods, mut drives) = (Vec::new(), 0usize);
        while seen <= limit {
            drives += 1;
            let mut stream = c
                .drive(proto::DriveRequest {
                    session_id: info.session_id.clone(),
                    target: CORNERS[corner].to_vec(),
                    shm_plant: name.to_string(),
                    ..Default::default()
                })
                .await
                .map_err(|e| err("Drive", e.to_string()))?
                .into_inner();
            corner ^= 1;
            let mut prev_compute: Option<u64> = None; // a new attach: its first round trip is not ours
            let mut prev_published: Option<(u64, u64)> = None;
            while let Some(step) = stream
                .message()
                .await
                .map_err(|e| err("Drive stream", e.to_string()))?
            {
                let compute = step
                    .reply
                    .as_ref()
                    .and_then(|r| r.timings)
                    .map(|t| t.discretizing_ns + t.interneuron_ns + t.control_ns)
                    .unwrap_or(0);
                if seen == args.warmup {
                    samples.started = Some(Instant::now());
                }
                if seen > args.warmup && seen <= limit {
                    if let (Some(prev), true) = (prev_compute, step.shm_round_trip_ns > 0) {
                        samples.rtts.push(step.shm_round_trip_ns);
                        samples.ticks.push(prev);
                        samples
                            .overheads
                            .push(step.shm_round_trip_ns.saturating_sub(prev));
                    }
                    // consecutive steps only (the watcher may skip some)
                    if let Some((_, p)) = prev_published.filter(|&(k, _)| k + 1 == step.step) {
                        periods.push(step.shm_published_ns.saturating_sub(p));
                    }
                }
                prev_published = Some((step.step, step.shm_published_ns));
                if seen == limit {
                    ended = Instant::now();
                }
                prev_compute = Some(compute);
                seen += 1;
            }
        }
        let _ = server.shutdown().await;
        let measured = samples.rtts.len();
        let mut p = phase(&Mutex::new(samples), measured.max(1), ended);
        // the lock-step loop's rate is that of the plant's states within a drive; each new
        // drive's attach and detach (tens of milliseconds) is reported apart
        let total: u64 = periods.iter().sum();
        p.loop_hz_with_attach = Some(p.loop_hz);
        p.loop_hz = periods.len() as f64 / (total.max(1) as f64 * 1e-9);
        p.loop_period = Some(LatencyStats::from_ns(&periods));
        p.drives = Some(drives);
        Ok(p)
    })
}

/// Runs the bench and returns its JSON.
pub fn run(args: &BenchOptions) -> Result<serde_json::Value, ShmError> {
    let name = format!("bench-{}", std::process::id());
    let names = ServiceNames::new(&name)?;
    let _child = spawn_plant(&name, args.spin_us)?;
    let cfg = BridgeConfig {
        channel_capacity: 1 << 14,
        ..BridgeConfig::default()
    };
    // wait for the plant to be up
    drop(PlantLink::observe(&name, cfg)?);
    let raw = LatencyStats::from_ns(&raw_ping_pong(&names, args.warmup, args.pings)?);
    let noop = handler_phase(&name, args, cfg, true)?;
    let handler = handler_phase(&name, args, cfg, false)?;
    let channels = channel_phase(&name, args, cfg)?;
    let service = service_phase(&name, args)?;
    let still = format!("{name}-nospin");
    let no_spin = {
        let _c = spawn_plant(&still, 0)?;
        drop(PlantLink::observe(&still, cfg)?);
        handler_phase(&still, args, cfg, false)?
    };
    let pass = |p: &Phase| p.bridge_overhead_p50_us < 20.0 && p.loop_hz >= 5000.0;
    Ok(json!({
        "bench": "shm",
        "machine": machine(),
        "world": format!("{0}x{0} unit square, no obstacles", args.cells),
        "plant": "rotation, alpha_max = pi/2, lock-step, separate process",
        "payload_bytes": { "state": std::mem::size_of::<PlantState>(), "control": std::mem::size_of::<wire::ControlMsg>() },
        "raw_ping_pong": { "round_trip": raw, "rate_hz": 1e6 / raw.mean_us },
        "bridge_noop_handler": noop,
        "noop_busy_us": args.noop_busy_us,
        "bridge_handler": handler,
        "bridge_channels": channels,
        "service_drive_shm": service,
        "bridge_handler_plant_without_spin": no_spin,
        "plant_spin_us": args.spin_us,
        "targets": {
            "bridge_overhead_p50_us_below": 20.0,
            "loop_hz_at_least": 5000.0,
            "handler_meets": pass(&handler),
            "channels_meets": pass(&channels),
            "service_meets": pass(&service),
        },
    }))
}
