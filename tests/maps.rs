//! Occupancy maps through the gRPC API, driven as a new user drives them: the map at its own
//! resolution, a holonomic plant, speed 4, tolerance 0.5, the client's Euler steps of 0.1 s over
//! `StreamControl`, start and goal from the `.scen` files (whose optimal lengths are the
//! independent reference). The 512² maps are `#[ignore]`d here (run them with
//! `cargo test --release --test maps -- --ignored`); `neuropilot bench maps` prints the full table.

mod common;

use neuropilot::apps::bench::maps::{bench_map, maps_in, request, step_collides, DT};
use neuropilot::apps::scenarios::{parse_scen, spread};
use neuropilot::client::{
    holonomic_plant, world_from_grid, world_from_ros, Client, ClientError, ClosedLoop, LoopEnd,
};
use neuropilot::grpc::proto;
use neuropilot::model::obstacles::OccupancyGrid;
use neuropilot::service::{NoWeights, ServiceConfig};
use std::sync::Arc;
use tonic::Code;

/// Drives `per_map` scenarios spread over each test map whose size satisfies `pick`, with
/// `cells` left empty or set to the grid's shape; asserts every one reached, no step in a blocked
/// cell, and paths near the optimum.
async fn drive_maps(per_map: usize, pick: impl Fn(usize) -> bool, cells_given: bool) {
    let (server, _) = common::start_default().await;
    let mut checked = 0;
    for (map, scen) in maps_in(&common::maps_dir()).unwrap() {
        let grid = neuropilot::formats::maps::read_movingai(&map).unwrap();
        if !pick(grid.shape()[0].max(grid.shape()[1])) {
            continue;
        }
        let text = std::fs::read_to_string(&scen).unwrap();
        let list = spread(parse_scen("scen", &text).unwrap(), per_map);
        let mut req = request(&map).unwrap();
        if cells_given {
            let w = req.world.as_mut().unwrap();
            w.cells = grid.shape().iter().map(|&k| k as u32).collect();
        }
        let (entry, runs) = bench_map(&server.url(), &map, req, &list).await.unwrap();
        let failed: Vec<_> = runs.iter().filter(|r| r.outcome != "reached").collect();
        assert!(failed.is_empty(), "{}: {failed:?}", entry["map"]);
        assert_eq!(entry["collisions"], 0);
        let (median, p90) = (
            entry["median_ratio"].as_f64().unwrap(),
            entry["p90_ratio"].as_f64().unwrap(),
        );
        assert!(median <= 1.10 && p90 <= 1.30, "{entry}");
        checked += 1;
    }
    assert!(checked > 0, "no map was driven");
    server.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn small_maps_are_reached_with_cells_left_to_the_service() {
    drive_maps(8, |size| size <= 64, false).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn small_maps_are_reached_with_cells_equal_to_the_grid() {
    drive_maps(4, |size| size <= 64, true).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
#[ignore = "512² maps: about a minute in release, run by hand"]
async fn large_maps_are_reached_with_cells_left_to_the_service() {
    drive_maps(20, |size| size > 64, false).await;
}

/// A map from rows of text (`#` blocked, `.` free), row 0 at y = 0.
fn grid(rows: &[&str]) -> OccupancyGrid {
    let (w, h) = (rows[0].len(), rows.len());
    let occupied = rows
        .iter()
        .flat_map(|r| r.bytes().map(|b| b == b'#'))
        .collect();
    OccupancyGrid::new(vec![w, h], occupied).unwrap()
}

fn session(g: &OccupancyGrid, clearance: Option<f64>) -> proto::CreateSessionRequest {
    let (w, h) = (g.shape()[0] as f64, g.shape()[1] as f64);
    let mut world = world_from_grid(g, &[0.0, 0.0], &[w, h]);
    world.clearance = clearance;
    holonomic(world, 4.0, 0.5)
}

/// A session of the planar holonomic plant in `world` at `speed`, done within `tolerance`.
fn holonomic(world: proto::WorldSpec, speed: f64, tolerance: f64) -> proto::CreateSessionRequest {
    proto::CreateSessionRequest {
        world_ref: String::new(),
        world: Some(world),
        plant: Some(holonomic_plant(2)),
        controller: Some(proto::ControllerSpec {
            speed,
            tolerance,
            ..Default::default()
        }),
    }
}

fn euler(q: &[f64], u: &[f64], dt: f64) -> Vec<f64> {
    q.iter().zip(u).map(|(x, v)| x + dt * v).collect()
}

/// A client-side closed loop of session `id`: the holonomic plant integrated by [`euler`] with
/// step [`DT`].
async fn euler_drive(
    client: &mut Client,
    id: &str,
    start: &[f64],
    target: &[f64],
    max_steps: usize,
) -> Result<ClosedLoop, ClientError> {
    client.drive(id, start, target, euler, DT, max_steps).await
}

/// A staircase corridor one cell wide (cells joined through their sides only) and a pair of
/// cells that touch only at a corner (Moving AI's rule: no path).
const STAIRS: [&str; 8] = [
    "..######", "#..#####", "##..####", "###..###", "####..##", "#####..#", "######..", "#####.##",
];

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn one_cell_corridors_stay_open_under_any_clearance_and_corners_do_not_connect() {
    let (server, _) = common::start_default().await;
    let mut client = Client::connect(&server.url()).await.unwrap();
    let g = grid(&STAIRS);
    let mut neurons = Vec::new();
    for clearance in [None, Some(0.0), Some(0.4), Some(2.0)] {
        let info = client.create_session(session(&g, clearance)).await.unwrap();
        assert_eq!(
            info.cells,
            vec![8, 8],
            "the service lays one neuron per cell"
        );
        assert_eq!(info.field, "descent");
        neurons.push(info.active_neurons);
        let run = euler_drive(
            &mut client,
            &info.session_id,
            &[0.5, 0.5],
            &[7.5, 6.5],
            2_000,
        )
        .await
        .unwrap();
        assert_eq!(run.end, LoopEnd::Reached, "clearance {clearance:?}");
        assert!(!run
            .states
            .windows(2)
            .any(|w| step_collides(&g, &w[0], &w[1])));
        // (5, 7) touches the corridor's (6, 6) only at a corner, both side cells blocked: no path
        let e = euler_drive(&mut client, &info.session_id, &[5.5, 7.5], &[0.5, 0.5], 100)
            .await
            .unwrap_err();
        match e {
            neuropilot::client::ClientError::Status(s) => {
                assert_eq!(s.code(), Code::FailedPrecondition, "{s:?}")
            }
            other => panic!("{other}"),
        }
    }
    // a one-cell corridor needs every cell but its two dead-end tips (a plant there steps into
    // the next cell): no clearance silences more
    assert!(neurons.iter().all(|&n| n + 2 >= neurons[0]), "{neurons:?}");
    server.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_clearance_keeps_the_plant_off_walls_in_open_space_but_closes_no_passage() {
    let (server, _) = common::start_default().await;
    let mut client = Client::connect(&server.url()).await.unwrap();
    // two open rooms joined by a door one cell wide
    let mut rows = vec!["..........#.........."; 9];
    rows[4] = "....................."; // the door at y = 4
    let g = grid(&rows);
    let plain = client.create_session(session(&g, Some(0.0))).await.unwrap();
    let clear = client.create_session(session(&g, Some(1.0))).await.unwrap();
    assert!(clear.active_neurons < plain.active_neurons);
    assert_eq!(clear.clearance, 1.0);
    for info in [&plain, &clear] {
        let run = euler_drive(
            &mut client,
            &info.session_id,
            &[1.5, 7.5],
            &[19.5, 1.5],
            2_000,
        )
        .await
        .unwrap();
        assert_eq!(run.end, LoopEnd::Reached);
        assert!(!run
            .states
            .windows(2)
            .any(|w| step_collides(&g, &w[0], &w[1])));
    }
    server.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn update_world_takes_a_grid_of_the_sessions_shape() {
    let (server, _) = common::start_default().await;
    let mut client = Client::connect(&server.url()).await.unwrap();
    let open = grid(&["......", "......", "......"]);
    let info = client.create_session(session(&open, None)).await.unwrap();
    let walled = grid(&["..#...", "..#...", "..#..."]);
    let mut world = world_from_grid(&walled, &[0.0, 0.0], &[6.0, 3.0]);
    let up = proto::UpdateWorldRequest {
        session_id: info.session_id.clone(),
        world: Some(world.clone()),
    };
    let after = client.raw().update_world(up).await.unwrap().into_inner();
    assert_eq!(after.active_neurons, info.active_neurons - 3);
    let e = euler_drive(&mut client, &info.session_id, &[0.5, 0.5], &[5.5, 0.5], 100)
        .await
        .unwrap_err();
    assert!(
        matches!(e, neuropilot::client::ClientError::Status(s) if s.code() == Code::FailedPrecondition)
    );
    // another shape is refused
    let other = grid(&[".....", ".....", "....."]);
    world.occupancy = world_from_grid(&other, &[0.0, 0.0], &[6.0, 3.0]).occupancy;
    let up = proto::UpdateWorldRequest {
        session_id: info.session_id.clone(),
        world: Some(world),
    };
    let e = client.raw().update_world(up).await.unwrap_err();
    assert_eq!(e.code(), Code::InvalidArgument, "{e:?}");
    assert!(e.message().contains("shape"));
    server.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_client_that_does_not_move_is_told_it_stalled() {
    let mut config = ServiceConfig::default();
    config.defaults.stall_window = 10;
    let (server, _) = common::start(config, Arc::new(NoWeights)).await;
    let mut client = Client::connect(&server.url()).await.unwrap();
    let g = grid(&["........", "........"]);
    let info = client.create_session(session(&g, None)).await.unwrap();
    // the plant step ignores the control: no progress, ever
    let frozen = |q: &[f64], _u: &[f64], _dt: f64| q.to_vec();
    let run = client
        .drive(&info.session_id, &[0.5, 0.5], &[7.5, 1.5], frozen, DT, 100)
        .await
        .unwrap();
    assert_eq!(run.end, LoopEnd::Stalled);
    assert!(
        run.states.len() <= 12,
        "stalled after {} states",
        run.states.len()
    );
    // a moving plant on the same session is not
    let run = euler_drive(&mut client, &info.session_id, &[0.5, 0.5], &[7.5, 1.5], 100)
        .await
        .unwrap();
    assert_eq!(run.end, LoopEnd::Reached);
    server.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_ros_map_is_driven_like_a_moving_ai_map() {
    let dir = std::env::temp_dir().join(format!("np-ros-map-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    // 10 x 5 image, row 0 at the top: a wall down the middle with a gap in the top row, and an
    // unknown (grey) cell that must count as blocked
    let mut pixels = vec![254u8; 50];
    for row in 1..5 {
        pixels[row * 10 + 5] = 0;
    }
    pixels[3 * 10 + 8] = 205;
    let mut pgm = b"P5\n10 5\n255\n".to_vec();
    pgm.extend_from_slice(&pixels);
    std::fs::write(dir.join("map.pgm"), &pgm).unwrap();
    std::fs::write(
        dir.join("map.yaml"),
        "image: map.pgm\nresolution: 0.1\norigin: [2.0, -1.0, 0.0]\nnegate: 0\noccupied_thresh: 0.65\nfree_thresh: 0.196\n",
    )
    .unwrap();
    let world = world_from_ros(&dir.join("map.yaml")).unwrap();
    assert_eq!(world.lower, vec![2.0, -1.0]);
    let occupied = world.occupancy.as_ref().unwrap().occupied.clone();
    assert_eq!(occupied.iter().filter(|&&b| b != 0).count(), 5);
    let (server, _) = common::start_default().await;
    let mut client = Client::connect(&server.url()).await.unwrap();
    let info = client
        .create_session(holonomic(world, 0.4, 0.05))
        .await
        .unwrap();
    assert_eq!(info.cells, vec![10, 5]);
    // from the bottom left to the bottom right: up through the gap at the top (y row 4)
    let run = euler_drive(
        &mut client,
        &info.session_id,
        &[2.05, -0.95],
        &[2.95, -0.95],
        2_000,
    )
    .await
    .unwrap();
    assert_eq!(run.end, LoopEnd::Reached);
    assert!(
        run.states.iter().any(|q| q[1] > -0.6),
        "it went through the gap"
    );
    for q in &run.states {
        let (x, y) = (((q[0] - 2.0) / 0.1) as usize, ((q[1] + 1.0) / 0.1) as usize);
        assert_eq!(occupied[y.min(4) * 10 + x.min(9)], 0, "{q:?} is blocked");
    }
    server.shutdown().await.unwrap();
    let _ = std::fs::remove_dir_all(dir);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_3d_occupancy_grid_is_driven_by_the_server_and_by_a_client() {
    // 6 x 6 x 6 cells, a wall at z = 3 with one hole at (4, 1)
    let n = 6;
    let mut occupied = vec![false; n * n * n];
    for y in 0..n {
        for x in 0..n {
            occupied[x + n * (y + n * 3)] = !(x == 4 && y == 1);
        }
    }
    let g = OccupancyGrid::new(vec![n, n, n], occupied).unwrap();
    let (server, _) = common::start_default().await;
    let mut client = Client::connect(&server.url()).await.unwrap();
    let world = world_from_grid(&g, &[0.0; 3], &[6.0; 3]);
    let info = client
        .create_session(proto::CreateSessionRequest {
            world_ref: String::new(),
            world: Some(world),
            plant: Some(holonomic_plant(3)),
            controller: None,
        })
        .await
        .unwrap();
    assert_eq!(info.cells, vec![6, 6, 6]);
    let (start, goal) = ([0.5, 5.5, 0.5], [0.5, 5.5, 5.5]);
    let blocked = |q: &[f64]| {
        let c: Vec<usize> = q.iter().map(|x| (x.floor() as usize).min(n - 1)).collect();
        g.occupied()[c[0] + n * (c[1] + n * c[2])]
    };
    // the client's Euler steps at the default tolerance (half a cell) and speed (1 per second)
    let run = client
        .drive(&info.session_id, &start, &goal, euler, 0.4, 5_000)
        .await
        .unwrap();
    assert_eq!(run.end, LoopEnd::Reached);
    assert!(run.states.iter().all(|q| !blocked(q)));
    // and the server's own RK4 steps (Drive)
    let steps: Vec<proto::DriveStep> = {
        let mut s = client
            .raw()
            .drive(proto::DriveRequest {
                session_id: info.session_id.clone(),
                start: start.to_vec(),
                target: goal.to_vec(),
                ..Default::default()
            })
            .await
            .unwrap()
            .into_inner();
        let mut v = Vec::new();
        while let Some(step) = tokio_stream::StreamExt::next(&mut s).await {
            v.push(step.unwrap());
        }
        v
    };
    assert!(steps.last().unwrap().reply.as_ref().unwrap().reached);
    assert!(steps.iter().all(|s| !blocked(&s.state)));
    server.shutdown().await.unwrap();
}

// ---- worlds of boxes and balls ------------------------------------------------------------------

use neuropilot::apps::bench::worlds::{self, segment_hits};
use neuropilot::model::obstacles::Obstacle;

/// The generator's seed of the CI worlds (fixed before the default field changed).
const WORLDS_SEED: u64 = 1;

fn ratios(runs: &[worlds::Run]) -> (f64, f64) {
    let mut r: Vec<f64> = runs.iter().map(|r| r.ratio).collect();
    r.sort_by(f64::total_cmp);
    let at = |p: f64| r[((r.len() - 1) as f64 * p).round() as usize];
    (at(0.5), at(0.9))
}

/// `bench worlds`' generator, through the gRPC API with every setting default: 12 worlds in 2-D
/// and 4 in 3-D, 4 start–target pairs each, the client's Euler steps of a quarter spacing, every
/// step checked exactly against the boxes and balls, paths against the fine-grid optimum. With
/// the dipole field (the old default) 45 of the 48 2-D scenarios were reached (3 stalled), p90
/// 1.30.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn random_box_and_ball_worlds_are_reached_on_near_shortest_paths_by_default() {
    let (server, _) = common::start_default().await;
    for (dim, count) in [(2, 12), (3, 4)] {
        let mut runs = Vec::new();
        for (i, w) in worlds::worlds(dim, count, WORLDS_SEED)
            .unwrap()
            .iter()
            .enumerate()
        {
            runs.extend(worlds::drive_world(&server.url(), i, w).await.unwrap());
        }
        assert_eq!(runs.len(), 4 * count);
        let failed: Vec<_> = runs.iter().filter(|r| r.outcome != "reached").collect();
        assert!(failed.is_empty(), "{dim}-D: {failed:?}");
        let (median, p90) = ratios(&runs);
        assert!(
            median <= 1.00 && p90 <= 1.10,
            "{dim}-D: median {median}, p90 {p90}"
        );
    }
    server.shutdown().await.unwrap();
}

/// A session of the holonomic plant in the unit square with `obstacles` on `cells`², the
/// controller's settings default but for `speed` and `tolerance` (0 = default) and `field`.
fn box_world(
    cells: u32,
    obstacles: &[Obstacle],
    clearance: Option<f64>,
    field: &str,
) -> proto::CreateSessionRequest {
    let w = worlds::World {
        dim: 2,
        cells: cells as usize,
        obstacles: obstacles.to_vec(),
        pairs: vec![],
        optimum: vec![],
    };
    let mut req = w.request();
    req.world.as_mut().unwrap().clearance = clearance;
    req.controller = Some(proto::ControllerSpec {
        field: field.into(),
        ..Default::default()
    });
    req
}

/// Drives `req`'s session from `start` to `target` with Euler steps `dt` (speed and tolerance
/// as `req` sets them); the run, checked exactly against `obstacles` step by step.
async fn drive_checked(
    client: &mut Client,
    req: proto::CreateSessionRequest,
    start: &[f64],
    target: &[f64],
    dt: f64,
    max_steps: usize,
) -> Result<ClosedLoop, ClientError> {
    let obstacles: Vec<Obstacle> = req
        .world
        .as_ref()
        .unwrap()
        .obstacles
        .iter()
        .map(|o| match o.shape.as_ref().unwrap() {
            proto::obstacle::Shape::Box(b) => Obstacle::cuboid(&b.lower, &b.upper),
            proto::obstacle::Shape::Ball(b) => Obstacle::ball(&b.center, b.radius),
        })
        .collect();
    let info = client.create_session(req).await?;
    let run = client
        .drive(&info.session_id, start, target, euler, dt, max_steps)
        .await?;
    for w in run.states.windows(2) {
        assert!(
            !segment_hits(&obstacles, &w[0], &w[1]),
            "the step {:?} -> {:?} cuts an obstacle",
            w[0],
            w[1]
        );
    }
    Ok(run)
}

/// One box [0.35, 0.65]² between (0.9, 0.9) and (0.1, 0.1): the plant must leave the diagonal,
/// where the dipole field (the old default) came to rest and never arrived.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn one_box_on_the_diagonal_is_passed_at_every_resolution() {
    let (server, _) = common::start_default().await;
    let mut client = Client::connect(&server.url()).await.unwrap();
    let block = [Obstacle::cuboid(&[0.35, 0.35], &[0.65, 0.65])];
    for cells in [20, 40, 64] {
        let mut req = box_world(cells, &block, None, "");
        req.controller = Some(proto::ControllerSpec {
            speed: 0.5,
            tolerance: 0.03,
            ..Default::default()
        });
        let run = drive_checked(&mut client, req, &[0.9, 0.9], &[0.1, 0.1], 0.01, 3_000)
            .await
            .unwrap();
        assert_eq!(run.end, LoopEnd::Reached, "{cells}²");
        // around the box by a corner, the default clearance of half a spacing away: at most
        // 15 % over the shortest way, 2 √(0.25² + 0.55²)
        let shortest = 2.0 * (0.25f64.powi(2) + 0.55f64.powi(2)).sqrt();
        assert!(
            run.path_length() < 1.15 * shortest,
            "{cells}²: {}",
            run.path_length()
        );
    }
    server.shutdown().await.unwrap();
}

/// A wall across the unit square at x ∈ [0.46, 0.54] (off the lattice's faces) with a gap of
/// `width` spacings of 20 cells, its lower side 0.3 spacing above a lattice line.
fn wall_with_gap(width: f64) -> Vec<Obstacle> {
    let h = 1.0 / 20.0;
    let lo = 9.3 * h;
    vec![
        Obstacle::cuboid(&[0.46, 0.0], &[0.54, lo]),
        Obstacle::cuboid(&[0.46, lo + width * h], &[0.54, 1.0]),
    ]
}

/// Passages 1, 2 and 3 spacings wide between two boxes, not lined up with the lattice, stay open
/// under every clearance; with the prudent coverage of the dipole field (the old default) the
/// one a spacing wide is closed.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn passages_one_two_and_three_cells_wide_stay_open_at_every_clearance() {
    let (server, _) = common::start_default().await;
    let mut client = Client::connect(&server.url()).await.unwrap();
    let (start, target) = ([0.1, 0.8], [0.9, 0.2]);
    for width in [1.0, 2.0, 3.0] {
        for clearance in [None, Some(0.0), Some(0.025), Some(0.05), Some(0.1)] {
            let req = box_world(20, &wall_with_gap(width), clearance, "");
            // Euler steps of a quarter spacing at the default speed 1
            let run = drive_checked(&mut client, req, &start, &target, 0.0125, 4_000)
                .await
                .unwrap_or_else(|e| panic!("width {width}, clearance {clearance:?}: {e}"));
            assert_eq!(
                run.end,
                LoopEnd::Reached,
                "width {width}, clearance {clearance:?}"
            );
            // through the gap
            assert!(run.states.iter().any(|q| (0.46..=0.54).contains(&q[0])));
        }
    }
    let req = box_world(20, &wall_with_gap(1.0), None, "dipole");
    let e = drive_checked(&mut client, req, &start, &target, 0.0125, 100)
        .await
        .unwrap_err();
    assert!(matches!(e, ClientError::Status(s) if s.code() == Code::FailedPrecondition));
    server.shutdown().await.unwrap();
}

/// A gap a quarter of a spacing wide, its upper side 0.05 spacing above a neuron's centre: the
/// lattice cannot keep it, and the first tick at a target
/// behind it is refused with the passage and the cells that keep it; a session with those cells
/// reaches the target. A target on the start's side of the same world is reached: the gap the
/// path does not need refuses nothing.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_passage_the_lattice_cannot_keep_is_named_with_the_cells_that_keep_it() {
    let (server, _) = common::start_default().await;
    let mut client = Client::connect(&server.url()).await.unwrap();
    let wall = wall_with_gap(0.25);
    let (start, behind, beside) = ([0.1, 0.8], [0.9, 0.2], [0.2, 0.1]);
    let run = drive_checked(
        &mut client,
        box_world(20, &wall, None, ""),
        &start,
        &beside,
        0.0125,
        4_000,
    )
    .await
    .unwrap();
    assert_eq!(run.end, LoopEnd::Reached);
    let e = drive_checked(
        &mut client,
        box_world(20, &wall, None, ""),
        &start,
        &behind,
        0.0125,
        100,
    )
    .await
    .unwrap_err();
    let ClientError::Status(s) = e else {
        panic!("{e}")
    };
    assert_eq!(s.code(), Code::FailedPrecondition, "{s:?}");
    let msg = s.message();
    assert!(
        msg.contains("passage") && msg.contains("world.obstacles[0]"),
        "{msg}"
    );
    // it is placed at the gap, x in the wall [0.46, 0.54], y about 0.47
    let near: Vec<f64> = msg
        .split("near [")
        .nth(1)
        .and_then(|t| t.split(']').next())
        .map(|t| t.split(',').filter_map(|x| x.trim().parse().ok()).collect())
        .unwrap_or_default();
    assert!(
        near.len() == 2 && (0.4..=0.6).contains(&near[0]) && (near[1] - 0.47).abs() < 0.05,
        "{msg}"
    );
    // the cells it names, e.g. "cells [60, 60] would keep it"
    let keep: u32 = msg
        .split("cells [")
        .nth(2)
        .and_then(|t| t.split(',').next())
        .and_then(|k| k.trim().parse().ok())
        .unwrap_or_else(|| panic!("no cells in {msg}"));
    assert!(keep > 20 && keep % 20 == 0, "{msg}");
    let run = drive_checked(
        &mut client,
        box_world(keep, &wall, None, ""),
        &start,
        &behind,
        0.25 / keep as f64,
        20_000,
    )
    .await
    .unwrap();
    assert_eq!(run.end, LoopEnd::Reached, "{msg}");
    server.shutdown().await.unwrap();
}

/// Many more worlds, and 6-D ones (8⁶ neurons: tens of seconds in a dev build), as `bench worlds`
/// draws them: every scenario reached without a collision in every dimension, the bounds on path
/// length in 2-D and 3-D (figures in docs/worlds.md).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
#[ignore = "about a minute in a dev build: run by hand"]
async fn many_random_worlds_in_two_three_and_six_dimensions() {
    let (server, _) = common::start_default().await;
    for (dim, count) in [(2, 50), (3, 20), (6, 8)] {
        let mut runs = Vec::new();
        for (i, w) in worlds::worlds(dim, count, WORLDS_SEED)
            .unwrap()
            .iter()
            .enumerate()
        {
            runs.extend(worlds::drive_world(&server.url(), i, w).await.unwrap());
        }
        let failed: Vec<_> = runs.iter().filter(|r| r.outcome != "reached").collect();
        assert!(failed.is_empty(), "{dim}-D: {failed:?}");
        if dim <= 3 {
            let (median, p90) = ratios(&runs);
            assert!(
                median <= 1.00 && p90 <= 1.10,
                "{dim}-D: median {median}, p90 {p90}"
            );
        }
    }
    server.shutdown().await.unwrap();
}

/// A mixed world (an occupancy grid with a box and a ball on it) and a 1-D world of intervals,
/// every setting default: both take the descent field and are reached without a step through an
/// obstacle (the grid checked cell by cell, boxes and balls exactly).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn mixed_and_one_dimensional_worlds_are_reached_by_default() {
    let (server, _) = common::start_default().await;
    let mut client = Client::connect(&server.url()).await.unwrap();
    // 16 × 16 cells over [0, 16]²: a wall at x = 8 with a door at y = 8, a box and a ball
    let mut rows = vec!["........#......."; 16];
    rows[8] = "................";
    let g = grid(&rows);
    let mut world = world_from_grid(&g, &[0.0, 0.0], &[16.0, 16.0]);
    let solids = [
        Obstacle::cuboid(&[2.3, 3.1], &[5.6, 6.2]),
        Obstacle::ball(&[11.5, 11.0], 2.2),
    ];
    world.obstacles = worlds::World {
        dim: 2,
        cells: 16,
        obstacles: solids.to_vec(),
        pairs: vec![],
        optimum: vec![],
    }
    .request()
    .world
    .unwrap()
    .obstacles;
    world.cells = vec![32, 32];
    let info = client
        .create_session(holonomic(world, 1.0, 0.0))
        .await
        .unwrap();
    assert_eq!(info.field, "descent");
    let run = euler_drive(
        &mut client,
        &info.session_id,
        &[1.0, 1.0],
        &[14.5, 14.5],
        20_000,
    )
    .await
    .unwrap();
    assert_eq!(run.end, LoopEnd::Reached);
    for w in run.states.windows(2) {
        assert!(!segment_hits(&solids, &w[0], &w[1]), "{w:?}");
        assert!(!step_collides(&g, &w[0], &w[1]), "{w:?}");
    }
    // 1-D: [0, 1] on 40 cells, an interval (a box) and a ball: between them the target is
    // reached; past either there is no path, and the answer names no passage
    let line = [
        Obstacle::cuboid(&[0.2], &[0.31]),
        Obstacle::ball(&[0.7], 0.05),
    ];
    let w = worlds::World {
        dim: 1,
        cells: 40,
        obstacles: line.to_vec(),
        pairs: vec![],
        optimum: vec![],
    };
    let info = client.create_session(w.request()).await.unwrap();
    assert_eq!(info.field, "descent");
    for (start, target) in [(0.35, 0.64), (0.62, 0.33), (0.05, 0.19)] {
        let run = client
            .drive(&info.session_id, &[start], &[target], euler, 0.00625, 1_000)
            .await
            .unwrap();
        assert_eq!(run.end, LoopEnd::Reached, "{start} -> {target}");
        for w in run.states.windows(2) {
            assert!(!segment_hits(&line, &w[0], &w[1]), "{w:?}");
        }
    }
    let e = client
        .drive(&info.session_id, &[0.55], &[0.95], euler, 0.00625, 1_000)
        .await
        .unwrap_err();
    assert!(
        matches!(&e, ClientError::Status(s) if s.code() == Code::FailedPrecondition && !s.message().contains("passage")),
        "{e}"
    );
    server.shutdown().await.unwrap();
}
