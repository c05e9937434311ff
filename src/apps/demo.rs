//! `neuropilot demo`: the paper's nonlinear plant (Eq. 17, α_max = π/2) simulated in a separate
//! process (`neuropilot plant`) and driven over shared memory from the upper-right to the
//! lower-left corner of the unit square, around an obstacle in the middle.
//!
//! Everything goes the way a user's deployment goes: the gRPC service starts in-process (on a
//! free loopback port), a gRPC client creates a session (the three layer actors) and asks it to
//! `Drive` the plant process (`DriveRequest.shm_plant`). The loop closes over shared memory on
//! the server's bridge thread; the client only watches the stream of steps (progress bar), then
//! asks `GetField` for the picture. Writes `trajectory.csv`, `demo.png` (the equilibrium field at
//! the start, the obstacle, the planned speed field and the path) and `summary.json` into the
//! output directory, and exits 0 when the target is reached.

use crate::apps::plot::{self, Heat, Panel};
use crate::grpc::proto::controller_client::ControllerClient;
use crate::grpc::proto::{self, plant_spec};
use crate::grpc::RunningServer;
use crate::model::closed_loop::dist;
use crate::model::obstacles::{Obstacle, Obstacles};
use anyhow::{Context, Result};
use serde_json::json;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

/// Settings of `neuropilot demo`.
#[derive(Debug, Clone)]
pub struct DemoOptions {
    /// Output directory.
    pub out: PathBuf,
    /// Neurons per axis.
    pub cells: usize,
    /// Integration step of the plant process (simulated seconds).
    pub dt: f64,
    /// Step budget.
    pub max_steps: u64,
    /// No progress bar.
    pub quiet: bool,
}

/// Start, target and obstacle of the demo.
pub const START: [f64; 2] = [0.9, 0.9];
/// The target (lower-left).
pub const TARGET: [f64; 2] = [0.1, 0.1];
/// The obstacle: a box in the middle.
pub const OBSTACLE: ([f64; 2], [f64; 2]) = ([0.35, 0.35], [0.65, 0.65]);

fn session_request(cells: usize) -> proto::CreateSessionRequest {
    proto::CreateSessionRequest {
        world_ref: String::new(),
        world: Some(proto::WorldSpec {
            lower: vec![0.0, 0.0],
            upper: vec![1.0, 1.0],
            cells: vec![cells as u32, cells as u32],
            obstacles: vec![proto::Obstacle {
                shape: Some(proto::obstacle::Shape::Box(proto::Box {
                    lower: OBSTACLE.0.to_vec(),
                    upper: OBSTACLE.1.to_vec(),
                })),
            }],
            ..Default::default()
        }),
        plant: Some(proto::PlantSpec {
            kind: Some(plant_spec::Kind::Rotation(proto::RotationPlant {
                alpha_max: std::f64::consts::FRAC_PI_2,
            })),
            ..Default::default()
        }),
        controller: None,
    }
}

/// What the watching client saw.
struct Watched {
    steps: Vec<proto::DriveStep>,
    outcome: String,
    field: Option<proto::Field>,
    session: Option<proto::SessionInfo>,
}

async fn drive_through_the_service(
    args: &DemoOptions,
    plant_name: &str,
    bar: &indicatif::ProgressBar,
) -> Result<Watched> {
    let server = RunningServer::start_local()
        .await
        .context("starting the in-process service")?;
    let mut client = ControllerClient::connect(server.url())
        .await
        .context("connecting to the in-process service")?;
    let info = client
        .create_session(session_request(args.cells))
        .await
        .context("CreateSession")?
        .into_inner();
    let d0 = dist(&START, &TARGET);
    let mut stream = client
        .drive(proto::DriveRequest {
            session_id: info.session_id.clone(),
            target: TARGET.to_vec(),
            max_steps: args.max_steps.min(u32::MAX as u64) as u32,
            shm_plant: plant_name.to_string(),
            ..Default::default()
        })
        .await
        .context("Drive")?
        .into_inner();
    let mut steps = vec![];
    let outcome = loop {
        match tokio::time::timeout(Duration::from_secs(30), stream.message()).await {
            Ok(Ok(Some(step))) => {
                let d = step.reply.as_ref().map_or(d0, |r| r.distance_to_target);
                bar.set_position(((1.0 - d / d0).clamp(0.0, 1.0) * 1000.0) as u64);
                if steps.len() % 16 == 0 {
                    bar.set_message(format!(
                        "step {} at ({:.3}, {:.3}), {d:.3} to go",
                        step.step, step.state[0], step.state[1]
                    ));
                }
                let reached = step.reply.as_ref().is_some_and(|r| r.reached);
                steps.push(step);
                if reached {
                    break "reached".to_string();
                }
            }
            Ok(Ok(None)) => break "the stream ended before the target".into(),
            Ok(Err(status)) => break format!("{:?}: {}", status.code(), status.message()),
            Err(_) => break "no progress for 30 s".into(),
        }
    };
    drop(stream);
    let field = client
        .get_field(proto::FieldRequest {
            session_id: info.session_id.clone(),
            state: START.to_vec(),
            target: TARGET.to_vec(),
            samples_per_axis: 12,
        })
        .await
        .ok()
        .map(|r| r.into_inner());
    let session = client
        .get_session(proto::SessionRef {
            session_id: info.session_id.clone(),
        })
        .await
        .ok()
        .map(|r| r.into_inner());
    server.shutdown().await.context("stopping the service")?;
    Ok(Watched {
        steps,
        outcome,
        field,
        session,
    })
}

/// Runs the demo; returns its summary.
pub fn run(args: &DemoOptions) -> Result<serde_json::Value> {
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    let name = format!("demo-{}", std::process::id());
    let exe = std::env::current_exe().context("locating the neuropilot binary")?;
    let start_arg = format!("{},{}", START[0], START[1]);
    let plant_proc = Command::new(exe)
        .args(["plant", "--name", &name, "--model", "rotation"])
        .args(["--alpha-max", &std::f64::consts::FRAC_PI_2.to_string()])
        .args(["--start", &start_arg, "--dt", &args.dt.to_string()])
        .args([
            "--max-steps",
            &(args.max_steps + 1).to_string(),
            "--exit-when-reached",
            "--record-latency",
        ])
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .context("spawning the plant process")?;
    let plant_pid = plant_proc.id();
    let guard = KillOnDrop(Some(plant_proc));

    let bar = if args.quiet {
        indicatif::ProgressBar::hidden()
    } else {
        indicatif::ProgressBar::new(1000)
    };
    bar.set_style(
        indicatif::ProgressStyle::with_template("{spinner} [{elapsed_precise}] {bar:40} {msg}")
            .expect("template"),
    );
    let t0 = Instant::now();
    let watched = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .context("starting the async runtime")?
        .block_on(drive_through_the_service(args, &name, &bar))?;
    let wall = t0.elapsed();
    bar.finish_and_clear();
    let report = guard.report(Duration::from_secs(10));

    // the path, as the plant published it; the final state from the plant's report
    let steps = &watched.steps;
    let mut path: Vec<[f64; 2]> = steps.iter().map(|s| [s.state[0], s.state[1]]).collect();
    if let Some(fin) = report.as_ref().and_then(|r| r["state"].as_array()) {
        if let (Some(x), Some(y)) = (fin[0].as_f64(), fin[1].as_f64()) {
            if path.last() != Some(&[x, y]) {
                path.push([x, y]);
            }
        }
    }
    let path_length: f64 = path.windows(2).map(|w| dist(&w[0], &w[1])).sum();
    let obstacles = Obstacles::new(
        &[0.0, 0.0],
        &[1.0, 1.0],
        vec![Obstacle::cuboid(&OBSTACLE.0, &OBSTACLE.1)],
    )?;
    let collided = path.iter().any(|q| obstacles.contains(q));
    let n = steps.len().max(1) as f64;
    let layer_us = |k: usize| {
        steps
            .iter()
            .filter_map(|s| s.reply.as_ref()?.timings)
            .map(|t| [t.discretizing_ns, t.interneuron_ns, t.control_ns][k])
            .sum::<u64>() as f64
            / n
            / 1e3
    };
    let reached = watched.outcome == "reached";
    let skipped = steps
        .last()
        .map_or(0, |s| (s.step + 1).saturating_sub(steps.len() as u64));

    write_csv(&args.out.join("trajectory.csv"), steps)?;
    draw(
        &args.out.join("demo.png"),
        args.cells,
        watched.field.as_ref(),
        &path,
    )?;
    let summary = json!({
        "outcome": watched.outcome,
        "reached": reached,
        "path": "gRPC client -> in-process service (session actors) -> bridge thread -> shared memory -> plant process",
        "plant": "rotation (Eq. 17), alpha_max = pi/2, separate process over shared memory",
        "plant_pid": plant_pid,
        "world": format!("{0}x{0} unit square, box obstacle [0.35,0.65]^2", args.cells),
        "start": START,
        "target": TARGET,
        "steps": steps.len(),
        "steps_skipped_by_the_watcher": skipped,
        "simulated_seconds": steps.last().map_or(0.0, |s| s.time + args.dt),
        "wall_seconds": wall.as_secs_f64(),
        "path_length": path_length,
        "straight_line": dist(&START, &TARGET),
        "entered_obstacle": collided,
        "mean_layer_us": {
            "discretizing": layer_us(0),
            "interneuron": layer_us(1),
            "control": layer_us(2),
        },
        "shm_round_trip": report.as_ref().map(|r| r["round_trip"].clone()),
        "session": watched.session.as_ref().map(|s| json!({
            "session_id": s.session_id,
            "neurons": s.neurons,
            "active_neurons": s.active_neurons,
            "solver": s.solver,
            "commands": s.commands,
        })),
        "plant_report": report,
        "files": ["trajectory.csv", "demo.png", "summary.json"],
    });
    std::fs::write(
        args.out.join("summary.json"),
        serde_json::to_string_pretty(&summary)?,
    )?;
    Ok(summary)
}

struct KillOnDrop(Option<std::process::Child>);

impl KillOnDrop {
    /// Waits (bounded) for the plant to exit and parses its JSON report.
    fn report(mut self, within: Duration) -> Option<serde_json::Value> {
        let child = self.0.take()?;
        let pid = child.id();
        let (tx, rx) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            let _ = tx.send(child.wait_with_output());
        });
        match rx.recv_timeout(within) {
            Ok(Ok(out)) => serde_json::from_slice(&out.stdout).ok(),
            _ => {
                // SAFETY: kill(2) on our own child's pid.
                unsafe { libc::kill(pid as i32, libc::SIGKILL) };
                None
            }
        }
    }
}

impl Drop for KillOnDrop {
    fn drop(&mut self) {
        if let Some(c) = self.0.as_mut() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

fn write_csv(path: &Path, steps: &[proto::DriveStep]) -> Result<()> {
    let mut t = crate::formats::table::Table::new(&[
        "step",
        "time",
        "q1",
        "q2",
        "u1",
        "u2",
        "u3",
        "u4",
        "distance",
        "discretizing_us",
        "interneuron_us",
        "control_us",
    ]);
    for r in steps {
        let Some(reply) = &r.reply else { continue };
        let u = |k: usize| reply.control.get(k).copied().unwrap_or(0.0);
        let t_ns = reply.timings.unwrap_or_default();
        t.row(&[
            &r.step,
            &r.time,
            &r.state[0],
            &r.state[1],
            &u(0),
            &u(1),
            &u(2),
            &u(3),
            &reply.distance_to_target,
            &(t_ns.discretizing_ns as f64 / 1e3),
            &(t_ns.interneuron_ns as f64 / 1e3),
            &(t_ns.control_ns as f64 / 1e3),
        ]);
    }
    t.save(path)
        .with_context(|| format!("writing {}", path.display()))
}

/// The equilibrium at the start (NaN at inactive neurons), planned speeds on a grid (both from
/// the service's `GetField`), the path.
fn draw(
    path: &Path,
    cells: usize,
    field: Option<&proto::Field>,
    trajectory: &[[f64; 2]],
) -> Result<()> {
    let mut arrows = vec![];
    let heat = field.map(|f| {
        for (p, v) in f.points.chunks(2).zip(f.velocities.chunks(2)) {
            let norm = (v[0] * v[0] + v[1] * v[1]).sqrt();
            if norm > 0.0 && norm.is_finite() {
                let s = 0.6 / 12.0 / norm;
                arrows.push(([p[0], p[1]], [v[0] * s, v[1] * s]));
            }
        }
        Heat {
            cells: [cells, cells],
            values: f.activity.clone(),
        }
    });
    plot::panels(
        path,
        "neuropilot demo: rotation plant (α_max = π/2) over shared memory",
        1,
        1,
        720,
        &[Panel {
            title: "equilibrium at the start, planned directions, path".into(),
            lower: [0.0, 0.0],
            upper: [1.0, 1.0],
            heat,
            arrows,
            paths: vec![trajectory.to_vec()],
            points: vec![(START, "start".into()), (TARGET, "target".into())],
        }],
    )?;
    Ok(())
}
