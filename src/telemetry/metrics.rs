//! `--metrics ADDR`: Prometheus text at `/metrics` (metrics facade + metrics-exporter-prometheus).
//!
//! | metric | type | labels | meaning |
//! |---|---|---|---|
//! | `neuropilot_layer_seconds` | histogram | `layer` = discretizing, interneuron, control | compute time of one layer for one tick |
//! | `neuropilot_tick_seconds` | histogram | | one tick through the whole pipeline, queues included (server side, no network) |
//! | `neuropilot_ticks_total` | counter | | ticks answered (StreamControl and Drive) |
//! | `neuropilot_solver_iterations` | histogram | `solver` | relaxation iterations of one tick |
//! | `neuropilot_active_sessions` | gauge | | sessions open now |
//! | `neuropilot_errors_total` | counter | `code` (gRPC code, e.g. `INVALID_ARGUMENT`) | requests answered with an error status |
//! | `neuropilot_shm_round_trip_seconds` | histogram | | shared-memory bridge round trip (recorded by the bridge once it exists) |
//!
//! Recording is a no-op (one relaxed atomic load) until [`install`] has run.

use metrics_exporter_prometheus::{Matcher, PrometheusBuilder, PrometheusHandle};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::OnceLock;

static HANDLE: OnceLock<Result<PrometheusHandle, String>> = OnceLock::new();
static ENABLED: AtomicBool = AtomicBool::new(false);

/// Latency buckets (seconds): 1 µs to 10 s, roughly ×2.5 apart.
pub const LATENCY_BUCKETS: [f64; 22] = [
    1e-6, 2.5e-6, 5e-6, 1e-5, 2.5e-5, 5e-5, 1e-4, 2.5e-4, 5e-4, 1e-3, 2.5e-3, 5e-3, 1e-2, 2.5e-2,
    5e-2, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0,
];
/// Iteration buckets.
pub const ITERATION_BUCKETS: [f64; 16] = [
    0.0, 1.0, 2.0, 5.0, 10.0, 20.0, 50.0, 100.0, 200.0, 500.0, 1e3, 2e3, 5e3, 1e4, 1e5, 1e6,
];

/// Installs the process-wide Prometheus recorder (once; later calls return the same handle).
/// Fails when another `metrics` recorder was installed first.
pub fn install() -> Result<PrometheusHandle, super::TelemetryError> {
    HANDLE
        .get_or_init(|| {
            let recorder = PrometheusBuilder::new()
                .set_buckets_for_metric(Matcher::Suffix("_seconds".into()), &LATENCY_BUCKETS)
                .and_then(|b| {
                    b.set_buckets_for_metric(
                        Matcher::Full("neuropilot_solver_iterations".into()),
                        &ITERATION_BUCKETS,
                    )
                })
                .map_err(|e| e.to_string())?
                .build_recorder();
            let handle = recorder.handle();
            metrics::set_global_recorder(recorder).map_err(|e| e.to_string())?;
            describe();
            ENABLED.store(true, Ordering::Release);
            Ok(handle)
        })
        .clone()
        .map_err(super::TelemetryError::AlreadyInstalled)
}

/// True once [`install`] succeeded.
pub fn enabled() -> bool {
    ENABLED.load(Ordering::Relaxed)
}

fn describe() {
    use metrics::{describe_counter, describe_gauge, describe_histogram, Unit};
    describe_histogram!(
        "neuropilot_layer_seconds",
        Unit::Seconds,
        "Compute time of one layer (discretizing, interneuron, control) for one tick"
    );
    describe_histogram!(
        "neuropilot_tick_seconds",
        Unit::Seconds,
        "One tick through the layer pipeline including queueing, server side"
    );
    describe_counter!("neuropilot_ticks_total", "Ticks answered");
    describe_histogram!(
        "neuropilot_solver_iterations",
        "Relaxation iterations of one tick, by solver"
    );
    describe_gauge!("neuropilot_active_sessions", "Sessions open now");
    describe_counter!(
        "neuropilot_errors_total",
        "Requests answered with an error status, by gRPC code"
    );
    describe_histogram!(
        "neuropilot_shm_round_trip_seconds",
        Unit::Seconds,
        "Shared-memory bridge round trip"
    );
    metrics::gauge!("neuropilot_active_sessions").set(0.0);
}

/// Records one answered tick.
pub fn record_tick(
    timings_ns: &[u64; 3],
    pipeline_ns: u64,
    solver: &'static str,
    iterations: usize,
) {
    if !enabled() {
        return;
    }
    metrics::histogram!("neuropilot_layer_seconds", "layer" => "discretizing")
        .record(timings_ns[0] as f64 * 1e-9);
    metrics::histogram!("neuropilot_layer_seconds", "layer" => "interneuron")
        .record(timings_ns[1] as f64 * 1e-9);
    metrics::histogram!("neuropilot_layer_seconds", "layer" => "control")
        .record(timings_ns[2] as f64 * 1e-9);
    metrics::histogram!("neuropilot_tick_seconds").record(pipeline_ns as f64 * 1e-9);
    metrics::histogram!("neuropilot_solver_iterations", "solver" => solver)
        .record(iterations as f64);
    metrics::counter!("neuropilot_ticks_total").increment(1);
}

/// Records the number of open sessions.
pub fn set_sessions(n: usize) {
    if enabled() {
        metrics::gauge!("neuropilot_active_sessions").set(n as f64);
    }
}

/// Records a request answered with an error status.
pub fn record_error(code: tonic::Code) {
    if enabled() {
        metrics::counter!("neuropilot_errors_total", "code" => code_name(code)).increment(1);
    }
}

/// Records one shared-memory round trip (for the bridge).
pub fn record_shm_round_trip(seconds: f64) {
    if enabled() {
        metrics::histogram!("neuropilot_shm_round_trip_seconds").record(seconds);
    }
}

/// The canonical upper-case name of a gRPC code.
pub fn code_name(code: tonic::Code) -> &'static str {
    use tonic::Code::*;
    match code {
        Ok => "OK",
        Cancelled => "CANCELLED",
        Unknown => "UNKNOWN",
        InvalidArgument => "INVALID_ARGUMENT",
        DeadlineExceeded => "DEADLINE_EXCEEDED",
        NotFound => "NOT_FOUND",
        AlreadyExists => "ALREADY_EXISTS",
        PermissionDenied => "PERMISSION_DENIED",
        ResourceExhausted => "RESOURCE_EXHAUSTED",
        FailedPrecondition => "FAILED_PRECONDITION",
        Aborted => "ABORTED",
        OutOfRange => "OUT_OF_RANGE",
        Unimplemented => "UNIMPLEMENTED",
        Internal => "INTERNAL",
        Unavailable => "UNAVAILABLE",
        DataLoss => "DATA_LOSS",
        Unauthenticated => "UNAUTHENTICATED",
    }
}
