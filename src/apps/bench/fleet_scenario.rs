//! Fleet scenarios (`neuropilot bench fleet --scenario swap|crossing`): robots of one fleet on one
//! map, each a session driven over gRPC (StreamControl, one request per round, a holonomic plant
//! integrated here), all starting together; the clients only integrate the controls the
//! service sends.
//!
//! - **swap**: 8 robots, two at each corner of an open map, each driving to the mirror image of
//!   its start through the centre (so all eight paths cross there).
//! - **crossing**: two groups of 16 robots (4 × 4 blocks, 10 cells apart) on a map that is
//!   blocked but for a horizontal and a vertical corridor 40 cells wide crossing at its centre; one group drives west → east,
//!   the other north → south, through the junction at the same time.
//!
//! The box is `[0, K]²` on a `K × K` lattice (one state unit per cell). Every round each robot
//! that has not reached ticks once, in index order, and moves at once; after each robot's step
//! its distance to every other robot is checked against the sum of their radii. The run ends when
//! every robot has reached its target or after `max_rounds`.

use crate::apps::AppError;
use crate::grpc::proto;
use crate::grpc::proto::controller_client::ControllerClient;
use crate::model::grid::dist;
use serde_json::{json, Value};
use std::path::{Path, PathBuf};
use std::time::Instant;
use tonic::transport::Channel;

/// Which scenario.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Scenario {
    /// Opposite corners of an open map swapped.
    Swap,
    /// Two groups crossing at a junction of two corridors.
    Crossing,
}

impl Scenario {
    /// From its name (`swap` or `crossing`).
    pub fn from_name(name: &str) -> Option<Self> {
        match name {
            "swap" => Some(Scenario::Swap),
            "crossing" => Some(Scenario::Crossing),
            _ => None,
        }
    }

    /// Its name.
    pub fn name(self) -> &'static str {
        match self {
            Scenario::Swap => "swap",
            Scenario::Crossing => "crossing",
        }
    }

    /// The map side at full size.
    pub fn full_size(self) -> usize {
        match self {
            Scenario::Swap => 64,
            Scenario::Crossing => 128,
        }
    }
}

/// How a scenario runs.
#[derive(Debug, Clone)]
pub struct ScenarioOptions {
    /// Which one.
    pub scenario: Scenario,
    /// The map's side `K` in cells (the box is `[0, K]²`).
    pub size: usize,
    /// Every robot's radius (state units = cells).
    pub radius: f64,
    /// Whether the robots form a fleet (unset: each drives as if alone).
    pub fleet: bool,
    /// Rounds before giving up.
    pub max_rounds: usize,
    /// Where paths (CSV) and the picture (PNG) go (None: not written).
    pub out: Option<PathBuf>,
}

impl ScenarioOptions {
    /// The scenario at full size with its defaults: radius 1.5 cells, a fleet, 4000 rounds.
    pub fn new(scenario: Scenario) -> Self {
        ScenarioOptions {
            scenario,
            size: scenario.full_size(),
            radius: 1.5,
            fleet: true,
            max_rounds: 4000,
            out: None,
        }
    }
}

/// A scenario's map (None = open) and its robots' starts and targets.
pub struct Layout {
    /// Blocked cells, axis 0 fastest (None: an open map).
    pub occupied: Option<Vec<u8>>,
    /// Each robot's start and target.
    pub robots: Vec<([f64; 2], [f64; 2])>,
}

/// The layout of `scenario` on a `size × size` map.
pub fn layout(scenario: Scenario, size: usize) -> Layout {
    let k = size as f64;
    match scenario {
        Scenario::Swap => {
            // two robots at each corner, 8 cells in and 5 apart, to the mirror image
            let mut robots = Vec::new();
            let (a, b) = (8.5, 13.5);
            let near = [[a, b], [b, a]];
            for (sx, sy) in [(false, false), (true, false), (true, true), (false, true)] {
                for p in near {
                    let x = if sx { k - p[0] } else { p[0] };
                    let y = if sy { k - p[1] } else { p[1] };
                    robots.push(([x, y], [k - x, k - y]));
                }
            }
            Layout {
                occupied: None,
                robots,
            }
        }
        Scenario::Crossing => {
            // corridors of width 40 (26 radii of 1.5) through the centre
            let width = 40.0f64.min(0.45 * k);
            let (lo, hi) = (0.5 * (k - width), 0.5 * (k + width));
            let mut occupied = vec![1u8; size * size];
            for y in 0..size {
                for x in 0..size {
                    let (cx, cy) = (x as f64 + 0.5, y as f64 + 0.5);
                    if (cy > lo && cy < hi) || (cx > lo && cx < hi) {
                        occupied[y * size + x] = 0;
                    }
                }
            }
            // 4 × 4 blocks 10 cells apart (a robot passes between two that have arrived), 4 cells from the map's edge, moved to the other end
            // in order (the leading robot to the farthest place)
            let (gap, edge) = (10.0, 4.5);
            let shift = k - 2.0 * edge - 3.0 * gap;
            let mid = 0.5 * k;
            let offs = [-1.5 * gap, -0.5 * gap, 0.5 * gap, 1.5 * gap];
            let mut robots = Vec::new();
            for &u in &offs {
                for j in 0..4 {
                    let along = edge + gap * j as f64;
                    // west → east
                    robots.push(([along, mid + u], [along + shift, mid + u]));
                }
            }
            for &u in &offs {
                for j in 0..4 {
                    let along = edge + gap * j as f64;
                    // north → south
                    robots.push(([mid + u, k - along], [mid + u, k - along - shift]));
                }
            }
            Layout {
                occupied: Some(occupied),
                robots,
            }
        }
    }
}

/// The bench: runs `o` against `server` (default: a `neuropilot serve` child of this process).
pub async fn bench(server: Option<String>, o: ScenarioOptions) -> Result<Value, AppError> {
    let (_child, url) = super::fleet::server_or_child(server.as_deref())?;
    run(&url, &o).await
}

/// Runs `o` against the server at `url`; the JSON says whether every robot reached and how
/// close any two came.
pub async fn run(url: &str, o: &ScenarioOptions) -> Result<Value, AppError> {
    let lay = layout(o.scenario, o.size);
    let k = o.size as f64;
    let ch = Channel::from_shared(url.to_string())
        .map_err(|e| AppError::Failed(format!("{url}: {e}")))?
        .connect()
        .await
        .map_err(|e| AppError::Failed(format!("connecting to {url}: {e}")))?;
    let mut c = ControllerClient::new(ch);
    let fleet = if o.fleet {
        format!("{}-{}", o.scenario.name(), std::process::id())
    } else {
        String::new()
    };
    let world = proto::WorldSpec {
        lower: vec![0.0, 0.0],
        upper: vec![k, k],
        cells: vec![o.size as u32, o.size as u32],
        occupancy: lay.occupied.clone().map(|occupied| proto::OccupancyGrid {
            shape: vec![o.size as u32, o.size as u32],
            occupied,
        }),
        ..Default::default()
    };
    let mut sessions = Vec::new();
    let mut world_id = String::new();
    for _ in &lay.robots {
        let mut req = crate::client::session(world.clone(), crate::client::holonomic_plant(2));
        if let Some(p) = req.plant.as_mut() {
            p.radius = o.radius;
        }
        let mut spec = req.controller.clone().unwrap_or_default();
        spec.fleet = fleet.clone();
        spec.field = "descent".into();
        req.controller = Some(spec);
        // the fleet's map goes once; the other robots name its world
        if !world_id.is_empty() {
            req.world = None;
            req.world_ref = world_id.clone();
        }
        let info = c.create_session(req).await?.into_inner();
        world_id = info.world_id.clone();
        sessions.push(info);
    }
    let dt = 1.0 / (3.0 * sessions[0].speed.max(1e-9));
    // one stream per robot, one request per round
    let mut links = Vec::new();
    for info in &sessions {
        let (tx, rx) = tokio::sync::mpsc::channel::<proto::ControlRequest>(1);
        let replies = c
            .stream_control(tokio_stream::wrappers::ReceiverStream::new(rx))
            .await?
            .into_inner();
        links.push((tx, replies, info.session_id.clone()));
    }
    let n = lay.robots.len();
    let mut q: Vec<[f64; 2]> = lay.robots.iter().map(|r| r.0).collect();
    let mut paths: Vec<Vec<[f64; 2]>> = q.iter().map(|p| vec![*p]).collect();
    let mut reached = vec![false; n];
    let mut seq = 0u64;
    let mut lat: Vec<u32> = Vec::new();
    let (mut min_gap, mut violations) = (f64::INFINITY, 0usize);
    let mut worst_pair = None;
    let mut rounds = 0;
    let t0 = Instant::now();
    while rounds < o.max_rounds && reached.iter().any(|r| !r) {
        rounds += 1;
        for i in 0..n {
            if reached[i] {
                continue;
            }
            let (tx, replies, sid) = &mut links[i];
            let req = proto::ControlRequest {
                session_id: if rounds == 1 {
                    sid.clone()
                } else {
                    String::new()
                },
                seq,
                state: q[i].to_vec(),
                target: if rounds == 1 {
                    lay.robots[i].1.to_vec()
                } else {
                    Vec::new()
                },
                time: None,
            };
            seq += 1;
            let t = Instant::now();
            tx.send(req)
                .await
                .map_err(|_| AppError::Failed("a control stream ended".into()))?;
            let reply = replies
                .message()
                .await?
                .ok_or_else(|| AppError::Failed("a control stream ended".into()))?;
            lat.push(t.elapsed().as_micros().min(u32::MAX as u128) as u32);
            if reply.reached {
                reached[i] = true;
                continue;
            }
            for a in 0..2 {
                q[i][a] += dt * reply.control.get(a).copied().unwrap_or(0.0);
            }
            paths[i].push(q[i]);
            for j in 0..n {
                if j == i {
                    continue;
                }
                let d = dist(&q[i], &q[j]);
                let gap = d - 2.0 * o.radius;
                if gap < 0.0 {
                    violations += 1;
                }
                if gap < min_gap {
                    min_gap = gap;
                    worst_pair = Some((i, j, rounds));
                }
            }
        }
    }
    let wall = t0.elapsed().as_secs_f64();
    drop(links);
    for info in &sessions {
        let _ = c
            .close_session(proto::SessionRef {
                session_id: info.session_id.clone(),
            })
            .await;
    }
    let written = match &o.out {
        Some(dir) => Some(write(dir, o, &lay, &paths)?),
        None => None,
    };
    lat.sort_unstable();
    let pct = |p: f64| -> Option<u32> {
        (!lat.is_empty()).then(|| lat[((lat.len() - 1) as f64 * p).round() as usize])
    };
    let path_lengths: Vec<f64> = paths
        .iter()
        .map(|p| p.windows(2).map(|w| dist(&w[0], &w[1])).sum())
        .collect();
    Ok(json!({
        "scenario": o.scenario.name(),
        "size": o.size,
        "robots": n,
        "radius": o.radius,
        "fleet": o.fleet,
        "reached": reached.iter().filter(|r| **r).count(),
        "all_reached": reached.iter().all(|r| *r),
        "rounds": rounds,
        "ticks": lat.len(),
        "min_gap": if min_gap.is_finite() { Some(min_gap) } else { None },
        "closest_pair": worst_pair.map(|(i, j, r)| json!({"robots": [i, j], "round": r})),
        "separation_violations": violations,
        "tick_p50_us": pct(0.5),
        "tick_p99_us": pct(0.99),
        "wall_s": wall,
        "path_length_mean": path_lengths.iter().sum::<f64>() / n.max(1) as f64,
        "straight_length_mean": lay.robots.iter().map(|(s, t)| dist(s, t)).sum::<f64>() / n.max(1) as f64,
        "paths": written.as_ref().map(|w| w.0.display().to_string()),
        "picture": written.as_ref().map(|w| w.1.display().to_string()),
    }))
}

/// Writes `paths.csv` (robot, step, x, y) and `picture.png` into `dir`.
fn write(
    dir: &Path,
    o: &ScenarioOptions,
    lay: &Layout,
    paths: &[Vec<[f64; 2]>],
) -> Result<(PathBuf, PathBuf), AppError> {
    std::fs::create_dir_all(dir).map_err(|source| AppError::Io {
        what: format!("creating {}", dir.display()),
        source,
    })?;
    let name = format!(
        "{}-{}",
        o.scenario.name(),
        if o.fleet { "fleet" } else { "no-fleet" }
    );
    let csv = dir.join(format!("{name}-paths.csv"));
    let mut w = csv::Writer::from_path(&csv).map_err(|e| AppError::Failed(e.to_string()))?;
    w.write_record(["robot", "step", "x", "y"])
        .map_err(|e| AppError::Failed(e.to_string()))?;
    for (i, p) in paths.iter().enumerate() {
        for (s, q) in p.iter().enumerate() {
            w.write_record([
                i.to_string(),
                s.to_string(),
                format!("{:.4}", q[0]),
                format!("{:.4}", q[1]),
            ])
            .map_err(|e| AppError::Failed(e.to_string()))?;
        }
    }
    w.flush().map_err(|source| AppError::Io {
        what: format!("writing {}", csv.display()),
        source,
    })?;
    let png = dir.join(format!("{name}.png"));
    let k = o.size as f64;
    let heat = lay.occupied.as_ref().map(|occ| crate::apps::plot::Heat {
        cells: [o.size, o.size],
        values: occ
            .iter()
            .map(|&b| if b != 0 { f64::NAN } else { 1.0 })
            .collect(),
    });
    let panel = crate::apps::plot::Panel {
        title: format!(
            "{} robots, radius {}, fleet {}",
            paths.len(),
            o.radius,
            if o.fleet { "set" } else { "unset" }
        ),
        lower: [0.0, 0.0],
        upper: [k, k],
        heat,
        arrows: Vec::new(),
        paths: paths.to_vec(),
        points: lay
            .robots
            .iter()
            .enumerate()
            .map(|(i, r)| (r.0, i.to_string()))
            .collect(),
    };
    crate::apps::plot::panels(
        &png,
        &format!("fleet {}", o.scenario.name()),
        1,
        1,
        720,
        &[panel],
    )
    .map_err(|e| AppError::Failed(e.to_string()))?;
    Ok((csv, png))
}
