//! The applications built on the library: the paper's experiments, the Moving AI scenarios, the
//! shared-memory demo, the dashboard's watch demo, the learning workflows, and the benches. The
//! binary's subcommands call into these; nothing below imports them.

pub mod bench;
pub mod demo;
pub mod learn;
pub mod plot;
pub mod reproduce;
pub mod scenarios;
pub mod watch;

/// What can stop an application (a demo or a bench).
#[derive(Debug, thiserror::Error)]
pub enum AppError {
    /// The numerics refused something.
    #[error(transparent)]
    Model(#[from] crate::model::ModelError),
    /// The server could not run.
    #[error(transparent)]
    Serve(#[from] crate::grpc::ServeError),
    /// A client call failed.
    #[error(transparent)]
    Client(#[from] crate::client::ClientError),
    /// The server answered with an error.
    #[error(transparent)]
    Status(#[from] tonic::Status),
    /// Telemetry could not start.
    #[error(transparent)]
    Telemetry(#[from] crate::telemetry::TelemetryError),
    /// A process or file could not be used.
    #[error("{what}: {source}")]
    Io {
        /// What was being done.
        what: String,
        /// The system error.
        source: std::io::Error,
    },
    /// A task of the application panicked or was cancelled.
    #[error("a task failed: {0}")]
    Task(#[from] tokio::task::JoinError),
    /// The run did not go as it must (a stream ended early, no progress, ...).
    #[error("{0}")]
    Failed(String),
}
