//! `neuropilot bench worlds --dim 2|3|6 --worlds N --seed S`: random worlds of boxes and balls in
//! the unit square, cube or 6-cube, driven through the gRPC API the way a new user drives them:
//! a holonomic plant (`linear`, F = I), every controller setting default, the client's own Euler
//! steps of a quarter spacing over `StreamControl`. Each step (the straight segment between two
//! consecutive states) is checked against the true obstacles, without clearance, and each path is
//! compared with an optimum computed without the controller: a shortest path on a grid at least
//! 2.5 times finer than the lattice per axis, every grid node joined to all 3ⁿ − 1 around it
//! (8-connected in 2-D, 26-connected in 3-D) where the straight segment between them misses every
//! obstacle.
//!
//! **The generator** ([`random_world`], world k the k-th draw from [`Rng::new`]`(seed)`): 3–10
//! boxes, each side 0.03–0.3, placed uniformly inside the unit box; 0–3 balls of radius
//! 0.03–0.15, centred uniformly where they fit; a lattice of `c` cells per axis, `c` uniform in
//! 20–64 (2-D), 20–40 (3-D: the direct factor's range, in which the descent field is exact) or
//! 6–8 (6-D: 8⁶ is 262,144 neurons); four start–target pairs, each point uniform in the box at
//! least 0.05 from every obstacle, the two at least 0.4 apart and joined on the fine grid (so in
//! one free component). A world on which 200 draws find no such pair is drawn again.

use crate::client::{holonomic_plant, Client, ClientError, LoopEnd};
use crate::grpc::{proto, RunningServer};
use crate::model::closed_loop::dist;
use crate::model::obstacles::Obstacle;
use crate::model::rng::Rng;
use crate::service::{NoWeights, ServiceConfig};
use serde_json::{json, Value};
use std::sync::Arc;

/// The fine grid of the optimum, per axis, as a multiple of the lattice's cells.
pub const FINE: f64 = 2.5;
/// Start–target pairs per world.
pub const PAIRS: usize = 4;
/// Least distance of a start or target from every obstacle.
pub const MARGIN: f64 = 0.05;
/// Least distance between a start and its target.
pub const APART: f64 = 0.4;

/// What can stop the bench.
#[derive(Debug, thiserror::Error)]
pub enum WorldsError {
    /// Not a dimension the bench draws worlds in.
    #[error("--dim {0}: the bench draws worlds in 2, 3 or 6 dimensions")]
    Dimension(usize),
    /// The client failed (other than a refused target).
    #[error(transparent)]
    Client(#[from] ClientError),
    /// The in-process server did not start.
    #[error("cannot start the in-process server: {0}")]
    Serve(String),
}

/// One generated world: its obstacles, lattice and start–target pairs.
#[derive(Debug, Clone)]
pub struct World {
    /// Dimension.
    pub dim: usize,
    /// Lattice cells per axis.
    pub cells: usize,
    /// Boxes and balls.
    pub obstacles: Vec<Obstacle>,
    /// Start and target of each pair.
    pub pairs: Vec<(Vec<f64>, Vec<f64>)>,
    /// The fine-grid optimum of each pair (state units).
    pub optimum: Vec<f64>,
}

impl World {
    /// The session request a new user sends for this world: the unit box, the lattice, the
    /// obstacles, a holonomic plant, and nothing else.
    pub fn request(&self) -> proto::CreateSessionRequest {
        let obstacles = self
            .obstacles
            .iter()
            .map(|o| proto::Obstacle {
                shape: Some(match o {
                    Obstacle::Box { lower, upper } => proto::obstacle::Shape::Box(proto::Box {
                        lower: lower.clone(),
                        upper: upper.clone(),
                    }),
                    Obstacle::Ball { center, radius } => {
                        proto::obstacle::Shape::Ball(proto::Ball {
                            center: center.clone(),
                            radius: *radius,
                        })
                    }
                    Obstacle::Grid(_) => unreachable!("the generator draws boxes and balls"),
                }),
            })
            .collect();
        proto::CreateSessionRequest {
            world_ref: String::new(),
            world: Some(proto::WorldSpec {
                lower: vec![0.0; self.dim],
                upper: vec![1.0; self.dim],
                cells: vec![self.cells as u32; self.dim],
                obstacles,
                ..Default::default()
            }),
            plant: Some(holonomic_plant(self.dim)),
            controller: None,
        }
    }

    /// The lattice spacing.
    pub fn spacing(&self) -> f64 {
        1.0 / self.cells as f64
    }
}

/// Distance from `p` to an obstacle (0 inside).
pub fn distance(o: &Obstacle, p: &[f64]) -> f64 {
    match o {
        Obstacle::Box { lower, upper } => (0..p.len())
            .map(|a| (lower[a] - p[a]).max(p[a] - upper[a]).max(0.0).powi(2))
            .sum::<f64>()
            .sqrt(),
        Obstacle::Ball { center, radius } => (dist(p, center) - radius).max(0.0),
        Obstacle::Grid(_) => 0.0,
    }
}

/// True when the straight segment from `a` to `b` enters the interior of an obstacle (exact:
/// the slab test for a box, the nearest point of the segment for a ball; touching a face or the
/// sphere is no collision).
pub fn segment_hits(obstacles: &[Obstacle], a: &[f64], b: &[f64]) -> bool {
    obstacles.iter().any(|o| match o {
        Obstacle::Box { lower, upper } => {
            let (mut t0, mut t1) = (0.0f64, 1.0f64);
            for k in 0..a.len() {
                let d = b[k] - a[k];
                if d.abs() < 1e-15 {
                    if a[k] <= lower[k] || a[k] >= upper[k] {
                        return false;
                    }
                } else {
                    let (mut lo, mut hi) = ((lower[k] - a[k]) / d, (upper[k] - a[k]) / d);
                    if lo > hi {
                        std::mem::swap(&mut lo, &mut hi);
                    }
                    t0 = t0.max(lo);
                    t1 = t1.min(hi);
                }
            }
            // an open interval of the segment inside the open box
            t1 - t0 > 1e-12
        }
        Obstacle::Ball { center, radius } => {
            let (mut dd, mut t) = (0.0, 0.0);
            for k in 0..a.len() {
                let d = b[k] - a[k];
                dd += d * d;
                t += (center[k] - a[k]) * d;
            }
            let t = if dd > 0.0 {
                (t / dd).clamp(0.0, 1.0)
            } else {
                0.0
            };
            let near: f64 = (0..a.len())
                .map(|k| (a[k] + t * (b[k] - a[k]) - center[k]).powi(2))
                .sum();
            near < radius * radius * (1.0 - 1e-12)
        }
        Obstacle::Grid(_) => false,
    })
}

/// A uniformly placed obstacle set of the generator (see the module's documentation).
fn random_obstacles(dim: usize, rng: &mut Rng) -> Vec<Obstacle> {
    let boxes = 3 + rng.below(8);
    let balls = rng.below(4);
    let mut out = Vec::with_capacity(boxes + balls);
    for _ in 0..boxes {
        let side: Vec<f64> = (0..dim).map(|_| rng.range(0.03, 0.3)).collect();
        let lower: Vec<f64> = side.iter().map(|s| rng.range(0.0, 1.0 - s)).collect();
        let upper: Vec<f64> = lower.iter().zip(&side).map(|(l, s)| l + s).collect();
        out.push(Obstacle::cuboid(&lower, &upper));
    }
    for _ in 0..balls {
        let r = rng.range(0.03, 0.15);
        let c: Vec<f64> = (0..dim).map(|_| rng.range(r, 1.0 - r)).collect();
        out.push(Obstacle::ball(&c, r));
    }
    out
}

/// The fine grid of the optimum over the unit box: `k` intervals per axis, node coordinates
/// `i / k`.
struct FineGrid<'a> {
    dim: usize,
    k: usize,
    obstacles: &'a [Obstacle],
    /// The offsets to the 3ⁿ − 1 neighbours.
    steps: Vec<Vec<i64>>,
}

impl<'a> FineGrid<'a> {
    fn new(dim: usize, cells: usize, obstacles: &'a [Obstacle]) -> Self {
        let k = (FINE * cells as f64).ceil() as usize;
        let mut steps = Vec::new();
        for code in 0..3usize.pow(dim as u32) {
            let mut c = code;
            let s: Vec<i64> = (0..dim)
                .map(|_| {
                    let d = (c % 3) as i64 - 1;
                    c /= 3;
                    d
                })
                .collect();
            if s.iter().any(|d| *d != 0) {
                steps.push(s);
            }
        }
        FineGrid {
            dim,
            k,
            obstacles,
            steps,
        }
    }

    fn point(&self, node: &[i64]) -> Vec<f64> {
        node.iter().map(|&i| i as f64 / self.k as f64).collect()
    }

    fn key(&self, node: &[i64]) -> u64 {
        node.iter()
            .rev()
            .fold(0u64, |acc, &i| acc * (self.k as u64 + 1) + i as u64)
    }

    /// The nodes at the corners of the fine cell holding `p` that see it.
    fn corners(&self, p: &[f64]) -> Vec<Vec<i64>> {
        let base: Vec<i64> = p
            .iter()
            .map(|x| ((x * self.k as f64).floor() as i64).clamp(0, self.k as i64 - 1))
            .collect();
        (0..1usize << self.dim)
            .map(|m| {
                (0..self.dim)
                    .map(|a| base[a] + ((m >> a) & 1) as i64)
                    .collect::<Vec<i64>>()
            })
            .filter(|n| !segment_hits(self.obstacles, p, &self.point(n)))
            .collect()
    }

    /// The shortest path from `s` to `t` through grid nodes (A* with the straight distance,
    /// which never overestimates), or `None` when the grid does not join them.
    fn shortest(&self, s: &[f64], t: &[f64]) -> Option<f64> {
        use std::cmp::Reverse;
        use std::collections::{BinaryHeap, HashMap};
        if !segment_hits(self.obstacles, s, t) {
            return Some(dist(s, t));
        }
        let goal: HashMap<u64, f64> = self
            .corners(t)
            .into_iter()
            .map(|n| (self.key(&n), dist(&self.point(&n), t)))
            .collect();
        if goal.is_empty() {
            return None;
        }
        #[derive(PartialEq, PartialOrd)]
        struct F(f64);
        impl Eq for F {}
        #[allow(clippy::derive_ord_xor_partial_ord)]
        impl Ord for F {
            fn cmp(&self, o: &Self) -> std::cmp::Ordering {
                self.0.total_cmp(&o.0)
            }
        }
        let mut best: HashMap<u64, f64> = HashMap::new();
        let mut heap = BinaryHeap::new();
        for n in self.corners(s) {
            let g = dist(s, &self.point(&n));
            let key = self.key(&n);
            if best.get(&key).is_none_or(|b| g < *b) {
                best.insert(key, g);
                heap.push(Reverse((F(g + dist(&self.point(&n), t)), F(g), n)));
            }
        }
        let mut found = f64::INFINITY;
        while let Some(Reverse((F(f), F(g), node))) = heap.pop() {
            if f >= found {
                break;
            }
            let key = self.key(&node);
            if best.get(&key).is_some_and(|b| g > *b) {
                continue;
            }
            if let Some(last) = goal.get(&key) {
                found = found.min(g + last);
            }
            let p = self.point(&node);
            for s in &self.steps {
                let next: Vec<i64> = node.iter().zip(s).map(|(a, b)| a + b).collect();
                if next.iter().any(|&i| i < 0 || i > self.k as i64) {
                    continue;
                }
                let q = self.point(&next);
                let ng = g + dist(&p, &q);
                let nk = self.key(&next);
                if best.get(&nk).is_some_and(|b| ng >= *b) {
                    continue;
                }
                if segment_hits(self.obstacles, &p, &q) {
                    continue;
                }
                best.insert(nk, ng);
                heap.push(Reverse((F(ng + dist(&q, t)), F(ng), next)));
            }
        }
        found.is_finite().then_some(found)
    }
}

/// The fine-grid optimum from `s` to `t` among `obstacles` for a lattice of `cells` per axis
/// (see the module's documentation), or `None` when the grid does not join them.
pub fn optimum(
    dim: usize,
    cells: usize,
    obstacles: &[Obstacle],
    s: &[f64],
    t: &[f64],
) -> Option<f64> {
    FineGrid::new(dim, cells, obstacles).shortest(s, t)
}

/// The lattice sizes the generator draws from in `dim` dimensions.
pub fn cells_range(dim: usize) -> Option<(usize, usize)> {
    match dim {
        2 => Some((20, 64)),
        3 => Some((20, 40)),
        6 => Some((6, 8)),
        _ => None,
    }
}

/// The next world of the generator (see the module's documentation).
pub fn random_world(dim: usize, rng: &mut Rng) -> Result<World, WorldsError> {
    let (lo, hi) = cells_range(dim).ok_or(WorldsError::Dimension(dim))?;
    loop {
        let cells = lo + rng.below(hi - lo + 1);
        let obstacles = random_obstacles(dim, rng);
        let free = |rng: &mut Rng| -> Option<Vec<f64>> {
            (0..200).find_map(|_| {
                let p: Vec<f64> = (0..dim).map(|_| rng.uniform()).collect();
                obstacles
                    .iter()
                    .all(|o| distance(o, &p) >= MARGIN)
                    .then_some(p)
            })
        };
        let mut pairs = Vec::new();
        let mut optima = Vec::new();
        for _ in 0..200 {
            if pairs.len() == PAIRS {
                break;
            }
            let (Some(s), Some(t)) = (free(rng), free(rng)) else {
                break;
            };
            if dist(&s, &t) < APART {
                continue;
            }
            if let Some(opt) = optimum(dim, cells, &obstacles, &s, &t) {
                pairs.push((s, t));
                optima.push(opt);
            }
        }
        if pairs.len() == PAIRS {
            return Ok(World {
                dim,
                cells,
                obstacles,
                pairs,
                optimum: optima,
            });
        }
    }
}

/// `N` worlds of the generator from `seed`.
pub fn worlds(dim: usize, count: usize, seed: u64) -> Result<Vec<World>, WorldsError> {
    let mut rng = Rng::new(seed);
    (0..count).map(|_| random_world(dim, &mut rng)).collect()
}

/// One driven scenario.
#[derive(Debug, Clone, serde::Serialize)]
pub struct Run {
    /// World number (from 0) and pair number.
    pub world: usize,
    /// Pair number within the world.
    pub pair: usize,
    /// `reached`, `stalled`, `out_of_steps`, `collision` or `refused` (with the status).
    pub outcome: String,
    /// Path length over the optimum.
    pub ratio: f64,
    /// The server's message when it refused.
    pub error: Option<String>,
    /// The server's compute per tick after the first (µs).
    #[serde(skip)]
    pub ticks_us: Vec<f64>,
}

/// Drives every pair of `world` (number `index`) through the server at `url`.
pub async fn drive_world(url: &str, index: usize, world: &World) -> Result<Vec<Run>, WorldsError> {
    drive_world_with(url, index, world, "", None).await
}

/// [`drive_world`] with the session's field (`""` = the default) and clearance (`None` = the
/// default) set.
pub async fn drive_world_with(
    url: &str,
    index: usize,
    world: &World,
    field: &str,
    clearance: Option<f64>,
) -> Result<Vec<Run>, WorldsError> {
    let mut client = Client::connect(url).await?;
    let mut req = world.request();
    if !field.is_empty() {
        req.controller = Some(proto::ControllerSpec {
            field: field.into(),
            ..Default::default()
        });
    }
    if let Some(w) = req.world.as_mut() {
        w.clearance = clearance;
    }
    let info = client.create_session(req).await?;
    // a quarter spacing per step at the default cruise speed of 1
    let dt = 0.25 * world.spacing();
    let euler = |q: &[f64], u: &[f64], dt: f64| -> Vec<f64> {
        q.iter().zip(u).map(|(x, v)| x + dt * v).collect()
    };
    let mut runs = Vec::new();
    for (pair, ((s, t), opt)) in world.pairs.iter().zip(&world.optimum).enumerate() {
        let budget = (20.0 * opt / dt) as usize + 2_000;
        let run = match client
            .drive(&info.session_id, s, t, euler, dt, budget)
            .await
        {
            Ok(run) => {
                let collided = run
                    .states
                    .windows(2)
                    .any(|w| segment_hits(&world.obstacles, &w[0], &w[1]));
                let outcome = match (collided, run.end) {
                    (true, _) => "collision",
                    (false, LoopEnd::Reached) => "reached",
                    (false, LoopEnd::Stalled) => "stalled",
                    (false, LoopEnd::OutOfSteps) => "out_of_steps",
                };
                Run {
                    world: index,
                    pair,
                    outcome: outcome.into(),
                    ratio: run.path_length() / opt,
                    error: None,
                    ticks_us: run.compute_ms.iter().skip(1).map(|ms| ms * 1e3).collect(),
                }
            }
            Err(ClientError::Status(status)) => Run {
                world: index,
                pair,
                outcome: "refused".into(),
                ratio: 0.0,
                error: Some(format!("{:?}: {}", status.code(), status.message())),
                ticks_us: vec![],
            },
            Err(e) => return Err(e.into()),
        };
        runs.push(run);
    }
    let _ = client.close(&info.session_id).await;
    Ok(runs)
}

fn percentile(sorted: &[f64], p: f64) -> f64 {
    if sorted.is_empty() {
        return 0.0;
    }
    sorted[((sorted.len() - 1) as f64 * p).round() as usize]
}

/// The bench's figures over `runs`: `{"scenarios", "reached", "collisions", "stalled", "median",
/// "p90", "tick_p50_us"}` (median and p90 of the reached runs' path over the optimum).
pub fn summary(runs: &[Run]) -> Value {
    let count = |o: &str| runs.iter().filter(|r| r.outcome == o).count();
    let mut ratios: Vec<f64> = runs
        .iter()
        .filter(|r| r.outcome == "reached")
        .map(|r| r.ratio)
        .collect();
    ratios.sort_by(f64::total_cmp);
    let mut ticks: Vec<f64> = runs.iter().flat_map(|r| r.ticks_us.clone()).collect();
    ticks.sort_by(f64::total_cmp);
    json!({
        "scenarios": runs.len(),
        "reached": count("reached"),
        "collisions": count("collision"),
        "stalled": count("stalled"),
        "median": percentile(&ratios, 0.5),
        "p90": percentile(&ratios, 0.9),
        "tick_p50_us": percentile(&ticks, 0.5),
    })
}

/// The whole bench: `count` worlds of `dim` dimensions from `seed` against `server`, or an
/// in-process server on a free loopback port when `None`. Returns the figures and every run.
pub async fn run(
    dim: usize,
    count: usize,
    seed: u64,
    server: Option<&str>,
) -> Result<(Value, Vec<Run>), WorldsError> {
    let list = worlds(dim, count, seed)?;
    let local = match server {
        Some(_) => None,
        None => Some(
            RunningServer::start(
                ([127, 0, 0, 1], 0).into(),
                ServiceConfig::default(),
                Arc::new(NoWeights),
            )
            .await
            .map_err(|e| WorldsError::Serve(e.to_string()))?,
        ),
    };
    let url = match (server, &local) {
        (Some(s), _) if s.starts_with("http") => s.to_string(),
        (Some(s), _) => format!("http://{s}"),
        (None, Some(l)) => l.url(),
        (None, None) => unreachable!("a local server is started when none is given"),
    };
    let mut runs = Vec::new();
    for (i, w) in list.iter().enumerate() {
        runs.extend(drive_world(&url, i, w).await?);
    }
    if let Some(l) = local {
        let _ = l.shutdown().await;
    }
    Ok((summary(&runs), runs))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn segments_hit_the_interior_of_boxes_and_balls_only() {
        let obs = [
            Obstacle::cuboid(&[0.4, 0.4], &[0.6, 0.6]),
            Obstacle::ball(&[0.2, 0.8], 0.1),
        ];
        assert!(segment_hits(&obs, &[0.0, 0.5], &[1.0, 0.5]));
        assert!(segment_hits(&obs, &[0.0, 0.0], &[1.0, 1.0]));
        // along a face, and past a corner
        assert!(!segment_hits(&obs, &[0.0, 0.4], &[1.0, 0.4]));
        assert!(!segment_hits(&obs, &[0.3, 0.7], &[0.7, 0.61]));
        assert!(segment_hits(&obs, &[0.2, 0.6], &[0.2, 1.0]));
        assert!(!segment_hits(&obs, &[0.3, 0.6], &[0.3, 1.0]));
    }

    #[test]
    fn the_optimum_goes_around_a_box_by_its_corner() {
        // around [0.3, 0.7]² from (0.5, 0.1) to (0.5, 0.9): by a corner, 2 · √(0.2² + 0.2²)
        // plus the side 0.4, the grid's nodes lying on the box's corners
        let obs = [Obstacle::cuboid(&[0.3, 0.3], &[0.7, 0.7])];
        let opt = optimum(2, 20, &obs, &[0.5, 0.1], &[0.5, 0.9]).unwrap();
        let exact = 2.0 * (0.08f64).sqrt() + 0.4;
        assert!(
            opt >= exact - 1e-9 && opt < exact * 1.02,
            "{opt} vs {exact}"
        );
        // a straight line when nothing is in the way
        let opt = optimum(2, 20, &obs, &[0.1, 0.1], &[0.9, 0.1]).unwrap();
        assert!((opt - 0.8).abs() < 1e-12);
    }

    #[test]
    fn generated_worlds_keep_their_promises() {
        let list = worlds(2, 3, 7).unwrap();
        for w in &list {
            assert!((20..=64).contains(&w.cells));
            let balls = w
                .obstacles
                .iter()
                .filter(|o| matches!(o, Obstacle::Ball { .. }))
                .count();
            assert!((3..=10).contains(&(w.obstacles.len() - balls)) && balls <= 3);
            for (s, t) in &w.pairs {
                assert!(dist(s, t) >= APART);
                assert!(w.obstacles.iter().all(|o| distance(o, s) >= MARGIN));
            }
        }
        assert_eq!(worlds(2, 3, 7).unwrap()[2].pairs, list[2].pairs);
    }
}
