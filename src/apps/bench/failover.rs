//! `neuropilot bench failover`: what a session costs a client when its replica drains under a
//! drive. Two replicas run in this process; a client of both ([`Client::connect_any`]) creates
//! the session of `bench maps` on a Moving AI map and drives its longest scenario; after `at`
//! ticks the replica serving it is told to stop (the path of SIGTERM: it drains), its next reply
//! says `draining`, and the client creates the session again on the other replica (primed with
//! one tick, while the draining one still answers) and carries on there. The stall the client
//! sees is what it waited for the switch plus the first tick on the new replica, against the
//! warm ticks around it; `recreate_ms` is what the re-creation took in the background.

use super::maps::{maps_in, request, BenchError, DT, SPEED};
use crate::apps::scenarios::parse_scen;
use crate::client::{Client, LoopEnd};
use crate::grpc::RunningServer;
use serde_json::{json, Value};
use std::path::Path;
use std::time::Instant;

fn median(mut v: Vec<f64>) -> f64 {
    if v.is_empty() {
        return 0.0;
    }
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// `rounds` fail-overs on `map` (each with two fresh replicas), the home replica stopped after
/// `at` ticks, the client ticking at `rate` Hz (0 = as fast as it goes); medians over the rounds.
pub async fn run(map: &Path, rounds: usize, at: usize, rate: f64) -> Result<Value, BenchError> {
    let dir = map.parent().unwrap_or(Path::new("."));
    let scen = maps_in(dir)?
        .into_iter()
        .find(|(m, _)| m.file_name() == map.file_name())
        .map(|(_, s)| s)
        .ok_or_else(|| BenchError::Io {
            path: map.display().to_string(),
            why: "no scenario file beside the map (X.map.scen or X-*.scen)".into(),
        })?;
    let text = std::fs::read_to_string(&scen).map_err(|e| BenchError::Io {
        path: scen.display().to_string(),
        why: e.to_string(),
    })?;
    // the longest scenario: the drive is still under way when its replica stops
    let sc = parse_scen(&scen.display().to_string(), &text)?
        .into_iter()
        .max_by(|a, b| a.optimal.total_cmp(&b.optimal))
        .ok_or_else(|| BenchError::Io {
            path: scen.display().to_string(),
            why: "no scenario".into(),
        })?;
    let start = [sc.start[0] as f64 + 0.5, sc.start[1] as f64 + 0.5];
    let goal = [sc.goal[0] as f64 + 0.5, sc.goal[1] as f64 + 0.5];
    let budget = (sc.optimal / (SPEED * DT) * 5.0) as usize + 1_000;
    let req = request(map)?;

    let (mut create, mut first, mut recreate, mut after, mut stall, mut warm, mut waited) =
        (vec![], vec![], vec![], vec![], vec![], vec![], vec![]);
    let (mut reached, mut failovers, mut prepared, mut neurons) = (0, 0, 0, 0);
    for _ in 0..rounds {
        let mut servers = Vec::new();
        for _ in 0..2 {
            servers.push(Some(
                RunningServer::start_local()
                    .await
                    .map_err(|e| BenchError::Serve(e.to_string()))?,
            ));
        }
        let urls: Vec<String> = servers.iter().flatten().map(|s| s.url()).collect();
        // the client on a thread and runtime of its own, so that pacing it blocks nothing of
        // the servers'; the home replica is stopped on theirs
        let (tx, rx) = std::sync::mpsc::channel::<usize>();
        let req = req.clone();
        let client = std::thread::spawn(move || -> Result<_, BenchError> {
            let rt = tokio::runtime::Builder::new_current_thread()
                .enable_all()
                .build()
                .map_err(|e| BenchError::Serve(e.to_string()))?;
            rt.block_on(async {
                let refs: Vec<&str> = urls.iter().map(String::as_str).collect();
                let mut client = Client::connect_any(&refs).await?;
                let t0 = Instant::now();
                let info = client.create_session(req).await?;
                let create_ms = t0.elapsed().as_secs_f64() * 1e3;
                let home = urls
                    .iter()
                    .position(|u| Some(u.as_str()) == client.replica_of(&info.session_id))
                    .unwrap_or(0);
                let (mut ticks, mut next) = (0usize, Instant::now());
                let period = (rate > 0.0).then(|| std::time::Duration::from_secs_f64(1.0 / rate));
                let run = client
                    .drive(
                        &info.session_id,
                        &start,
                        &goal,
                        |q, u, dt| {
                            ticks += 1;
                            if ticks == at {
                                let _ = tx.send(home);
                            }
                            if let Some(p) = period {
                                next += p;
                                std::thread::sleep(next.saturating_duration_since(Instant::now()));
                            }
                            q.iter().zip(u).map(|(x, v)| x + dt * v).collect()
                        },
                        DT,
                        budget,
                    )
                    .await?;
                drop(tx);
                Ok((run, create_ms, info.active_neurons))
            })
        });
        // the home replica is told to stop, as SIGTERM does; it drains
        let mut servers = servers;
        let stopping = match tokio::task::spawn_blocking(move || rx.recv()).await {
            Ok(Ok(home)) => servers[home].take().map(|s| tokio::spawn(s.shutdown())),
            _ => None,
        };
        let (run, create_ms, active) = tokio::task::spawn_blocking(move || client.join())
            .await
            .map_err(|e| BenchError::Serve(e.to_string()))?
            .map_err(|_| BenchError::Serve("the client thread panicked".into()))??;
        if let Some(h) = stopping {
            let _ = h.await;
        }
        neurons = active;
        create.push(create_ms);
        for s in servers.into_iter().flatten() {
            let _ = s.shutdown().await;
        }
        reached += usize::from(run.end == LoopEnd::Reached);
        failovers += run.failovers;
        first.extend(run.round_trip_ms.first().copied());
        let moved: Vec<usize> = run.moves.iter().map(|m| m.step).collect();
        for m in &run.moves {
            recreate.push(m.recreate_ms);
            waited.push(m.waited_ms);
            prepared += usize::from(m.prepared);
            let tick = run.round_trip_ms.get(m.step).copied().unwrap_or(0.0);
            after.push(tick);
            stall.push(m.waited_ms + tick);
        }
        warm.extend(
            run.round_trip_ms
                .iter()
                .enumerate()
                .filter(|(i, _)| *i > 0 && !moved.contains(i))
                .map(|(_, t)| *t),
        );
    }
    let tick = median(warm);
    let stall_ms = median(stall);
    Ok(json!({
        "map": map.file_stem().unwrap_or_default().to_string_lossy(),
        "neurons": neurons,
        "rounds": rounds,
        "rate_hz": rate,
        "reached": reached,
        "failovers": failovers,
        "create_ms": median(create),
        "first_tick_ms": median(first),
        "prepared": prepared,
        "recreate_ms": median(recreate),
        "waited_ms": median(waited),
        "first_tick_after_move_ms": median(after),
        "stall_ms": stall_ms,
        "tick_p50_ms": tick,
        "stall_over_tick": if tick > 0.0 { stall_ms / tick } else { 0.0 },
    }))
}
