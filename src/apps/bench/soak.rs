//! The soak (`neuropilot bench soak`): well-behaved clients drive their sessions in closed loop
//! while chaos clients create and close sessions, cancel streams and learning runs, close
//! sessions under their streams, send requests that must be refused and kill shared-memory plant
//! processes mid-drive, all at random (seeded); a prober asks `grpc.health.v1` all along. The
//! report says whether anything failed that should not have, and whether the server's OS
//! threads, open descriptors and memory came back to where they started once the clients left.

use crate::apps::AppError;
use crate::client::{ball, rotation_plant, session, world, Client, ClientError};
use crate::grpc::proto;
use crate::grpc::RunningServer;
use crate::model::plant::{rk4_step, RotationPlant};
use crate::model::rng::Rng;
use serde_json::{json, Value};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use tonic::Code;

/// What the soak does.
#[derive(Debug, Clone)]
pub struct SoakOptions {
    /// Clients at once: a fifth (at least one) drive well, the rest make chaos.
    pub sessions: usize,
    /// How long the clients run.
    pub seconds: f64,
    /// A running server (default: one in this process on a free port).
    pub server: Option<String>,
    /// The process id of `server`, to read its threads, memory and descriptors.
    pub server_pid: Option<u32>,
    /// Seed of every random choice.
    pub seed: u64,
    /// Whether chaos clients also start and kill plant processes (`neuropilot plant`).
    pub plants: bool,
    /// Seconds of the same load before the start is measured (default: as long as `seconds`,
    /// at least 5).
    pub warmup_seconds: Option<f64>,
}

/// OS threads, resident bytes and open descriptors of a process.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ProcessStats {
    /// OS threads.
    pub threads: u64,
    /// Resident set, bytes.
    pub rss: u64,
    /// The largest resident set the process has had (Linux `VmHWM`), bytes.
    pub rss_peak: u64,
    /// Of it, anonymous memory (the heap, stacks), bytes.
    pub rss_anon: u64,
    /// Of it, shared memory mapped (the shared-memory links' segments), bytes.
    pub rss_shmem: u64,
    /// Open file descriptors.
    pub fds: u64,
}

/// The stats of process `pid` (this process for `None`), from `/proc`; `None` where there is no
/// `/proc` to read.
pub fn process_stats(pid: Option<u32>) -> Option<ProcessStats> {
    let base = match pid {
        Some(p) => format!("/proc/{p}"),
        None => "/proc/self".to_string(),
    };
    let count = |dir: &str| {
        std::fs::read_dir(format!("{base}/{dir}"))
            .ok()
            .map(|d| d.count() as u64)
    };
    let status = std::fs::read_to_string(format!("{base}/status")).ok()?;
    let kb = |key: &str| -> Option<u64> {
        status
            .lines()
            .find_map(|l| l.strip_prefix(key))
            .and_then(|v| v.split_whitespace().next())
            .and_then(|v| v.parse().ok())
    };
    Some(ProcessStats {
        threads: count("task")?,
        rss: kb("VmRSS:")? * 1024,
        rss_peak: kb("VmHWM:").unwrap_or(0) * 1024,
        rss_anon: kb("RssAnon:").unwrap_or(0) * 1024,
        rss_shmem: kb("RssShmem:").unwrap_or(0) * 1024,
        fds: count("fd")?,
    })
}

/// What every client counts.
#[derive(Default)]
struct Tally {
    ticks: AtomicU64,
    unexpected: AtomicU64,
    actions: AtomicU64,
    plants_killed: AtomicU64,
    /// `neuropilot plant` processes that could not be started (their chaos action is skipped).
    plant_spawn_failures: AtomicU64,
    /// Learns refused at the server's or the session's job bound (`limits.max_learn_jobs…`).
    learns_refused: AtomicU64,
    first_errors: Mutex<Vec<String>>,
}

impl Tally {
    fn unexpected(&self, what: String) {
        self.unexpected.fetch_add(1, Ordering::Relaxed);
        let mut v = self.first_errors.lock().unwrap_or_else(|p| p.into_inner());
        if v.len() < 20 {
            v.push(what);
        }
    }

    /// Counts `r` as unexpected unless it is Ok or one of `allowed`.
    fn expect<T>(&self, what: &str, r: Result<T, tonic::Status>, allowed: &[Code]) -> Option<T> {
        match r {
            Ok(v) => Some(v),
            Err(s) if allowed.contains(&s.code()) => None,
            Err(s) => {
                self.unexpected(format!("{what}: {:?} {}", s.code(), s.message()));
                None
            }
        }
    }
}

fn status(e: ClientError) -> tonic::Status {
    match e {
        ClientError::Status(s) => s,
        e => tonic::Status::unavailable(e.to_string()),
    }
}

/// A client of its own with a session of its own (16² unit square, rotation plant), every
/// failure counted as unexpected for `who`.
async fn own_session(url: &str, who: &str, tally: &Tally) -> Option<(Client, proto::SessionInfo)> {
    let Ok(mut c) = Client::connect(url).await else {
        tally.unexpected(format!("the {who} could not connect"));
        return None;
    };
    let req = session(
        world(&[0.0, 0.0], &[1.0, 1.0], &[16, 16], vec![]),
        rotation_plant(std::f64::consts::FRAC_PI_2),
    );
    let info = tally.expect(
        &format!("{who} CreateSession"),
        c.create_session(req).await.map_err(status),
        &[],
    )?;
    Some((c, info))
}

/// The well-behaved client: its own session, corner to corner and back in closed loop (RK4 of
/// the rotation plant on the client), every failure unexpected.
async fn drive_well(url: String, until: Instant, tally: Arc<Tally>) {
    let Some((mut c, info)) = own_session(&url, "driver", &tally).await else {
        return;
    };
    let plant = RotationPlant::new(std::f64::consts::FRAC_PI_2).expect("a valid plant");
    let corners = [[0.85, 0.85], [0.15, 0.15]];
    let mut leg = 0usize;
    let mut next = vec![0.0; 2];
    while Instant::now() < until {
        let Some(mut s) = tally.expect(
            "driver StreamControl",
            c.open_stream(&info.session_id).await.map_err(status),
            &[],
        ) else {
            break;
        };
        let (from, to) = (corners[leg % 2], corners[(leg + 1) % 2]);
        let mut q = from.to_vec();
        for step in 0..600 {
            let r = s
                .tick(&q, (step == 0).then_some(&to[..]), None)
                .await
                .map_err(status);
            let Some(r) = tally.expect("driver tick", r, &[]) else {
                break;
            };
            tally.ticks.fetch_add(1, Ordering::Relaxed);
            if r.reached || Instant::now() >= until {
                break;
            }
            rk4_step(&plant, &q, &r.control, 0.02, &mut next);
            q.copy_from_slice(&next);
        }
        leg += 1;
    }
    let _ = c.close(&info.session_id).await;
}

/// A small session for chaos.
fn chaos_session(rng: &mut Rng) -> proto::CreateSessionRequest {
    let k = 8 + rng.below(24) as u32;
    let obstacles = if rng.below(2) == 0 {
        vec![ball(&[0.5, 0.5], 0.1 + 0.1 * rng.uniform())]
    } else {
        vec![]
    };
    session(
        world(&[0.0, 0.0], &[1.0, 1.0], &[k, k], obstacles),
        rotation_plant(std::f64::consts::FRAC_PI_2),
    )
}

/// A plant process killed (SIGKILL) when dropped.
struct PlantChild(std::process::Child);

impl Drop for PlantChild {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn spawn_plant(name: &str) -> Option<PlantChild> {
    let exe = std::env::current_exe().ok()?;
    std::process::Command::new(exe)
        .args(["plant", "--name", name, "--model", "rotation"])
        .args(["--start", "0.85,0.85", "--dt", "0.002"])
        .args(["--controller-timeout", "1", "--heartbeat", "0.05"])
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .ok()
        .map(PlantChild)
}

/// One chaos action on a fresh session; closes it afterwards.
async fn chaos_once(c: &mut Client, rng: &mut Rng, plants: bool, k: u64, tally: &Tally) {
    let closed_codes = [Code::Aborted, Code::NotFound, Code::Cancelled];
    let Some(info) = tally.expect(
        "chaos CreateSession",
        c.create_session(chaos_session(rng)).await.map_err(status),
        &[],
    ) else {
        return;
    };
    let id = info.session_id.clone();
    let action = rng.below(if plants { 8 } else { 7 });
    tally.actions.fetch_add(1, Ordering::Relaxed);
    let mut raw = c.raw().clone();
    match action {
        // a control stream dropped after a few ticks
        0 => {
            if let Ok(mut s) = c.open_stream(&id).await {
                for t in 0..1 + rng.below(40) {
                    let target = [0.15, 0.15];
                    let r = s
                        .tick(&[0.85, 0.85], (t == 0).then_some(&target[..]), None)
                        .await;
                    if tally.expect("chaos tick", r.map_err(status), &[]).is_none() {
                        break;
                    }
                }
            }
        }
        // a Learn cancelled after a moment
        1 => {
            let req = proto::LearnRequest {
                session_id: id.clone(),
                samples: 1_000_000,
                seed: k,
                ..Default::default()
            };
            if let Some(s) = tally.expect("chaos Learn", raw.learn(req).await, &[]) {
                let mut s = s.into_inner();
                let wait = Duration::from_millis(20 + rng.below(300) as u64);
                let _ = tokio::time::timeout(wait, s.message()).await;
            }
        }
        // the session closed under its stream: the stream ends with ABORTED
        2 => {
            if let Ok(mut s) = c.open_stream(&id).await {
                let target = [0.15, 0.15];
                let _ = s.tick(&[0.85, 0.85], Some(&target), None).await;
                let _ = c.close(&id).await;
                let r = s.tick(&[0.84, 0.85], None, None).await.map_err(status);
                tally.expect("a tick after close", r, &[Code::Aborted, Code::NotFound]);
            }
            return;
        }
        // a server-side Drive, dropped at a random step or run to its end
        3 => {
            let req = proto::DriveRequest {
                session_id: id.clone(),
                start: vec![0.85, 0.85],
                target: vec![0.15, 0.15],
                ..Default::default()
            };
            if let Some(s) = tally.expect(
                "chaos Drive",
                raw.drive(req).await,
                &[Code::FailedPrecondition],
            ) {
                let mut s = s.into_inner();
                let steps = rng.below(400);
                for _ in 0..steps {
                    match s.message().await {
                        Ok(Some(_)) => {}
                        Ok(None) => break,
                        Err(e) => {
                            tally.expect::<()>(
                                "chaos Drive step",
                                Err(e),
                                &[Code::Aborted, Code::DeadlineExceeded],
                            );
                            break;
                        }
                    }
                }
            }
        }
        // a field, sometimes cancelled
        4 => {
            let req = proto::FieldRequest {
                session_id: id.clone(),
                state: vec![0.85, 0.85],
                target: vec![0.15, 0.15],
                samples_per_axis: 1 + rng.below(16) as u32,
            };
            let wait = Duration::from_millis(rng.below(50) as u64);
            if let Ok(r) = tokio::time::timeout(wait, raw.get_field(req)).await {
                tally.expect("chaos GetField", r, &[Code::FailedPrecondition]);
            }
        }
        // new obstacles
        5 => {
            let w = world(
                &[],
                &[],
                &[],
                vec![ball(&[0.3, 0.6], 0.05 + 0.1 * rng.uniform())],
            );
            let req = proto::UpdateWorldRequest {
                session_id: id.clone(),
                world: Some(w),
            };
            tally.expect("chaos UpdateWorld", raw.update_world(req).await, &[]);
        }
        // requests that must be refused, with their statuses
        6 => {
            let huge = session(
                world(&[-1e308, -1e308], &[1e308, 1e308], &[8, 8], vec![]),
                rotation_plant(1.0),
            );
            match raw.create_session(huge).await {
                Err(s) if s.code() == Code::InvalidArgument => {}
                other => tally.unexpected(format!("a box of 1e308: {:?}", other.map(|_| ()))),
            }
            let learn = proto::LearnRequest {
                session_id: id.clone(),
                samples: 100,
                amplitude: 1e9,
                ..Default::default()
            };
            match raw.learn(learn).await {
                Ok(s) => {
                    let mut s = s.into_inner();
                    loop {
                        match s.message().await {
                            Ok(Some(_)) => continue,
                            Err(e) if e.code() == Code::InvalidArgument => break,
                            Err(e) if e.code() == Code::ResourceExhausted => {
                                tally.learns_refused.fetch_add(1, Ordering::Relaxed);
                                break;
                            }
                            other => {
                                tally.unexpected(format!("amplitude 1e9: {:?}", other.map(|_| ())));
                                break;
                            }
                        }
                    }
                }
                Err(e) => tally.unexpected(format!("amplitude 1e9: {e}")),
            }
            let big = session(
                world(&[0.0], &[1.0], &[2_000_000], vec![]),
                proto::PlantSpec {
                    kind: Some(proto::plant_spec::Kind::Linear(proto::LinearPlant {
                        controls: 200_000,
                        f: vec![1.0; 200_000],
                    })),
                    ..Default::default()
                },
            );
            match raw.create_session(big).await {
                Err(s) if s.code() == Code::ResourceExhausted => {}
                other => tally.unexpected(format!("200000 controls: {:?}", other.map(|_| ()))),
            }
        }
        // a plant process killed mid-drive: the drive ends with UNAVAILABLE
        _ => {
            let name = format!("soak-{}-{k}", std::process::id());
            let plant = spawn_plant(&name);
            if plant.is_none() {
                tally.plant_spawn_failures.fetch_add(1, Ordering::Relaxed);
            }
            if let Some(plant) = plant {
                let req = proto::DriveRequest {
                    session_id: id.clone(),
                    target: vec![0.15, 0.15],
                    shm_plant: name,
                    ..Default::default()
                };
                if let Some(s) = tally.expect("plant Drive", raw.drive(req).await, &[]) {
                    let mut s = s.into_inner();
                    let kill_after = Duration::from_millis(100 + rng.below(500) as u64);
                    let t0 = Instant::now();
                    let mut plant = Some(plant);
                    loop {
                        let left = kill_after.saturating_sub(t0.elapsed());
                        if plant.is_some() && left.is_zero() {
                            drop(plant.take());
                            tally.plants_killed.fetch_add(1, Ordering::Relaxed);
                        }
                        let wait = if plant.is_some() {
                            left
                        } else {
                            Duration::from_secs(30)
                        };
                        match tokio::time::timeout(wait, s.message()).await {
                            Err(_) if plant.is_some() => continue,
                            Err(_) => {
                                tally.unexpected("a killed plant's drive did not end".into());
                                break;
                            }
                            Ok(Ok(Some(_))) => {}
                            Ok(Ok(None)) => break,
                            Ok(Err(e)) => {
                                tally.expect::<()>(
                                    "plant drive",
                                    Err(e),
                                    &[Code::Unavailable, Code::Aborted],
                                );
                                break;
                            }
                        }
                    }
                }
            }
        }
    }
    tally.expect(
        "chaos CloseSession",
        c.close(&id).await.map_err(status),
        &closed_codes,
    );
}

async fn chaos(url: String, until: Instant, seed: u64, plants: bool, tally: Arc<Tally>) {
    let Ok(mut c) = Client::connect(&url).await else {
        tally.unexpected("a chaos client could not connect".into());
        return;
    };
    let mut rng = Rng::new(seed);
    let mut k = seed << 20;
    while Instant::now() < until {
        k += 1;
        chaos_once(&mut c, &mut rng, plants, k, &tally).await;
    }
}

/// Health every 20 ms; latencies in ms.
async fn probe(
    url: String,
    stop: tokio_util::sync::CancellationToken,
    tally: Arc<Tally>,
) -> Vec<f64> {
    let mut out = Vec::new();
    let Ok(ch) = tonic::transport::Endpoint::from_shared(url) else {
        return out;
    };
    let Ok(ch) = ch.connect().await else {
        tally.unexpected("the health prober could not connect".into());
        return out;
    };
    let mut h = tonic_health::pb::health_client::HealthClient::new(ch);
    while !stop.is_cancelled() {
        let t0 = Instant::now();
        let r = h
            .check(tonic_health::pb::HealthCheckRequest {
                service: String::new(),
            })
            .await;
        out.push(t0.elapsed().as_secs_f64() * 1e3);
        tally.expect("health", r, &[]);
        tokio::select! {
            _ = tokio::time::sleep(Duration::from_millis(20)) => {}
            _ = stop.cancelled() => {}
        }
    }
    out
}

/// How long the server takes to stop work whose client went away: on a session of its own, a
/// Learn of many samples is started, its first message awaited, then its stream dropped (or,
/// every third time, its whole connection); the time until ListSessions
/// shows the session with no stream running is the time the work took to stop (polled every
/// millisecond, so an upper bound). Millisecond figures, as many as fit until `stop`.
async fn cancels(
    url: String,
    stop: tokio_util::sync::CancellationToken,
    tally: Arc<Tally>,
) -> Vec<f64> {
    let mut out = Vec::new();
    let Some((mut c, info)) = own_session(&url, "canceller", &tally).await else {
        return out;
    };
    let id = info.session_id;
    let learn = proto::LearnRequest {
        session_id: id.clone(),
        samples: 50_000_000,
        // a first report soon, then the babbling goes on
        report_every: 200,
        ..Default::default()
    };
    let mut k = 0u64;
    while !stop.is_cancelled() {
        k += 1;
        let mut own = if k % 3 == 0 {
            match Client::connect(&url).await {
                Ok(x) => Some(x),
                Err(e) => {
                    tally.unexpected(format!("the canceller could not connect: {e}"));
                    break;
                }
            }
        } else {
            None
        };
        let mut raw = match own.as_mut() {
            Some(x) => x.raw().clone(),
            None => c.raw().clone(),
        };
        // the first message says the babbling runs; then the client goes away (its stream
        // dropped, and every third time its connection too)
        let r = raw.learn(learn.clone()).await;
        let (started, t0) = match tally.expect("canceller Learn", r, &[]) {
            Some(s) => {
                let mut s = s.into_inner();
                match s.message().await {
                    Ok(Some(_)) => (Some(true), Instant::now()),
                    // the job bounds were reached by the chaos: not a fault, try again
                    Err(e) if e.code() == Code::ResourceExhausted => {
                        tally.learns_refused.fetch_add(1, Ordering::Relaxed);
                        (None, Instant::now())
                    }
                    _ => (Some(false), Instant::now()),
                }
            }
            None => (Some(false), Instant::now()),
        };
        drop(raw);
        drop(own);
        let Some(started) = started else {
            tokio::select! {
                _ = tokio::time::sleep(Duration::from_millis(50)) => {}
                _ = stop.cancelled() => {}
            }
            continue;
        };
        if !started {
            tally.unexpected("the canceller's work ended before it was cancelled".into());
            continue;
        }
        loop {
            let r = c.raw().list_sessions(proto::ListSessionsRequest {}).await;
            let Some(list) = tally.expect("canceller ListSessions", r, &[]) else {
                break;
            };
            let running = list
                .into_inner()
                .sessions
                .iter()
                .any(|x| x.session_id == id && x.active_streams > 0);
            if !running {
                out.push(t0.elapsed().as_secs_f64() * 1e3);
                break;
            }
            if t0.elapsed() > Duration::from_secs(30) {
                tally.unexpected("cancelled work did not stop within 30 s".into());
                out.push(t0.elapsed().as_secs_f64() * 1e3);
                break;
            }
            tokio::time::sleep(Duration::from_millis(1)).await;
        }
        tokio::select! {
            _ = tokio::time::sleep(Duration::from_millis(200)) => {}
            _ = stop.cancelled() => {}
        }
    }
    let _ = c.close(&id).await;
    out
}

/// Waits up to `within` for the threads and descriptors of `pid` to come back to `start`'s
/// (idle blocking threads leave after their keep-alive); the stats then.
async fn settle(pid: Option<u32>, start: ProcessStats, within: Duration) -> Option<ProcessStats> {
    let t0 = Instant::now();
    loop {
        let now = process_stats(pid)?;
        if (now.threads <= start.threads && now.fds <= start.fds) || t0.elapsed() >= within {
            return Some(now);
        }
        tokio::time::sleep(Duration::from_millis(250)).await;
    }
}

/// `sessions` clients (`drivers` of them well-behaved) until `until`.
async fn load(
    url: &str,
    sessions: usize,
    drivers: usize,
    until: Instant,
    o: &SoakOptions,
    tally: &Arc<Tally>,
) -> Result<(), AppError> {
    let mut clients = Vec::new();
    for d in 0..sessions {
        let (url, tally) = (url.to_string(), tally.clone());
        let seed = o.seed.wrapping_mul(1000).wrapping_add(d as u64);
        clients.push(if d < drivers {
            tokio::spawn(drive_well(url, until, tally))
        } else {
            tokio::spawn(chaos(url, until, seed, o.plants, tally))
        });
    }
    for c in clients {
        c.await?;
    }
    Ok(())
}

/// Runs the soak and reports JSON.
pub async fn run(o: &SoakOptions) -> Result<Value, AppError> {
    let (server, url) = match &o.server {
        Some(a) if a.contains("://") => (None, a.clone()),
        Some(a) => (None, format!("http://{a}")),
        None => {
            let s = RunningServer::start_local().await?;
            let url = s.url();
            (Some(s), url)
        }
    };
    let pid = if server.is_some() { None } else { o.server_pid };
    let measured = server.is_some() || o.server_pid.is_some();
    let stats = || if measured { process_stats(pid) } else { None };
    // the same load for a while first, so that what is made once (pools, lazily started
    // threads, the allocator's arenas) is there before the start is measured: with plants,
    // memory reaches its working set only after minutes (+16 % over a first five minutes, +3 %
    // over the next five), so by default the warm-up is as long as the measured run
    let tally = Arc::new(Tally::default());
    let sessions = o.sessions.max(2);
    let drivers = (sessions / 5).max(1);
    let warmup = o.warmup_seconds.unwrap_or(o.seconds.max(5.0));
    let warm = Instant::now() + Duration::from_secs_f64(warmup.min(o.seconds));
    load(&url, sessions, drivers, warm, o, &tally).await?;
    let warm_errors = tally.unexpected.load(Ordering::Relaxed);
    // every counter below is of the measured run only
    let tally = Arc::new(Tally::default());
    let start = match stats() {
        Some(s) => settle(pid, s, Duration::from_secs(5)).await,
        None => None,
    };
    let until = Instant::now() + Duration::from_secs_f64(o.seconds.max(0.0));
    let stop = tokio_util::sync::CancellationToken::new();
    let prober = tokio::spawn(probe(url.clone(), stop.clone(), tally.clone()));
    let canceller = tokio::spawn(cancels(url.clone(), stop.clone(), tally.clone()));
    load(&url, sessions, drivers, until, o, &tally).await?;
    stop.cancel();
    let mut health = prober.await?;
    let mut cancelled = canceller.await?;
    let p99 = percentile(&mut health, 0.99);
    let cancel_p99 = percentile(&mut cancelled, 0.99);
    let cancel_max = cancelled.last().copied();
    let end = match start {
        Some(s) => settle(pid, s, Duration::from_secs(30)).await,
        None => None,
    };
    if let Some(s) = server {
        s.shutdown().await?;
    }
    let first: Vec<String> = tally
        .first_errors
        .lock()
        .unwrap_or_else(|p| p.into_inner())
        .clone();
    let f = |s: Option<ProcessStats>, pick: fn(&ProcessStats) -> u64| s.as_ref().map(pick);
    Ok(json!({
        "errors_unexpected": tally.unexpected.load(Ordering::Relaxed),
        "threads_start": f(start, |s| s.threads),
        "threads_end": f(end, |s| s.threads),
        "rss_start": f(start, |s| s.rss),
        "rss_end": f(end, |s| s.rss),
        "rss_peak": f(end, |s| s.rss_peak),
        "rss_anon_start": f(start, |s| s.rss_anon),
        "rss_anon_end": f(end, |s| s.rss_anon),
        "rss_shmem_start": f(start, |s| s.rss_shmem),
        "rss_shmem_end": f(end, |s| s.rss_shmem),
        "fds_start": f(start, |s| s.fds),
        "fds_end": f(end, |s| s.fds),
        "ticks": tally.ticks.load(Ordering::Relaxed),
        "health_p99_ms": p99,
        "health_checks": health.len(),
        "cancel_p99_ms": cancel_p99,
        "cancel_max_ms": cancel_max,
        "cancels": cancelled.len(),
        "chaos_actions": tally.actions.load(Ordering::Relaxed),
        "plants_killed": tally.plants_killed.load(Ordering::Relaxed),
        "plant_spawn_failures": tally.plant_spawn_failures.load(Ordering::Relaxed),
        "learns_refused": tally.learns_refused.load(Ordering::Relaxed),
        "errors_during_warmup": warm_errors,
        "warmup_seconds": warmup,
        "first_errors": first,
        "sessions": sessions,
        "drivers": drivers,
        "seconds": o.seconds,
        "seed": o.seed,
        "server": o.server.clone().unwrap_or_else(|| "in-process".into()),
    }))
}

/// The `q` quantile of `v` (sorted in place), nearest rank; `None` for no values.
fn percentile(v: &mut [f64], q: f64) -> Option<f64> {
    v.sort_by(f64::total_cmp);
    v.get(((v.len().max(1) - 1) as f64 * q).round() as usize)
        .copied()
}
