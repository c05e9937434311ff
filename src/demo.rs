//! `neuropilot demo`: the paper's nonlinear plant (Eq. 17, α_max = π/2) simulated in a separate
//! process (`neuropilot plant`) and driven over shared memory from the upper-right to the
//! lower-left corner of the unit square, around an obstacle in the middle.
//!
//! For now the controller runs on the bridge's thread ([`ControllerHandler`]); the service's layer
//! actors will take its place when the service lands. Writes `trajectory.csv`, `demo.png` (the
//! equilibrium field at the start, the obstacle, the planned speed field and the path) and
//! `summary.json` into the output directory, and exits 0 when the target is reached.

use crate::model::closed_loop::{dist, Controller, ControllerConfig};
use crate::model::control::PrewiredCommands;
use crate::model::grid::{Discretization, Lattice};
use crate::model::obstacles::{Obstacle, Obstacles};
use crate::model::plant::{Plant, RotationPlant};
use crate::plot::{self, Heat, Panel};
use crate::shm::bridge::StepRecord;
use crate::shm::stats::LatencyStats;
use crate::shm::{BridgeConfig, ControllerHandler, LinkEvent, PlantLink};
use anyhow::{bail, Context, Result};
use serde_json::json;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::Arc;
use std::time::{Duration, Instant};

/// Arguments of `neuropilot demo`.
#[derive(Debug, Clone, clap::Args)]
pub struct DemoArgs {
    /// Output directory.
    #[arg(long, default_value = "neuropilot-demo")]
    pub out: PathBuf,
    /// Neurons per axis.
    #[arg(long, default_value_t = 32)]
    pub cells: usize,
    /// Integration step of the plant process (simulated seconds).
    #[arg(long, default_value_t = 0.005)]
    pub dt: f64,
    /// Step budget.
    #[arg(long, default_value_t = 20_000)]
    pub max_steps: u64,
    /// No progress bar.
    #[arg(long)]
    pub quiet: bool,
    /// Instead, serve the live dashboard at http://ADDR/ and drive the plant through the
    /// in-process service until Ctrl-C (the same as `neuropilot watch --dashboard ADDR`).
    #[arg(long, value_name = "ADDR")]
    pub dashboard: Option<std::net::SocketAddr>,
}

/// Start, target and obstacle of the demo.
pub const START: [f64; 2] = [0.9, 0.9];
/// The target (lower-left).
pub const TARGET: [f64; 2] = [0.1, 0.1];

fn world(cells: usize) -> Result<(Arc<dyn Discretization>, Obstacles)> {
    let l: Arc<dyn Discretization> = Arc::new(Lattice::unit(2, cells)?);
    let obstacles = Obstacles::new(
        l.lower(),
        l.upper(),
        vec![Obstacle::Box {
            lower: vec![0.35, 0.35],
            upper: vec![0.65, 0.65],
        }],
    )?;
    Ok((l, obstacles))
}

fn controller(cells: usize) -> Result<Controller> {
    let (l, obstacles) = world(cells)?;
    let plant: Arc<dyn Plant> = Arc::new(RotationPlant::new(std::f64::consts::FRAC_PI_2)?);
    Ok(Controller::new(
        l,
        obstacles,
        Arc::new(PrewiredCommands::new(plant)),
        ControllerConfig::default(),
    )?)
}

/// Runs the demo; returns its summary.
pub fn run(args: &DemoArgs) -> Result<serde_json::Value> {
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
            &args.max_steps.to_string(),
            "--exit-when-reached",
        ])
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .context("spawning the plant process")?;
    let plant_pid = plant_proc.id();
    let guard = KillOnDrop(Some(plant_proc));

    let handler = ControllerHandler::new(controller(args.cells)?, &TARGET)?;
    let cfg = BridgeConfig {
        channel_capacity: 1 << 16,
        ..BridgeConfig::default()
    };
    let mut link = PlantLink::attach_with_handler(&name, cfg, handler)?;
    let d0 = dist(&START, &TARGET);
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
    let mut steps: Vec<StepRecord> = vec![];
    let outcome = loop {
        match link.blocking_recv_timeout(Duration::from_secs(30)) {
            Ok(Some(LinkEvent::Step(s))) => {
                let done = ((1.0 - s.distance / d0).clamp(0.0, 1.0) * 1000.0) as u64;
                bar.set_position(done);
                if steps.len() % 16 == 0 {
                    bar.set_message(format!(
                        "step {} at ({:.3}, {:.3}), {:.3} to go",
                        s.state.seq, s.state.state[0], s.state.state[1], s.distance
                    ));
                }
                steps.push(*s);
            }
            Ok(Some(LinkEvent::Finished { .. })) => break "reached".to_string(),
            Ok(Some(LinkEvent::Fault(e))) => break format!("fault: {e}"),
            Ok(Some(LinkEvent::State(_))) => {}
            Ok(None) => break "link closed".into(),
            Err(_) => break "no progress for 30 s".into(),
        }
    };
    let wall = t0.elapsed();
    bar.finish_and_clear();
    let dropped = link.dropped_events();
    drop(link);
    let report = guard.report(Duration::from_secs(10));

    // the path, as the plant published it; the final state from the plant's report
    let mut path: Vec<[f64; 2]> = steps
        .iter()
        .map(|s| [s.state.state[0], s.state.state[1]])
        .collect();
    if let Some(fin) = report.as_ref().and_then(|r| r["state"].as_array()) {
        if let (Some(x), Some(y)) = (fin[0].as_f64(), fin[1].as_f64()) {
            if path.last() != Some(&[x, y]) {
                path.push([x, y]);
            }
        }
    }
    let path_length: f64 = path.windows(2).map(|w| dist(&w[0], &w[1])).sum();
    let (_, obstacles) = world(args.cells)?;
    let collided = path.iter().any(|q| obstacles.contains(q));
    let n = steps.len().max(1) as f64;
    let layer_us = |k: usize| steps.iter().map(|s| s.layers_ns[k]).sum::<u64>() as f64 / n / 1e3;
    let rtts: Vec<u64> = steps
        .iter()
        .filter(|s| s.state.round_trip_ns > 0)
        .map(|s| s.state.round_trip_ns)
        .collect();
    let reached = outcome == "reached";

    write_csv(&args.out.join("trajectory.csv"), &steps)?;
    draw(&args.out.join("demo.png"), args.cells, &path)?;
    let summary = json!({
        "outcome": outcome,
        "reached": reached,
        "plant": "rotation (Eq. 17), alpha_max = pi/2, separate process over shared memory",
        "plant_pid": plant_pid,
        "world": format!("{0}x{0} unit square, box obstacle [0.35,0.65]^2", args.cells),
        "start": START,
        "target": TARGET,
        "steps": steps.len(),
        "simulated_seconds": steps.last().map_or(0.0, |s| s.state.time + args.dt),
        "wall_seconds": wall.as_secs_f64(),
        "path_length": path_length,
        "straight_line": d0,
        "entered_obstacle": collided,
        "mean_layer_us": {
            "discretizing": layer_us(0),
            "interneuron": layer_us(1),
            "control": layer_us(2),
        },
        "shm_round_trip": LatencyStats::from_ns(&rtts),
        "watch_events_dropped": dropped,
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

fn write_csv(path: &Path, steps: &[StepRecord]) -> Result<()> {
    let mut s = String::from("step,time,q1,q2,u1,u2,u3,u4,distance,round_trip_us\n");
    for r in steps {
        let u = r.control.control();
        let _ = writeln!(
            s,
            "{},{},{},{},{},{},{},{},{},{}",
            r.state.seq,
            r.state.time,
            r.state.state[0],
            r.state.state[1],
            u.first().unwrap_or(&0.0),
            u.get(1).unwrap_or(&0.0),
            u.get(2).unwrap_or(&0.0),
            u.get(3).unwrap_or(&0.0),
            r.distance,
            r.state.round_trip_ns as f64 / 1e3
        );
    }
    std::fs::write(path, s).with_context(|| format!("writing {}", path.display()))
}

/// The equilibrium at the start (NaN at inactive neurons), planned speeds on a grid, the path.
fn draw(path: &Path, cells: usize, trajectory: &[[f64; 2]]) -> Result<()> {
    let mut c = controller(cells)?;
    c.tick(&START, Some(&TARGET))?;
    let space = c.free_space().clone();
    let mut field = vec![f64::NAN; cells * cells];
    for (a, v) in c.sigma().iter().enumerate() {
        field[space.neuron(a)] = *v;
    }
    let mut arrows = vec![];
    let k = 12;
    let (_, obstacles) = world(cells)?;
    for i in 0..k {
        for j in 0..k {
            let q = [(i as f64 + 0.5) / k as f64, (j as f64 + 0.5) / k as f64];
            if obstacles.contains(&q) {
                continue;
            }
            if let Ok(t) = c.tick(&q, None) {
                let v = &t.planned_velocity;
                let norm = (v[0] * v[0] + v[1] * v[1]).sqrt();
                if norm > 0.0 {
                    let s = 0.6 / k as f64 / norm;
                    arrows.push((q, [v[0] * s, v[1] * s]));
                }
            }
        }
    }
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
            heat: Some(Heat {
                cells: [cells, cells],
                values: field,
            }),
            arrows,
            paths: vec![trajectory.to_vec()],
            points: vec![(START, "start".into()), (TARGET, "target".into())],
        }],
    )?;
    Ok(())
}

/// `neuropilot demo`: runs, prints the summary, fails unless the target was reached.
pub fn main(args: &DemoArgs) -> Result<()> {
    let s = run(args)?;
    println!(
        "{}: {} steps, {:.2} s simulated in {:.2} s, path {:.3} (straight line {:.3}), \
         layers {:.0}/{:.0}/{:.0} µs per tick (discretizing/interneuron/control), \
         shm round trip p50 {:.1} µs",
        s["outcome"].as_str().unwrap_or(""),
        s["steps"],
        s["simulated_seconds"].as_f64().unwrap_or(0.0),
        s["wall_seconds"].as_f64().unwrap_or(0.0),
        s["path_length"].as_f64().unwrap_or(0.0),
        s["straight_line"].as_f64().unwrap_or(0.0),
        s["mean_layer_us"]["discretizing"].as_f64().unwrap_or(0.0),
        s["mean_layer_us"]["interneuron"].as_f64().unwrap_or(0.0),
        s["mean_layer_us"]["control"].as_f64().unwrap_or(0.0),
        s["shm_round_trip"]["p50_us"].as_f64().unwrap_or(0.0),
    );
    println!("wrote {}", args.out.display());
    if s["reached"] != true {
        bail!("the target was not reached: {}", s["outcome"]);
    }
    Ok(())
}
