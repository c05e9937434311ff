//! The closed-loop bench: the paper's rotation plant driven corner to corner over gRPC on loopback
//! (client integrates RK4 itself, one StreamControl stream per session), next to the same loop by
//! direct [`Controller::tick`] calls in the same process, so the cost of actors + gRPC is a
//! measured difference and ratio.

use crate::apps::AppError;
use crate::client::{compute_ms, rotation_plant, session, world, Client};
use crate::grpc::proto;
use crate::grpc::RunningServer;
use crate::model::closed_loop::{Controller, ControllerConfig};
use crate::model::control::PrewiredCommands;
use crate::model::grid::Lattice;
use crate::model::obstacles::Obstacles;
use crate::model::plant::{rk4_step, Plant, RotationPlant};
use serde_json::{json, Value};
use std::sync::Arc;
use std::time::{Duration, Instant};

const START: [f64; 2] = [0.9, 0.9];
const TARGET: [f64; 2] = [0.1, 0.1];

/// A session on a `cells`² lattice over the unit square, no obstacles, driving the paper's
/// rotation plant (α_max = π/2) with prewired commands: the benches' common world.
pub fn rotation_session(cells: u32) -> proto::CreateSessionRequest {
    session(
        world(&[0.0, 0.0], &[1.0, 1.0], &[cells, cells], vec![]),
        rotation_plant(std::f64::consts::FRAC_PI_2),
    )
}

fn percentile(sorted: &[f64], p: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let i = ((sorted.len() - 1) as f64 * p).round() as usize;
    sorted[i]
}

fn summary(mut us: Vec<f64>) -> Value {
    us.sort_by(f64::total_cmp);
    let mean = us.iter().sum::<f64>() / us.len().max(1) as f64;
    json!({"p50_us": percentile(&us, 0.5), "p99_us": percentile(&us, 0.99), "mean_us": mean, "n": us.len()})
}

/// The corner-to-corner loop by direct library calls; returns per-tick latencies (µs).
fn direct(cells: u32, ticks: usize) -> Result<Vec<f64>, AppError> {
    let k = cells as usize;
    let disc = Arc::new(Lattice::new(&[0.0, 0.0], &[1.0, 1.0], &[k, k], false)?);
    let plant: Arc<dyn Plant> = Arc::new(RotationPlant::new(std::f64::consts::FRAC_PI_2)?);
    let mut c = Controller::new(
        disc.clone(),
        Obstacles::none(disc.as_ref()),
        Arc::new(PrewiredCommands::new(plant.clone())),
        ControllerConfig::default(),
    )?;
    let dt = 0.25 / k as f64;
    let mut q = START.to_vec();
    let mut next = vec![0.0; 2];
    let mut out = Vec::with_capacity(ticks);
    for i in 0..ticks {
        let t0 = Instant::now();
        let tick = c.tick(&q, if i == 0 { Some(&TARGET) } else { None })?;
        out.push(t0.elapsed().as_secs_f64() * 1e6);
        if tick.reached {
            q = START.to_vec();
            continue;
        }
        rk4_step(plant.as_ref(), &q, &tick.control, dt, &mut next);
        std::mem::swap(&mut q, &mut next);
    }
    Ok(out)
}

struct StreamResult {
    latency_us: Vec<f64>,
    compute_us: Vec<f64>,
    wall: Duration,
    laps: usize,
}

async fn one_stream(url: String, cells: u32, ticks: usize) -> Result<StreamResult, AppError> {
    let mut client = Client::connect(&url).await?;
    let info = client.create_session(rotation_session(cells)).await?;
    let plant = RotationPlant::new(std::f64::consts::FRAC_PI_2)?;
    let mut stream = client.open_stream(&info.session_id).await?;
    let dt = 0.25 / cells as f64;
    let mut q = START.to_vec();
    let mut next = vec![0.0; 2];
    let mut res = StreamResult {
        latency_us: Vec::with_capacity(ticks),
        compute_us: Vec::with_capacity(ticks),
        wall: Duration::ZERO,
        laps: 0,
    };
    let begin = Instant::now();
    for seq in 0..ticks {
        let t0 = Instant::now();
        let r = stream
            .tick(&q, (seq == 0).then_some(&TARGET[..]), None)
            .await?;
        res.latency_us.push(t0.elapsed().as_secs_f64() * 1e6);
        res.compute_us.push(compute_ms(&r) * 1e3);
        if r.reached {
            res.laps += 1;
            q = START.to_vec();
            continue;
        }
        rk4_step(&plant, &q, &r.control, dt, &mut next);
        std::mem::swap(&mut q, &mut next);
    }
    res.wall = begin.elapsed();
    drop(stream);
    let _ = client.close(&info.session_id).await;
    Ok(res)
}

/// Runs the bench: `streams` concurrent closed loops of `ticks` ticks each on a `cells`² world.
pub async fn grpc(cells: u32, ticks: usize, streams: usize) -> Result<Value, AppError> {
    let ticks = ticks.max(10);
    let streams = streams.max(1);
    let direct_us = tokio::task::spawn_blocking(move || direct(cells, ticks)).await??;
    let server = RunningServer::start_local().await?;
    let url = server.url();
    let mut tasks = Vec::new();
    for _ in 0..streams {
        tasks.push(tokio::spawn(one_stream(url.clone(), cells, ticks)));
    }
    let mut results = Vec::new();
    for t in tasks {
        results.push(t.await??);
    }
    server.shutdown().await?;
    let mut lat = Vec::new();
    let mut compute = Vec::new();
    let mut per_tick_overhead = Vec::new();
    let mut rates = Vec::new();
    for r in &results {
        lat.extend_from_slice(&r.latency_us);
        per_tick_overhead.extend(r.latency_us.iter().zip(&r.compute_us).map(|(l, c)| l - c));
        compute.extend_from_slice(&r.compute_us);
        rates.push(r.latency_us.len() as f64 / r.wall.as_secs_f64());
    }
    let mut sorted_direct = direct_us.clone();
    sorted_direct.sort_by(f64::total_cmp);
    let mut sorted_lat = lat.clone();
    sorted_lat.sort_by(f64::total_cmp);
    let (g50, d50) = (
        percentile(&sorted_lat, 0.5),
        percentile(&sorted_direct, 0.5),
    );
    let (g99, d99) = (
        percentile(&sorted_lat, 0.99),
        percentile(&sorted_direct, 0.99),
    );
    Ok(json!({
        "bench": "grpc closed loop, rotation plant alpha_max=pi/2, (0.9,0.9) -> (0.1,0.1), client-side RK4",
        "world": format!("{cells}x{cells} unit square"),
        "streams": streams,
        "ticks_per_stream": ticks,
        "laps_completed": results.iter().map(|r| r.laps).sum::<usize>(),
        "grpc_round_trip": summary(lat),
        "server_layer_compute": summary(compute),
        "direct_library_tick": summary(direct_us),
        "round_trip_minus_layer_compute": summary(per_tick_overhead),
        "replies_per_second_per_stream": rates.iter().sum::<f64>() / rates.len() as f64,
        "direct_ticks_per_second": 1e6 / (sorted_direct.iter().sum::<f64>() / sorted_direct.len() as f64),
        "overhead_p50_us": g50 - d50,
        "overhead_p99_us": g99 - d99,
        "ratio_p50": g50 / d50,
    }))
}

/// Babbling through the `Learn` RPC, side by side in one run: against the session's plant model
/// and against a plant process over shared memory (the rotation plant, α_max = π/2, on a
/// `cells`² unit square). Returns samples per second and the final errors of both.
pub async fn learn_rpc(cells: u32, samples: u64, seed: u64) -> Result<Value, AppError> {
    let name = format!("bench-learn-{}", std::process::id());
    let io = |what: &str| {
        let what = what.to_string();
        move |source| AppError::Io { what, source }
    };
    let exe = std::env::current_exe().map_err(io("finding this executable"))?;
    let mut plant = std::process::Command::new(exe)
        .args(["plant", "--name", &name, "--model", "rotation"])
        .args(["--start", "0.5,0.5", "--dt", "0.005"])
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .map_err(io("spawning the plant process"))?;
    let run = async {
        let server = RunningServer::start_local().await?;
        let mut client = Client::connect(&server.url()).await?;
        let mut out = serde_json::Map::new();
        for (key, shm) in [("model_plant", ""), ("shm_plant", name.as_str())] {
            let info = client.create_session(rotation_session(cells)).await?;
            let t0 = Instant::now();
            let mut s = client
                .raw()
                .learn(proto::LearnRequest {
                    session_id: info.session_id,
                    samples,
                    seed,
                    shm_plant: shm.into(),
                    report_every: samples,
                    ..Default::default()
                })
                .await?
                .into_inner();
            let mut last = None;
            while let Some(p) = s.message().await? {
                last = Some(p);
            }
            let p =
                last.ok_or_else(|| AppError::Failed("the Learn RPC sent no progress".into()))?;
            out.insert(
                key.into(),
                json!({
                    "samples": p.samples_done,
                    "samples_per_second": p.samples_per_second,
                    "wall_seconds": t0.elapsed().as_secs_f64(),
                    "error_mean": p.error_mean,
                    "error_max": p.error_max,
                    "speed_field_deg": p.speed_field_deg,
                    "observed_error_deg": p.observed_error_deg,
                }),
            );
        }
        let _ = server.shutdown().await;
        Ok::<_, AppError>(Value::Object(out))
    };
    let r = run.await;
    let _ = plant.kill();
    let _ = plant.wait();
    Ok(json!({
        "bench": "Learn RPC: babbling against the model plant and against a plant process over shared memory",
        "world": format!("{cells}x{cells} unit square, rotation plant alpha_max = pi/2"),
        "results": r?,
    }))
}
