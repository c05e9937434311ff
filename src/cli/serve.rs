//! `neuropilot serve`: the gRPC API until SIGINT/SIGTERM.

use super::telemetry::TelemetryArgs;
use anyhow::{anyhow, Context, Result};
use neuropilot::formats::weights::WeightsDir;
use neuropilot::service::{NoWeights, ServiceConfig, WeightsStore};
use std::path::PathBuf;
use std::sync::Arc;

/// Arguments of `neuropilot serve`.
#[derive(clap::Args)]
pub struct Args {
    /// Address to listen on.
    #[arg(long, default_value = "127.0.0.1:50051")]
    listen: std::net::SocketAddr,
    /// TOML file with limits and defaults (see `neuropilot::service::config`).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Serve the `*.safetensors` weights files of this directory by name (the file stem) for
    /// `ControllerSpec.weights` of LEARNED sessions; `Learn` with `save_as` saves here.
    #[arg(long)]
    weights: Option<PathBuf>,
    /// PEM certificate chain: serve over TLS (with `--tls-key`).
    #[arg(long, value_name = "FILE", requires = "tls_key")]
    tls_cert: Option<PathBuf>,
    /// PEM private key of the certificate.
    #[arg(long, value_name = "FILE", requires = "tls_cert")]
    tls_key: Option<PathBuf>,
    /// PEM CA certificate: clients must present a certificate it signed (mutual TLS).
    #[arg(long, value_name = "FILE", requires = "tls_cert")]
    tls_client_ca: Option<PathBuf>,
    /// A file holding the bearer token every RPC but health must carry
    /// (`authorization: Bearer <token>`).
    #[arg(long, value_name = "FILE")]
    auth_token_file: Option<PathBuf>,
    /// Serve a bearer token without TLS on an address other hosts reach (anything but
    /// 127.0.0.0/8 and ::1), where it travels in clear: refused without this flag.
    #[arg(long)]
    allow_plaintext_token: bool,
    #[command(flatten)]
    telemetry: TelemetryArgs,
}

/// Serves until a signal.
pub fn run(a: Args) -> Result<()> {
    let mut config = match &a.config {
        Some(path) => ServiceConfig::from_file(path)
            .map_err(|e| anyhow!(e))
            .context("reading --config")?,
        None => ServiceConfig::default(),
    };
    let store: Arc<dyn WeightsStore> = match &a.weights {
        Some(dir) => Arc::new(
            WeightsDir::open(dir)
                .with_context(|| format!("opening --weights {}", dir.display()))?
                .with_max_bytes(config.limits.max_weights_bytes),
        ),
        None => Arc::new(NoWeights),
    };
    a.telemetry.apply(&mut config.telemetry);
    let sec = &mut config.security;
    for (flag, slot) in [
        (a.tls_cert, &mut sec.tls_cert),
        (a.tls_key, &mut sec.tls_key),
        (a.tls_client_ca, &mut sec.tls_client_ca),
        (a.auth_token_file, &mut sec.auth_token_file),
    ] {
        if flag.is_some() {
            *slot = flag;
        }
    }
    config
        .validate()
        .map_err(|e| anyhow!(e))
        .context("the security flags")?;
    let listen = a.listen;
    neuropilot::grpc::security::check_plaintext_token(
        listen,
        &config.security,
        a.allow_plaintext_token,
    )?;
    super::block_on(async move {
        let _guard =
            neuropilot::telemetry::init(&config.telemetry).context("starting telemetry")?;
        let listener = tokio::net::TcpListener::bind(listen)
            .await
            .with_context(|| format!("listening on {listen}"))?;
        neuropilot::grpc::serve_with(listener, config, store, super::shutdown_signal())
            .await
            .context("serving")
    })?
}
