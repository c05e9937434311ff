//! Many sessions at once (`neuropilot bench fleet`): N sessions on one shared map or each on a
//! random map of its own, driven over gRPC from this process (client-side holonomic plants,
//! StreamControl), against a `neuropilot serve` child process (or `--server`) whose memory and
//! threads are sampled all along.
//!
//! Each world is the unit square covered by an occupancy grid of `cells` in which every cell is
//! blocked with probability `obstacles` (seeded, as in `bench solve`); the session drives between
//! the two ends of that problem's longest lattice path in the largest free component (start and
//! target, swapped each time the target is reached). With `--shared-world` every session has the
//! world of `seed` (even sessions drive start → target, odd ones target → start, so the fleet
//! has two targets); without it session `i` has the world of `seed + i`, so no two can share.

use crate::apps::AppError;
use crate::grpc::proto;
use crate::grpc::proto::controller_client::ControllerClient;
use crate::model::grid::Discretization;
use crate::model::relax::problem::Problem;
use crate::service::config::ServiceConfig;
use serde_json::{json, Value};
use std::collections::BTreeMap;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use tonic::transport::Channel;

/// What the bench runs.
#[derive(Debug, Clone)]
pub struct FleetOptions {
    /// Sessions open at once.
    pub sessions: usize,
    /// The grid (and lattice) of every world.
    pub cells: Vec<usize>,
    /// Probability that a cell is blocked.
    pub obstacles: f64,
    /// Seed of the worlds.
    pub seed: u64,
    /// Every session on one world.
    pub shared_world: bool,
    /// Ticks per session.
    pub ticks: usize,
    /// Ticks per second per session (0 = as fast as replies come).
    pub rate: f64,
    /// A running server (default: a `neuropilot serve` child of this process).
    pub server: Option<String>,
    /// The process id of `server`, to sample its memory and threads.
    pub server_pid: Option<u32>,
}

/// A world of the bench: its request, and the start and target its sessions drive between.
struct FleetWorld {
    spec: proto::WorldSpec,
    ends: [Vec<f64>; 2],
}

fn fleet_world(cells: &[usize], obstacles: f64, seed: u64) -> Result<FleetWorld, AppError> {
    let p = Problem::random(cells, obstacles, seed)?;
    let occupied: Vec<u8> = (0..p.lattice.len())
        .map(|i| u8::from(p.space.slot(i).is_none()))
        .collect();
    let n = cells.len();
    let spec = proto::WorldSpec {
        lower: vec![0.0; n],
        upper: vec![1.0; n],
        occupancy: Some(proto::OccupancyGrid {
            shape: cells.iter().map(|&k| k as u32).collect(),
            occupied,
        }),
        ..Default::default()
    };
    let start = p.lattice.centre_vec(p.path[0]);
    let target = p.lattice.centre_vec(p.target);
    Ok(FleetWorld {
        spec,
        ends: [start, target],
    })
}

/// A `neuropilot serve` child on a free loopback port.
pub(crate) struct ServeChild {
    child: std::process::Child,
    pub(crate) url: String,
}

impl ServeChild {
    pub(crate) fn start() -> Result<Self, AppError> {
        use std::io::BufRead;
        let exe = std::env::current_exe().map_err(|source| AppError::Io {
            what: "finding this program".into(),
            source,
        })?;
        let mut child = std::process::Command::new(exe)
            .args(["serve", "--listen", "127.0.0.1:0"])
            .env("RUST_LOG", "neuropilot=info")
            .stderr(std::process::Stdio::piped())
            .stdout(std::process::Stdio::null())
            .spawn()
            .map_err(|source| AppError::Io {
                what: "starting neuropilot serve".into(),
                source,
            })?;
        let stderr = child.stderr.take().expect("piped");
        let (tx, rx) = std::sync::mpsc::channel();
        // drains the log for good, so the server never blocks on a full pipe
        std::thread::spawn(move || {
            let mut sent = false;
            for line in std::io::BufReader::new(stderr)
                .lines()
                .map_while(Result::ok)
            {
                if !sent && line.contains("neuropilot serving") {
                    if let Some(a) = line
                        .split_whitespace()
                        .find_map(|w| w.strip_prefix("addr="))
                    {
                        let _ = tx.send(a.to_string());
                        sent = true;
                    }
                }
            }
        });
        match rx.recv_timeout(Duration::from_secs(60)) {
            Ok(addr) => Ok(ServeChild {
                child,
                url: format!("http://{addr}"),
            }),
            Err(_) => {
                let _ = child.kill();
                Err(AppError::Failed(
                    "neuropilot serve did not say where it serves within 60 s".into(),
                ))
            }
        }
    }
}

/// The URL of `server` (`host:port` or a URL), or of a `neuropilot serve` child started when
/// none is given (kept alive as long as the returned child).
pub(crate) fn server_or_child(
    server: Option<&str>,
) -> Result<(Option<ServeChild>, String), AppError> {
    Ok(match server {
        Some(a) if a.contains("://") => (None, a.to_string()),
        Some(a) => (None, format!("http://{a}")),
        None => {
            let c = ServeChild::start()?;
            let url = c.url.clone();
            (Some(c), url)
        }
    })
}

impl Drop for ServeChild {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// The largest RSS and thread count of a process, sampled every 50 ms while `open` is set.
#[derive(Default)]
struct Sampler {
    open: AtomicBool,
    stop: AtomicBool,
    rss_max: AtomicU64,
    threads_max: AtomicU64,
}

fn sample(pid: Option<u32>, s: Arc<Sampler>) {
    while !s.stop.load(Ordering::Acquire) {
        if let Some(st) = super::soak::process_stats(pid) {
            s.threads_max.fetch_max(st.threads, Ordering::Relaxed);
            if s.open.load(Ordering::Acquire) {
                s.rss_max.fetch_max(st.rss, Ordering::Relaxed);
            }
        }
        std::thread::sleep(Duration::from_millis(50));
    }
}

fn percentile(sorted: &[u32], q: f64) -> Option<u32> {
    if sorted.is_empty() {
        return None;
    }
    Some(sorted[((sorted.len() - 1) as f64 * q).round() as usize])
}

/// A session made: its index, what CreateSession said, and the two ends it drives between.
type Made = (usize, proto::SessionInfo, [Vec<f64>; 2]);

/// A session's drive: `ticks` round trips, the holonomic plant integrated here.
async fn drive(
    mut c: ControllerClient<Channel>,
    info: proto::SessionInfo,
    ends: [Vec<f64>; 2],
    ticks: usize,
    (rate, phase): (f64, f64),
    start: Arc<tokio::sync::Barrier>,
) -> Result<(Vec<u32>, Instant, Instant), AppError> {
    // every drive waits here before anything can fail, so none waits for a drive that ended
    start.wait().await;
    let (tx, rx) = tokio::sync::mpsc::channel::<proto::ControlRequest>(2);
    let mut replies = c
        .stream_control(tokio_stream::wrappers::ReceiverStream::new(rx))
        .await
        .map_err(AppError::from)?
        .into_inner();
    let h = info
        .upper
        .iter()
        .zip(&info.lower)
        .zip(&info.cells)
        .map(|((u, l), k)| (u - l) / f64::from(*k))
        .fold(f64::INFINITY, f64::min);
    // a third of a spacing per tick at the cruise speed
    let dt = h / (3.0 * info.speed.max(1e-9));
    let mut q = ends[0].clone();
    let mut leg = 0usize;
    let mut out = Vec::with_capacity(ticks);
    // the sessions' ticks spread evenly over the period (a fleet's robots do not tick in step)
    let mut interval = (rate > 0.0).then(|| {
        let period = Duration::from_secs_f64(1.0 / rate);
        let offset = period.mul_f64(phase);
        let mut i = tokio::time::interval_at(tokio::time::Instant::now() + offset, period);
        i.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        i
    });
    let (mut first, mut last) = (None, Instant::now());
    let mut new_target = true;
    for seq in 0..ticks as u64 {
        if let Some(i) = interval.as_mut() {
            i.tick().await;
        }
        let target = &ends[(leg + 1) % 2];
        let req = proto::ControlRequest {
            session_id: if seq == 0 {
                info.session_id.clone()
            } else {
                String::new()
            },
            seq,
            state: q.clone(),
            target: if new_target {
                target.clone()
            } else {
                Vec::new()
            },
            time: None,
        };
        let t0 = Instant::now();
        first.get_or_insert(t0);
        if tx.send(req).await.is_err() {
            break;
        }
        let Some(reply) = replies.message().await.map_err(AppError::from)? else {
            break;
        };
        last = Instant::now();
        out.push((last - t0).as_micros().min(u32::MAX as u128) as u32);
        new_target = false;
        if reply.reached {
            leg += 1;
            new_target = true;
            continue;
        }
        for (x, u) in q.iter_mut().zip(&reply.control) {
            *x += u * dt;
        }
    }
    Ok((out, first.unwrap_or(last), last))
}

/// Runs the bench and prints its JSON.
pub async fn run(o: &FleetOptions) -> Result<Value, AppError> {
    if o.sessions == 0 {
        return Err(AppError::Failed("--sessions must be at least 1".into()));
    }
    let (child, url) = server_or_child(o.server.as_deref())?;
    let pid = match &child {
        Some(c) => Some(c.child.id()),
        None => o.server_pid,
    };
    // a separate server without its pid: nothing of it to sample
    let measured = o.server.is_none() || pid.is_some();
    let sampler = Arc::new(Sampler::default());
    let sampling = {
        let s = sampler.clone();
        if !measured {
            s.stop.store(true, Ordering::Release);
        }
        std::thread::spawn(move || sample(pid, s))
    };
    // as many connections as the server's default stream limit per connection asks for, with
    // room for the unary calls beside the streams
    let per_connection =
        (ServiceConfig::default().limits.max_streams_per_connection as usize * 3 / 4).max(1);
    let connections = o.sessions.div_ceil(per_connection);
    let mut clients = Vec::with_capacity(connections);
    for _ in 0..connections {
        let ch = Channel::from_shared(url.clone())
            .map_err(|e| AppError::Failed(format!("{url}: {e}")))?
            .connect()
            .await
            .map_err(|e| AppError::Failed(format!("connecting to {url}: {e}")))?;
        clients.push(ControllerClient::new(ch).max_decoding_message_size(64 << 20));
    }
    let stats = || measured.then(|| super::soak::process_stats(pid)).flatten();
    let before = stats();
    let shared = if o.shared_world {
        Some(Arc::new(fleet_world(&o.cells, o.obstacles, o.seed)?))
    } else {
        None
    };

    // create every session (a few at a time: builds queue for compute threads)
    let t_create = Instant::now();
    let made: Arc<Mutex<Vec<Made>>> = Default::default();
    let next = Arc::new(AtomicU64::new(0));
    let mut creators = Vec::new();
    for w in 0..8 {
        let (next, made, shared) = (next.clone(), made.clone(), shared.clone());
        let mut c = clients[w % connections].clone();
        let o = o.clone();
        creators.push(tokio::spawn(async move {
            loop {
                let i = next.fetch_add(1, Ordering::Relaxed) as usize;
                if i >= o.sessions {
                    return Ok::<_, AppError>(());
                }
                let world = match &shared {
                    Some(w) => w.clone(),
                    None => Arc::new(fleet_world(&o.cells, o.obstacles, o.seed + i as u64)?),
                };
                let ends = if i % 2 == 1 && o.shared_world {
                    [world.ends[1].clone(), world.ends[0].clone()]
                } else {
                    world.ends.clone()
                };
                let req = crate::client::session(
                    world.spec.clone(),
                    crate::client::holonomic_plant(o.cells.len()),
                );
                let info = loop {
                    match c.create_session(req.clone()).await {
                        Ok(r) => break r.into_inner(),
                        // the compute queue is full: wait for a place
                        Err(s)
                            if s.code() == tonic::Code::ResourceExhausted
                                && s.message().contains("compute") =>
                        {
                            tokio::time::sleep(Duration::from_millis(5)).await
                        }
                        Err(s) => return Err(AppError::from(s)),
                    }
                };
                made.lock()
                    .unwrap_or_else(|e| e.into_inner())
                    .push((i, info, ends));
            }
        }));
    }
    for c in creators {
        c.await??;
    }
    let create_s = t_create.elapsed().as_secs_f64();
    let mut made = std::mem::take(&mut *made.lock().unwrap_or_else(|e| e.into_inner()));
    made.sort_by_key(|m| m.0);
    let mut worlds: BTreeMap<String, u64> = BTreeMap::new();
    let mut own_bytes = 0u64;
    for (_, info, _) in &made {
        worlds.insert(info.world_id.clone(), info.world_bytes);
        own_bytes += info.memory_bytes;
    }
    sampler.open.store(true, Ordering::Release);
    let all_open = stats();

    // every session ticks
    let barrier = Arc::new(tokio::sync::Barrier::new(made.len()));
    let drives: Vec<_> = made
        .iter()
        .map(|(i, info, ends)| {
            tokio::spawn(drive(
                clients[i % connections].clone(),
                info.clone(),
                ends.clone(),
                o.ticks,
                (o.rate, *i as f64 / made.len() as f64),
                barrier.clone(),
            ))
        })
        .collect();
    let mut all: Vec<u32> = Vec::with_capacity(o.sessions * o.ticks);
    // each session's median round trip: fairness is how far apart they lie
    let mut medians: Vec<u32> = Vec::with_capacity(o.sessions);
    let (mut first, mut last): (Option<Instant>, Option<Instant>) = (None, None);
    let mut failed = 0usize;
    let mut first_error = None;
    for d in drives {
        match d.await? {
            Ok((mut lat, f, l)) => {
                lat.sort_unstable();
                medians.extend(percentile(&lat, 0.5));
                all.extend(lat);
                first = Some(first.map_or(f, |x| x.min(f)));
                last = Some(last.map_or(l, |x| x.max(l)));
            }
            Err(e) => {
                failed += 1;
                first_error.get_or_insert(e.to_string());
            }
        }
    }
    let during = stats();
    sampler.open.store(false, Ordering::Release);
    for (i, info, _) in &made {
        let _ = clients[i % connections]
            .clone()
            .close_session(proto::SessionRef {
                session_id: info.session_id.clone(),
            })
            .await;
    }
    sampler.stop.store(true, Ordering::Release);
    let _ = sampling.join();
    drop(child);

    all.sort_unstable();
    medians.sort_unstable();
    let wall = match (first, last) {
        (Some(f), Some(l)) => (l - f).as_secs_f64(),
        _ => 0.0,
    };
    let rss_peak = sampler
        .rss_max
        .load(Ordering::Relaxed)
        .max(all_open.map_or(0, |s| s.rss))
        .max(during.map_or(0, |s| s.rss));
    let rss_before = before.map(|s| s.rss);
    let per_session =
        rss_before.map(|b| rss_peak.saturating_sub(b) as f64 / made.len().max(1) as f64);
    Ok(json!({
        "sessions": made.len(),
        "shared_world": o.shared_world,
        "cells": o.cells,
        "obstacles": o.obstacles,
        "seed": o.seed,
        "rate": o.rate,
        "connections": connections,
        "create_s": create_s,
        "ticks": all.len(),
        "ticks_per_second": if wall > 0.0 { all.len() as f64 / wall } else { 0.0 },
        "tick_p50_us": percentile(&all, 0.5),
        "tick_p99_us": percentile(&all, 0.99),
        "tick_max_us": percentile(&all, 1.0),
        "session_p50_us_min": percentile(&medians, 0.0),
        "session_p50_us_median": percentile(&medians, 0.5),
        "session_p50_us_max": percentile(&medians, 1.0),
        "rss_bytes": measured.then_some(rss_peak),
        "rss_before_bytes": rss_before,
        "rss_bytes_per_session": per_session,
        "world_bytes": worlds.values().sum::<u64>(),
        "worlds": worlds.len(),
        "memory_bytes_sessions": own_bytes,
        "threads": measured.then(|| sampler.threads_max.load(Ordering::Relaxed)),
        "drives_failed": failed,
        "first_error": first_error,
    }))
}
