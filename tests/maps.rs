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
