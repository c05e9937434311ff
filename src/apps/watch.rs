//! `neuropilot demo --dashboard ADDR`: a server with the dashboard on, and a built-in client that
//! drives the paper's rotation plant back and forth between two corners of a unit square with
//! two round obstacles, over gRPC (StreamControl, client-side RK4), paced so that a person can
//! watch the path on the page.

use crate::apps::AppError;
use crate::client::{ball, rotation_plant, session, world, Client};
use crate::grpc::RunningServer;
use crate::model::plant::{rk4_step, RotationPlant};
use crate::service::{NoWeights, ServiceConfig};
use crate::telemetry::TelemetryConfig;
use std::net::SocketAddr;
use std::sync::Arc;
use std::time::Duration;
use tokio_util::sync::CancellationToken;

/// What the demo runs.
#[derive(Debug, Clone)]
pub struct DemoConfig {
    /// gRPC address of the demo's server (port 0 = any).
    pub listen: SocketAddr,
    /// Telemetry; `dashboard` should be set.
    pub telemetry: TelemetryConfig,
    /// Lattice cells per axis.
    pub cells: u32,
    /// Pause between ticks (the plant's pace on the page).
    pub pace: Duration,
}

impl Default for DemoConfig {
    fn default() -> Self {
        DemoConfig {
            listen: "127.0.0.1:0".parse().expect("address"),
            telemetry: TelemetryConfig {
                dashboard: Some("127.0.0.1:8080".parse().expect("address")),
                ..TelemetryConfig::default()
            },
            cells: 32,
            pace: Duration::from_millis(10),
        }
    }
}

/// A running demo.
pub struct Demo {
    /// Its server.
    pub server: RunningServer,
    stop: CancellationToken,
    driver: tokio::task::JoinHandle<Result<(), AppError>>,
}

impl Demo {
    /// `http://ADDR/` of the dashboard.
    pub fn dashboard_url(&self) -> Option<String> {
        self.server.dashboard_addr.map(|a| format!("http://{a}/"))
    }

    /// Stops the driving client and the server.
    pub async fn stop(self) -> Result<(), AppError> {
        self.stop.cancel();
        let driven = self.driver.await?;
        self.server.shutdown().await?;
        driven
    }
}

/// Starts the server and the driving client.
pub async fn start(cfg: DemoConfig) -> Result<Demo, AppError> {
    let config = ServiceConfig {
        telemetry: cfg.telemetry.clone(),
        ..ServiceConfig::default()
    };
    let server = RunningServer::start(cfg.listen, config, Arc::new(NoWeights)).await?;
    let stop = CancellationToken::new();
    let driver = tokio::spawn(drive(server.url(), cfg.cells, cfg.pace, stop.clone()));
    Ok(Demo {
        server,
        stop,
        driver,
    })
}

/// Runs the demo until `shutdown` resolves.
pub async fn run(
    cfg: DemoConfig,
    shutdown: impl std::future::Future<Output = ()>,
) -> Result<(), AppError> {
    let demo = start(cfg).await?;
    if let Some(url) = demo.dashboard_url() {
        tracing::info!(%url, "demo running: open the dashboard");
        eprintln!("neuropilot demo: dashboard at {url} (Ctrl-C stops)");
    }
    shutdown.await;
    demo.stop().await
}

async fn drive(
    url: String,
    cells: u32,
    pace: Duration,
    stop: CancellationToken,
) -> Result<(), AppError> {
    let mut client = Client::connect(&url).await?;
    let obstacles = vec![ball(&[0.35, 0.6], 0.13), ball(&[0.65, 0.35], 0.13)];
    let info = client
        .create_session(session(
            world(&[0.0, 0.0], &[1.0, 1.0], &[cells, cells], obstacles),
            rotation_plant(std::f64::consts::FRAC_PI_2),
        ))
        .await?;
    let plant = RotationPlant::new(std::f64::consts::FRAC_PI_2)?;
    let mut stream = client.open_stream(&info.session_id).await?;
    let corners = [[0.9, 0.9], [0.1, 0.1]];
    let mut leg = 0usize;
    let dt = 0.25 / cells as f64;
    let mut q = corners[0].to_vec();
    let mut next = vec![0.0; 2];
    let mut new_target = true;
    let mut steps_this_leg = 0usize;
    while !stop.is_cancelled() {
        let target = corners[(leg + 1) % 2];
        let r = tokio::select! {
            r = stream.tick(&q, new_target.then_some(&target[..]), None) => r,
            _ = stop.cancelled() => break,
        };
        let Ok(r) = r else { break };
        new_target = false;
        steps_this_leg += 1;
        if r.reached || steps_this_leg > 20_000 {
            leg += 1;
            new_target = true;
            steps_this_leg = 0;
        } else {
            rk4_step(&plant, &q, &r.control, dt, &mut next);
            std::mem::swap(&mut q, &mut next);
        }
        tokio::select! {
            _ = tokio::time::sleep(pace) => {}
            _ = stop.cancelled() => break,
        }
    }
    drop(stream);
    let _ = client.close(&info.session_id).await;
    Ok(())
}
