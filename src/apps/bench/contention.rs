//! Work that one client asks for against everyone else's latency (`neuropilot bench
//! contention`): a health prober and a small session ticking in closed loop are timed first on
//! a quiet server, then while heavy requests of every class the limits count run beside them —
//! long ticks on several streams (a forced `cg` dipole field), Learns, large GetFields, world
//! builds of a 512² grid, builds cancelled by their clients, requests past a limit (whose time
//! to refusal is timed) and idle connections that never send a byte. Prints the two phases'
//! percentiles side by side, and what each class got.

use crate::apps::AppError;
use crate::client::{boxed, rotation_plant, session, world, Client};
use crate::grpc::proto;
use crate::grpc::RunningServer;
use crate::service::config::ServiceConfig;
use crate::service::weights::NoWeights;
use serde_json::{json, Value};
use std::collections::BTreeMap;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use tokio_util::sync::CancellationToken;

/// What one class of load got: replies by status code.
#[derive(Default)]
struct Outcomes(Mutex<BTreeMap<String, BTreeMap<String, u64>>>);

impl Outcomes {
    fn add(&self, class: &str, code: tonic::Code) {
        let mut m = self.0.lock().unwrap_or_else(|e| e.into_inner());
        *m.entry(class.into())
            .or_default()
            .entry(format!("{code:?}"))
            .or_default() += 1;
    }

    fn add_result<T>(&self, class: &str, r: &Result<T, tonic::Status>) {
        self.add(
            class,
            r.as_ref().map_or_else(|s| s.code(), |_| tonic::Code::Ok),
        );
    }
}

/// The `q` quantile of `v` (sorted in place), nearest rank; `None` for no values.
fn percentile(v: &mut [f64], q: f64) -> Option<f64> {
    v.sort_by(f64::total_cmp);
    v.get(((v.len().max(1) - 1) as f64 * q).round() as usize)
        .copied()
}

/// Health checks every 10 ms until `stop`: latencies in ms.
async fn probe(url: String, stop: CancellationToken) -> Result<Vec<f64>, AppError> {
    let ch = tonic::transport::Endpoint::from_shared(url)
        .map_err(|e| AppError::Failed(e.to_string()))?
        .connect()
        .await
        .map_err(|e| AppError::Failed(format!("the prober cannot connect: {e}")))?;
    let mut h = tonic_health::pb::health_client::HealthClient::new(ch);
    let mut out = Vec::new();
    while !stop.is_cancelled() {
        let t0 = Instant::now();
        let _ = h
            .check(tonic_health::pb::HealthCheckRequest {
                service: "neuropilot.v1.Controller".into(),
            })
            .await;
        out.push(t0.elapsed().as_secs_f64() * 1e3);
        tokio::select! {
            _ = tokio::time::sleep(Duration::from_millis(10)) => {}
            _ = stop.cancelled() => {}
        }
    }
    Ok(out)
}

/// A 16² session ticking in closed loop until `stop`: round trips in µs.
async fn short_ticks(url: String, stop: CancellationToken) -> Result<Vec<f64>, AppError> {
    let mut c = Client::connect(&url).await?;
    let w = world(&[0.0, 0.0], &[1.0, 1.0], &[16, 16], vec![]);
    let info = c.create_session(session(w, rotation_plant(1.5))).await?;
    let mut s = c.open_stream(&info.session_id).await?;
    let target = [0.1, 0.1];
    s.tick(&[0.9, 0.9], Some(&target), None).await?;
    let mut out = Vec::new();
    let mut i = 0u64;
    while !stop.is_cancelled() {
        i += 1;
        // two states in turn: every tick codes a new blob
        let y = if i % 2 == 0 { 0.9 } else { 0.85 };
        let t0 = Instant::now();
        s.tick(&[0.9, y], None, None).await?;
        out.push(t0.elapsed().as_secs_f64() * 1e6);
    }
    drop(s);
    let _ = c.close(&info.session_id).await;
    Ok(out)
}

/// A 512² grid world (random blocks, seeded) for builds.
fn grid_world(seed: u64) -> proto::WorldSpec {
    let k = 512usize;
    let mut rng = crate::model::rng::Rng::new(seed);
    let mut occupied = vec![0u8; k * k];
    for _ in 0..200 {
        let (x, y) = (rng.below(k - 16), rng.below(k - 16));
        for dy in 0..16 {
            for dx in 0..16 {
                occupied[(y + dy) * k + x + dx] = 1;
            }
        }
    }
    proto::WorldSpec {
        lower: vec![0.0, 0.0],
        upper: vec![1.0, 1.0],
        occupancy: Some(proto::OccupancyGrid {
            shape: vec![k as u32, k as u32],
            occupied,
        }),
        ..Default::default()
    }
}

/// Every heavy class, one task each, until `stop`.
fn load(
    url: &str,
    stop: &CancellationToken,
    outcomes: &Arc<Outcomes>,
    refusals: &Arc<Mutex<Vec<f64>>>,
) -> Vec<tokio::task::JoinHandle<Result<(), AppError>>> {
    let mut tasks = Vec::new();
    let spawn =
        |tasks: &mut Vec<_>, f: tokio::task::JoinHandle<Result<(), AppError>>| tasks.push(f);
    // long ticks: a 192² session relaxed by plain cg at every tick, four streams
    for k in 0..4u64 {
        let (url, stop, out) = (url.to_string(), stop.clone(), outcomes.clone());
        spawn(
            &mut tasks,
            tokio::spawn(async move {
                let mut c = Client::connect(&url).await?;
                let w = world(&[0.0, 0.0], &[1.0, 1.0], &[192, 192], vec![]);
                let mut req = session(w, rotation_plant(1.5));
                req.controller = Some(proto::ControllerSpec {
                    solver: "cg".into(),
                    field: "dipole".into(),
                    ..Default::default()
                });
                let info = c.create_session(req).await?;
                let mut s = c.open_stream(&info.session_id).await?;
                s.tick(&[0.9, 0.9], Some(&[0.1, 0.1]), None).await?;
                let mut i = k;
                while !stop.is_cancelled() {
                    i += 1;
                    let y = if i % 2 == 0 { 0.9 } else { 0.6 };
                    let r = s.tick(&[0.9, y], None, None).await;
                    out.add(
                        "long_ticks",
                        r.as_ref().map_or(tonic::Code::Unknown, |_| tonic::Code::Ok),
                    );
                }
                Ok(())
            }),
        );
    }
    // Learns, two clients each asking again as soon as one ends
    for _ in 0..2 {
        let (url, stop, out) = (url.to_string(), stop.clone(), outcomes.clone());
        spawn(
            &mut tasks,
            tokio::spawn(async move {
                let mut c = Client::connect(&url).await?;
                let w = world(&[0.0, 0.0], &[1.0, 1.0], &[64, 64], vec![]);
                let info = c.create_session(session(w, rotation_plant(1.5))).await?;
                while !stop.is_cancelled() {
                    let req = proto::LearnRequest {
                        session_id: info.session_id.clone(),
                        samples: 2000,
                        report_every: 500,
                        seed: 1,
                        ..Default::default()
                    };
                    match c.raw().learn(req).await {
                        Ok(s) => {
                            let mut s = s.into_inner();
                            let mut code = tonic::Code::Ok;
                            loop {
                                tokio::select! {
                                    m = s.message() => match m {
                                        Ok(Some(_)) => {}
                                        Ok(None) => break,
                                        Err(e) => { code = e.code(); break }
                                    },
                                    _ = stop.cancelled() => break,
                                }
                            }
                            out.add("learns", code);
                        }
                        Err(e) => out.add("learns", e.code()),
                    }
                }
                Ok(())
            }),
        );
    }
    // GetFields of 4096 sample points on a 128² session
    {
        let (url, stop, out) = (url.to_string(), stop.clone(), outcomes.clone());
        spawn(
            &mut tasks,
            tokio::spawn(async move {
                let mut c = Client::connect(&url).await?;
                let w = world(
                    &[0.0, 0.0],
                    &[1.0, 1.0],
                    &[128, 128],
                    vec![boxed(&[0.2, 0.4], &[0.8, 0.6])],
                );
                let info = c.create_session(session(w, rotation_plant(1.5))).await?;
                while !stop.is_cancelled() {
                    let r = c
                        .raw()
                        .get_field(proto::FieldRequest {
                            session_id: info.session_id.clone(),
                            state: vec![0.9, 0.9],
                            target: vec![0.1, 0.1],
                            samples_per_axis: 64,
                        })
                        .await;
                    out.add_result("fields", &r);
                }
                Ok(())
            }),
        );
    }
    // builds of a 512² grid world (closed again), and builds whose client gives up after 50 ms
    for (class, give_up) in [("builds", None), ("cancelled_builds", Some(50u64))] {
        let (url, stop, out) = (url.to_string(), stop.clone(), outcomes.clone());
        spawn(
            &mut tasks,
            tokio::spawn(async move {
                let mut c = Client::connect(&url).await?;
                let mut seed = 1;
                while !stop.is_cancelled() {
                    seed += 1;
                    let req = session(grid_world(seed), rotation_plant(1.5));
                    let mut raw = c.raw().clone();
                    let call = raw.create_session(req);
                    let r = match give_up {
                        Some(ms) => {
                            match tokio::time::timeout(Duration::from_millis(ms), call).await {
                                Ok(r) => r,
                                Err(_) => Err(tonic::Status::cancelled("given up")),
                            }
                        }
                        None => call.await,
                    };
                    out.add_result(class, &r);
                    if let Ok(info) = r {
                        let _ = c.close(&info.into_inner().session_id).await;
                    }
                }
                Ok(())
            }),
        );
    }
    // requests past a limit: the time to their refusal
    {
        let (url, stop, out, times) = (
            url.to_string(),
            stop.clone(),
            outcomes.clone(),
            refusals.clone(),
        );
        spawn(
            &mut tasks,
            tokio::spawn(async move {
                let mut c = Client::connect(&url).await?;
                let mut k = 0u32;
                while !stop.is_cancelled() {
                    k += 1;
                    let req = match k % 2 {
                        // neurons past limits.max_neurons_per_session
                        0 => session(
                            world(&[0.0, 0.0], &[1.0, 1.0], &[4096, 4096], vec![]),
                            rotation_plant(1.5),
                        ),
                        // obstacle tests past limits.max_obstacle_checks
                        _ => session(
                            world(
                                &[0.0, 0.0],
                                &[1.0, 1.0],
                                &[1024, 1024],
                                (0..2000)
                                    .map(|i| {
                                        let x = (i % 50) as f64 / 50.0;
                                        boxed(&[x, 0.5], &[x + 0.001, 0.501])
                                    })
                                    .collect(),
                            ),
                            rotation_plant(1.5),
                        ),
                    };
                    let t0 = Instant::now();
                    let r = c.raw().create_session(req).await;
                    let ms = t0.elapsed().as_secs_f64() * 1e3;
                    if matches!(&r, Err(s) if s.code() == tonic::Code::ResourceExhausted) {
                        times.lock().unwrap_or_else(|e| e.into_inner()).push(ms);
                    }
                    out.add_result("refused", &r);
                    if let Ok(info) = r {
                        let _ = c.close(&info.into_inner().session_id).await;
                    }
                    tokio::time::sleep(Duration::from_millis(20)).await;
                }
                Ok(())
            }),
        );
    }
    // idle connections: 200 that open and never send a byte
    {
        let (addr, stop) = (url.trim_start_matches("http://").to_string(), stop.clone());
        spawn(
            &mut tasks,
            tokio::spawn(async move {
                let mut held = Vec::new();
                for _ in 0..200 {
                    if let Ok(s) = tokio::net::TcpStream::connect(&addr).await {
                        held.push(s);
                    }
                }
                stop.cancelled().await;
                drop(held);
                Ok(())
            }),
        );
    }
    tasks
}

/// One phase: the prober and the short session for `seconds`, with the heavy load beside them
/// when `loaded`.
async fn phase(url: &str, seconds: f64, loaded: bool) -> Result<Value, AppError> {
    let stop = CancellationToken::new();
    let outcomes = Arc::new(Outcomes::default());
    let refusals = Arc::new(Mutex::new(Vec::new()));
    let tasks = if loaded {
        let t = load(url, &stop, &outcomes, &refusals);
        // the heavy sessions are made and running before the measured clients start
        tokio::time::sleep(Duration::from_secs(2)).await;
        t
    } else {
        Vec::new()
    };
    let prober = tokio::spawn(probe(url.to_string(), stop.clone()));
    let ticker = tokio::spawn(short_ticks(url.to_string(), stop.clone()));
    tokio::time::sleep(Duration::from_secs_f64(seconds)).await;
    stop.cancel();
    let mut health = prober.await??;
    let mut ticks = ticker.await??;
    for t in tasks {
        t.await??;
    }
    let mut refused = refusals.lock().unwrap_or_else(|e| e.into_inner()).clone();
    let classes = outcomes.0.lock().unwrap_or_else(|e| e.into_inner()).clone();
    Ok(json!({
        "health_checks": health.len(),
        "health_p50_ms": percentile(&mut health, 0.5),
        "health_p99_ms": percentile(&mut health, 0.99),
        "health_max_ms": percentile(&mut health, 1.0),
        "short_ticks": ticks.len(),
        "short_tick_p50_us": percentile(&mut ticks, 0.5),
        "short_tick_p99_us": percentile(&mut ticks, 0.99),
        "refusals": refused.len(),
        "refuse_p50_ms": percentile(&mut refused, 0.5),
        "refuse_p99_ms": percentile(&mut refused, 0.99),
        "classes": classes,
    }))
}

/// Where the bench runs its load.
#[derive(Debug, Clone, Default)]
pub struct Target {
    /// A running `neuropilot serve` (default: one in this process on a free port).
    pub server: Option<String>,
    /// The process id of `server`, whose resident memory is reported (default: this process's).
    pub server_pid: Option<u32>,
    /// `limits.max_total_memory_bytes` of the server in this process (default: the default).
    pub max_total_memory_bytes: Option<u64>,
}

/// Runs the bench: a quiet phase and a loaded one of `seconds` each, on a server in this
/// process (or `target.server`). Reports the server's resident memory before and at its peak
/// beside its memory limit: the limit counts what requests hold, and the rest is the process's
/// own (code, runtimes, the allocator's free lists, and in process the bench's clients).
pub async fn run(seconds: f64, target: &Target) -> Result<Value, AppError> {
    let server = target.server.as_deref();
    let mut config = ServiceConfig::default();
    if let Some(max) = target.max_total_memory_bytes {
        config.limits.max_total_memory_bytes = max;
    }
    let limit = match server {
        None => Some(config.limits.max_total_memory_bytes),
        Some(_) => target.max_total_memory_bytes,
    };
    let (local, url) = match server {
        Some(a) if a.contains("://") => (None, a.to_string()),
        Some(a) => (None, format!("http://{a}")),
        None => {
            let addr = std::net::SocketAddr::from(([127, 0, 0, 1], 0));
            let s = RunningServer::start(addr, config, Arc::new(NoWeights)).await?;
            let url = s.url();
            (Some(s), url)
        }
    };
    let pid = if server.is_some() {
        target.server_pid
    } else {
        None
    };
    let stats = || super::soak::process_stats(pid);
    let start = stats();
    let quiet = phase(&url, seconds, false).await?;
    let loaded = phase(&url, seconds, true).await?;
    let end = stats();
    if let Some(s) = local {
        s.shutdown().await?;
    }
    let peak = end.map(|s| s.rss_peak);
    Ok(json!({
        "seconds": seconds,
        "server": server.unwrap_or("in-process"),
        "cores": std::thread::available_parallelism().map_or(0, |n| n.get()),
        "quiet": quiet,
        "loaded": loaded,
        "max_total_memory_bytes": limit,
        "rss_start_bytes": start.map(|s| s.rss),
        "rss_peak_bytes": peak,
        "rss_peak_over_limit_bytes": peak.zip(limit).map(|(p, l)| p as i64 - l as i64),
    }))
}
