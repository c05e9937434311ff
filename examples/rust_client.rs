//! A Rust client of `neuropilot serve` (tonic), usable as a template: creates a session, drives the
//! paper's rotation plant (alpha_max = pi/2) from (0.9, 0.9) to (0.1, 0.1) in a closed loop over
//! `StreamControl` with its own RK4 integration of the plant, then asks `GetField` for the
//! equilibrium and planned speeds and plots them with the path.
//!
//! ```text
//! cargo run --bin neuropilot -- serve &            # listens on 127.0.0.1:50051
//! cargo run --example rust_client -- --out path.png
//! ```

use clap::Parser;
use neuropilot::client::{rotation_plant, session, world, Client, LoopEnd};
use neuropilot::grpc::proto;
use std::f64::consts::FRAC_PI_2;
use std::path::PathBuf;

#[derive(Parser)]
struct Args {
    /// Server URL.
    #[arg(long, default_value = "http://127.0.0.1:50051")]
    server: String,
    /// Neurons per axis.
    #[arg(long, default_value_t = 32)]
    cells: u32,
    /// PNG of the path over the field (none when empty).
    #[arg(long, default_value = "rust_client_path.png")]
    out: PathBuf,
}

/// The paper's Eq. 17: q' = R(alpha(q)) f0 u, alpha = 2 alpha_max (0.5 - d) inside the circle.
fn velocity(q: [f64; 2], u: &[f64]) -> [f64; 2] {
    let d = ((q[0] - 0.5).powi(2) + (q[1] - 0.5).powi(2)).sqrt();
    let alpha = if d < 0.5 {
        2.0 * FRAC_PI_2 * (0.5 - d)
    } else {
        0.0
    };
    let (x, y) = (u[0] - u[2], u[1] - u[3]); // f0 u
    let (s, c) = alpha.sin_cos();
    [c * x - s * y, s * x + c * y]
}

/// One RK4 step with the control held.
fn rk4(q: [f64; 2], u: &[f64], dt: f64) -> [f64; 2] {
    let add = |a: [f64; 2], k: [f64; 2], h: f64| [a[0] + h * k[0], a[1] + h * k[1]];
    let k1 = velocity(q, u);
    let k2 = velocity(add(q, k1, dt / 2.0), u);
    let k3 = velocity(add(q, k2, dt / 2.0), u);
    let k4 = velocity(add(q, k3, dt), u);
    [0, 1].map(|i| q[i] + dt / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i]))
}

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    let args = Args::parse();
    let (start, target) = ([0.9, 0.9], [0.1, 0.1]);
    let mut client = Client::connect(&args.server).await?;
    let info = client
        .create_session(session(
            world(&[0.0, 0.0], &[1.0, 1.0], &[args.cells, args.cells], vec![]),
            rotation_plant(FRAC_PI_2),
        ))
        .await?;
    eprintln!(
        "session {} ({} neurons, {} interneurons)",
        info.session_id, info.neurons, info.interneurons
    );

    // the closed loop over StreamControl with this client's own RK4 steps
    let dt = 0.25 / args.cells as f64;
    let step = |q: &[f64], u: &[f64], dt: f64| rk4([q[0], q[1]], u, dt).to_vec();
    let run = client
        .drive(&info.session_id, &start, &target, step, dt, 5000)
        .await?;
    let reached = run.end == LoopEnd::Reached;
    let path: Vec<[f64; 2]> = run.states.iter().map(|q| [q[0], q[1]]).collect();
    let q = path.last().copied().unwrap_or(start);
    println!(
        "{{\"reached\": {reached}, \"steps\": {}, \"final_state\": [{}, {}]}}",
        path.len(),
        q[0],
        q[1]
    );

    if !args.out.as_os_str().is_empty() {
        let field = client
            .raw()
            .get_field(proto::FieldRequest {
                session_id: info.session_id.clone(),
                state: start.to_vec(),
                target: target.to_vec(),
                samples_per_axis: 10,
            })
            .await?
            .into_inner();
        let arrows = field
            .points
            .chunks(2)
            .zip(field.velocities.chunks(2))
            .filter(|(_, v)| v[0].is_finite())
            .map(|(p, v)| ([p[0], p[1]], [0.05 * v[0], 0.05 * v[1]]))
            .collect();
        let panel = neuropilot::apps::plot::Panel {
            title: "rotation plant over gRPC".into(),
            lower: [0.0, 0.0],
            upper: [1.0, 1.0],
            heat: Some(neuropilot::apps::plot::Heat {
                cells: [field.cells[0] as usize, field.cells[1] as usize],
                values: field.activity,
            }),
            arrows,
            paths: vec![path.clone()],
            points: vec![(start, "start".into()), (target, "target".into())],
        };
        neuropilot::apps::plot::panels(&args.out, "neuropilot rust client", 1, 1, 500, &[panel])?;
        eprintln!("wrote {}", args.out.display());
    }
    client.close(&info.session_id).await?;
    anyhow::ensure!(reached, "the plant did not reach the target");
    Ok(())
}
