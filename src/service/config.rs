//! Service configuration: limits and defaults, read from an optional TOML file.
//!
//! ```toml
//! [limits]
//! max_sessions = 16384
//! max_neurons_per_session = 4194304
//! max_total_memory_bytes = 4294967296
//! max_streams_per_session = 64
//! max_field_samples = 4096
//! max_drive_steps = 1000000
//! max_controls = 1024
//! max_obstacles = 10000
//! max_obstacle_checks = 1073741824        # obstacles x neurons
//! max_receptive_field_neurons = 1048576   # neurons one state's receptive field touches
//! max_field_work = 268435456              # GetField: sample points x neurons
//! max_learn_work_per_sample = 67108864    # neurons x (dimensions + controls + 1)
//! max_learn_work_per_report = 4294967296  # samples per report x work per sample + the report
//! max_weights_bytes = 1073741824
//! max_name_length = 128
//! max_weights_names = 1024                # names in the weights store; past it a new save_as is refused
//! max_request_bytes = 16777216            # gRPC message size limits, both ways
//! max_reply_bytes = 67108864
//! max_streams_per_connection = 4096       # HTTP/2 concurrent streams per connection
//! max_connections = 1024                  # open connections; at the cap handshakes go first
//! max_relax_work = 134217728             # one relaxation: iterations x neurons (about a second)
//! max_learn_jobs = 0                      # Learns running at once (0 = the cores)
//! max_learn_jobs_per_session = 2          # Learns running at once on one session
//! max_field_cache_bytes = 268435456      # relaxed target fields shared by the sessions of a world
//!
//! [defaults]
//! solver = "auto"
//! drive_max_steps = 20000
//! stall_window = 400
//! relax_tolerance = 1e-8
//! relax_max_iterations = 100000
//!
//! [runtime]
//! channel_capacity = 8
//! idle_timeout_secs = 600
//! shm_fault_timeout_ms = 500       # shared-memory plant silent this long: UNAVAILABLE
//! shm_liveness_ms = 50             # dead-process check interval
//! shm_attach_timeout_ms = 3000
//! shm_max_control_norm = 1000.0   # a longer control to a plant is scaled down to it (counted)
//! shutdown_grace_ms = 5000         # SIGTERM: the process ends within this, whatever clients do
//! compute_threads = 0              # request checks, world builds, fields at once (0 = the cores)
//! compute_queue = 64               # waiting for them; past it RESOURCE_EXHAUSTED
//! layer_threads = 0                # threads running every session's layers (0 = the cores)
//!
//! [security]                       # all unset by default: plaintext, no token
//! tls_cert = "server.pem"          # PEM certificate chain; with tls_key: TLS (rustls)
//! tls_key = "server.key"           # PEM private key
//! tls_client_ca = "ca.pem"         # PEM CA: clients must present a certificate it signed (mTLS)
//! auth_token_file = "token"        # every RPC but grpc.health.v1 needs `authorization: Bearer <token>`
//! handshake_timeout_ms = 10000     # a connection's TLS handshake (or first bytes) within this
//!
//! [telemetry]                      # all off by default; see `crate::telemetry`
//! log_format = "text"              # or "json"
//! trace_file = "trace.json"        # Chrome/Perfetto trace of every tick
//! trace_filter = "neuropilot=trace"
//! metrics = "127.0.0.1:9100"       # Prometheus text at /metrics
//! dashboard = "127.0.0.1:8080"     # live page
//! ```

use serde::{Deserialize, Serialize};
use std::path::Path;

/// Limits past which requests get RESOURCE_EXHAUSTED.
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(default, deny_unknown_fields)]
pub struct Limits {
    /// Open sessions at once.
    pub max_sessions: usize,
    /// Discretizing neurons in one session.
    pub max_neurons_per_session: usize,
    /// Estimated memory of all sessions together, in bytes.
    pub max_total_memory_bytes: u64,
    /// StreamControl and Drive streams running on one session at once.
    pub max_streams_per_session: usize,
    /// Sample points of one GetField request (`samples_per_axis^n`).
    pub max_field_samples: usize,
    /// Largest `max_steps` of a Drive request.
    pub max_drive_steps: u32,
    /// Controls of one plant (columns of `plant.linear.f`).
    pub max_controls: usize,
    /// Box and ball obstacles of one world.
    pub max_obstacles: usize,
    /// Obstacle tests of building one world: obstacles × neurons.
    pub max_obstacle_checks: u64,
    /// Neurons one receptive field touches (coding a state visits each of them).
    pub max_receptive_field_neurons: u64,
    /// Work of one GetField: sample points × neurons (every sample point relaxes a field).
    pub max_field_work: u64,
    /// Work of one Learn sample: neurons × (dimensions + controls + 1) (one relaxation and one
    /// Hebbian update).
    pub max_learn_work_per_sample: u64,
    /// Work between two progress reports of a Learn: samples per report × the work per sample,
    /// plus the report's own measures. A default `report_every` is lowered to fit.
    pub max_learn_work_per_report: u64,
    /// Bytes of one learned weights file (loading and saving).
    pub max_weights_bytes: u64,
    /// Characters of a name (weights, `save_as`, shared-memory plant).
    pub max_name_length: usize,
    /// Names of learned weights a store holds (files in the weights directory and weights
    /// published); a save under a new name past it is RESOURCE_EXHAUSTED.
    pub max_weights_names: usize,
    /// Bytes of one request message (gRPC decoding limit).
    pub max_request_bytes: usize,
    /// Bytes of one reply message (gRPC encoding limit).
    pub max_reply_bytes: usize,
    /// Concurrent HTTP/2 streams on one connection (a fleet client multiplexes many).
    pub max_streams_per_connection: u32,
    /// Open connections to the gRPC port, in their handshake or established. At the cap, a
    /// connection still in its handshake is dropped (the oldest first) to make room for a new
    /// one; with none in a handshake, the new connection is closed at once.
    pub max_connections: usize,
    /// Work of one relaxation, iterations × active neurons (the iterative solvers: recurrent,
    /// cg, multigrid): about a second of one core. A solve that would go past it ends its
    /// request with RESOURCE_EXHAUSTED.
    pub max_relax_work: u64,
    /// Learn jobs running at once on the server (0 = the cores): each keeps a thread busy for
    /// its whole run. Past it a Learn is RESOURCE_EXHAUSTED at once.
    pub max_learn_jobs: usize,
    /// Learn jobs running at once on one session.
    pub max_learn_jobs_per_session: usize,
    /// Bytes of relaxed target fields kept for the sessions of a world to share (least recently
    /// used evicted first; counted in `max_total_memory_bytes`).
    pub max_field_cache_bytes: u64,
}

impl Default for Limits {
    fn default() -> Self {
        Limits {
            max_sessions: 16_384,
            max_neurons_per_session: 1 << 22,
            max_total_memory_bytes: 4 << 30,
            max_streams_per_session: 64,
            max_field_samples: 4096,
            max_drive_steps: 1_000_000,
            max_controls: 1024,
            max_obstacles: 10_000,
            max_obstacle_checks: 1 << 30,
            max_receptive_field_neurons: 1 << 20,
            max_field_work: 1 << 28,
            max_learn_work_per_sample: 1 << 26,
            max_learn_work_per_report: 1 << 32,
            max_weights_bytes: 1 << 30,
            max_name_length: 128,
            max_weights_names: 1024,
            max_request_bytes: 16 << 20,
            max_reply_bytes: 64 << 20,
            max_streams_per_connection: 4096,
            max_connections: 1024,
            max_relax_work: 1 << 27,
            max_learn_jobs: 0,
            max_learn_jobs_per_session: 2,
            max_field_cache_bytes: 256 << 20,
        }
    }
}

/// Defaults for what requests leave at 0 or empty.
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(default, deny_unknown_fields)]
pub struct Defaults {
    /// Relaxation solver when `ControllerSpec.solver` is empty.
    pub solver: String,
    /// Drive step budget when `DriveRequest.max_steps` is 0.
    pub drive_max_steps: u32,
    /// Drive steps without progress before a drive counts as stalled (ABORTED).
    pub stall_window: usize,
    /// Relative residual of every relaxation.
    pub relax_tolerance: f64,
    /// Iteration budget of every relaxation.
    pub relax_max_iterations: usize,
}

impl Default for Defaults {
    fn default() -> Self {
        Defaults {
            solver: "auto".into(),
            drive_max_steps: 20_000,
            stall_window: 400,
            relax_tolerance: 1e-8,
            relax_max_iterations: 100_000,
        }
    }
}

/// The default bound on a control's norm sent to a shared-memory plant
/// (`runtime.shm_max_control_norm`): far above the babbling amplitudes and the speeds the
/// documented runs command.
pub const DEFAULT_SHM_MAX_CONTROL_NORM: f64 = 1000.0;

/// Runtime knobs.
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(default, deny_unknown_fields)]
pub struct Runtime {
    /// Capacity of every bounded channel between layers and towards a stream.
    pub channel_capacity: usize,
    /// Sessions with no stream and no request for this long are closed (0 = never).
    pub idle_timeout_secs: u64,
    /// A shared-memory plant that publishes nothing (not even a heartbeat) for this long ends its
    /// stream with UNAVAILABLE.
    pub shm_fault_timeout_ms: u64,
    /// After this long without a state the bridge asks iceoryx2 whether the plant's process is
    /// alive (a killed plant is noticed within about this interval).
    pub shm_liveness_ms: u64,
    /// How long attaching waits for a plant's first state.
    pub shm_attach_timeout_ms: u64,
    /// Largest norm of a control sent to a shared-memory plant: a longer one is scaled down to
    /// it and counted (never refused).
    pub shm_max_control_norm: f64,
    /// After a shutdown signal, how long streams get to end before the server stops anyway.
    pub shutdown_grace_ms: u64,
    /// Threads for request checks, world builds, solver set-ups and fields, at once (0 = the
    /// cores).
    pub compute_threads: usize,
    /// Requests waiting for a compute thread; past it a request is RESOURCE_EXHAUSTED at once.
    pub compute_queue: usize,
    /// Threads that run every session's layer actors (0 = the cores): the sessions share them,
    /// so OS threads do not grow with the sessions.
    pub layer_threads: usize,
}

impl Default for Runtime {
    fn default() -> Self {
        Runtime {
            channel_capacity: 8,
            idle_timeout_secs: 600,
            shm_fault_timeout_ms: 500,
            shm_liveness_ms: 50,
            shm_attach_timeout_ms: 3000,
            shm_max_control_norm: DEFAULT_SHM_MAX_CONTROL_NORM,
            shutdown_grace_ms: 5000,
            compute_threads: 0,
            compute_queue: 64,
            layer_threads: 0,
        }
    }
}

/// `n`, or the machine's cores when `n` is 0 (the settings whose default is "the cores").
pub fn or_cores(n: usize) -> usize {
    if n > 0 {
        n
    } else {
        std::thread::available_parallelism().map_or(2, |c| c.get())
    }
}

/// The whole configuration.
#[derive(Debug, Clone, PartialEq, Default, Deserialize, Serialize)]
#[serde(default, deny_unknown_fields)]
pub struct ServiceConfig {
    /// Resource limits.
    pub limits: Limits,
    /// Request defaults.
    pub defaults: Defaults,
    /// Runtime knobs.
    pub runtime: Runtime,
    /// Logs, trace file, metrics, dashboard (all exporters off by default).
    pub telemetry: crate::telemetry::TelemetryConfig,
    /// TLS and the bearer token.
    pub security: Security,
}

/// The `[security]` table: TLS and the bearer token (all unset by default).
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(default, deny_unknown_fields)]
pub struct Security {
    /// PEM certificate chain of the server (TLS, with `tls_key`).
    pub tls_cert: Option<std::path::PathBuf>,
    /// PEM private key of the server.
    pub tls_key: Option<std::path::PathBuf>,
    /// PEM certificate of the CA that signs client certificates (mutual TLS).
    pub tls_client_ca: Option<std::path::PathBuf>,
    /// A file holding the one bearer token (its content, surrounding whitespace trimmed).
    pub auth_token_file: Option<std::path::PathBuf>,
    /// How long a new connection may take to finish its TLS handshake (without TLS: to send its
    /// first bytes) before it is closed.
    pub handshake_timeout_ms: u64,
}

impl Default for Security {
    fn default() -> Self {
        Security {
            tls_cert: None,
            tls_key: None,
            tls_client_ca: None,
            auth_token_file: None,
            handshake_timeout_ms: 10_000,
        }
    }
}

/// Why a configuration was refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ConfigError {
    /// The file could not be read.
    #[error("{path}: {why}")]
    Io {
        /// The file.
        path: String,
        /// Why.
        why: String,
    },
    /// The TOML does not parse, or names an unknown key.
    #[error("{0}")]
    Toml(String),
    /// A value is out of range.
    #[error("{0}")]
    Invalid(String),
}

impl ServiceConfig {
    /// Parses TOML text (missing keys take their defaults; unknown keys are errors).
    pub fn from_toml(text: &str) -> Result<Self, ConfigError> {
        let cfg: ServiceConfig =
            toml::from_str(text).map_err(|e| ConfigError::Toml(e.to_string()))?;
        cfg.validate()?;
        Ok(cfg)
    }

    /// Reads a TOML file.
    pub fn from_file(path: &Path) -> Result<Self, ConfigError> {
        let io = |why: String| ConfigError::Io {
            path: path.display().to_string(),
            why,
        };
        let text = std::fs::read_to_string(path).map_err(|e| io(e.to_string()))?;
        Self::from_toml(&text).map_err(|e| io(e.to_string()))
    }

    /// Checks that the numbers make sense.
    pub fn validate(&self) -> Result<(), ConfigError> {
        self.check().map_err(ConfigError::Invalid)
    }

    fn check(&self) -> Result<(), String> {
        let sec = &self.security;
        if sec.tls_cert.is_some() != sec.tls_key.is_some() {
            return Err("security: tls_cert and tls_key go together".into());
        }
        if sec.tls_client_ca.is_some() && sec.tls_cert.is_none() {
            return Err("security: tls_client_ca needs tls_cert and tls_key".into());
        }
        if sec.handshake_timeout_ms == 0 {
            return Err("security.handshake_timeout_ms must be at least 1".into());
        }
        if self.limits.max_connections == 0 {
            return Err("limits.max_connections must be at least 1".into());
        }
        if self.runtime.channel_capacity == 0 {
            return Err("runtime.channel_capacity must be at least 1".into());
        }
        let r = &self.runtime;
        if r.shm_liveness_ms == 0 || r.shm_fault_timeout_ms < r.shm_liveness_ms {
            return Err("runtime: need 0 < shm_liveness_ms <= shm_fault_timeout_ms".into());
        }
        if !(self.defaults.relax_tolerance.is_finite() && self.defaults.relax_tolerance > 0.0) {
            return Err("defaults.relax_tolerance must be a positive number".into());
        }
        if self.defaults.relax_max_iterations == 0 || self.defaults.drive_max_steps == 0 {
            return Err(
                "defaults.relax_max_iterations and drive_max_steps must be positive".into(),
            );
        }
        crate::model::relax::SOLVER_NAMES
            .iter()
            .any(|s| *s == self.defaults.solver)
            .then_some(())
            .ok_or_else(|| {
                format!(
                    "defaults.solver {:?} is not one of {:?}",
                    self.defaults.solver,
                    crate::model::relax::SOLVER_NAMES
                )
            })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The documented example (docs/service.md) parses, and shows every key the configuration
    /// has.
    #[test]
    fn the_documented_example_shows_every_key() {
        let doc = include_str!("../../docs/service.md");
        let start = doc.find("```toml\n[limits]").expect("the example") + "```toml\n".len();
        let block = &doc[start..start + doc[start..].find("```").unwrap()];
        let parsed = ServiceConfig::from_toml(block).expect("the example parses");
        let keys = |c: &ServiceConfig| -> Vec<String> {
            let v = toml::Value::try_from(c).unwrap();
            let mut out = vec![];
            for (table, t) in v.as_table().unwrap() {
                for key in t.as_table().unwrap().keys() {
                    out.push(format!("{table}.{key}"));
                }
            }
            out
        };
        let shown = keys(&parsed);
        for key in keys(&ServiceConfig::default()) {
            assert!(shown.contains(&key), "docs/service.md does not show {key}");
        }
    }

    #[test]
    fn toml_overrides_and_rejects() {
        let c = ServiceConfig::from_toml("[limits]\nmax_sessions = 3\n").unwrap();
        assert_eq!(c.limits.max_sessions, 3);
        assert_eq!(c.defaults, Defaults::default());
        assert!(ServiceConfig::from_toml("[limits]\nbogus = 1\n").is_err());
        assert!(ServiceConfig::from_toml("[runtime]\nchannel_capacity = 0\n").is_err());
    }
}
