//! Helpers shared by the integration tests.
#![allow(dead_code)]

use neuropilot::grpc::proto::controller_client::ControllerClient;
use neuropilot::grpc::RunningServer;
use neuropilot::service::{NoWeights, ServiceConfig, WeightsStore};
use std::path::PathBuf;
use std::sync::Arc;
use tonic::transport::Channel;

/// The generated gRPC client.
pub type Client = ControllerClient<Channel>;

/// A server in this process on a free loopback port, and a client connected to it.
pub async fn start(
    config: ServiceConfig,
    weights: Arc<dyn WeightsStore>,
) -> (RunningServer, Client) {
    let server = RunningServer::start("127.0.0.1:0".parse().unwrap(), config, weights)
        .await
        .expect("server starts");
    let client = ControllerClient::connect(server.url())
        .await
        .expect("connects");
    (server, client)
}

/// A server with the default configuration and no weights directory.
pub async fn start_default() -> (RunningServer, Client) {
    start(ServiceConfig::default(), Arc::new(NoWeights)).await
}

/// The test maps (Moving AI format, with provenance in their README).
pub fn maps_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/data/maps")
}
