//! `neuropilot bench tracing`: what tracing costs in the closed-loop gRPC bench
//! ([`crate::apps::bench::grpc::grpc`]), in one process, with three settings interleaved round by
//! round:
//!
//! - `none`: every layer switched off (the callsite cache says "never"; as close to no tracing
//!   as one binary gets);
//! - `exporters_off`: what `neuropilot serve` runs by default: the log layer at `info` (per-tick
//!   spans are TRACE, so disabled), no trace file;
//! - `trace_file`: as `exporters_off` plus the Chrome/Perfetto trace file recording every tick.
//!
//! The switches are per-layer filters whose callsite interest follows an atomic flag; after each
//! switch the interest cache is rebuilt, so each phase pays exactly what a process configured
//! that way pays.

use crate::apps::AppError;
use serde_json::{json, Value};
use std::path::Path;
use std::sync::atomic::{AtomicBool, Ordering};
use tracing::subscriber::Interest;
use tracing::Metadata;
use tracing_subscriber::layer::{Context, Filter, SubscriberExt};
use tracing_subscriber::util::SubscriberInitExt;
use tracing_subscriber::{EnvFilter, Layer};

static LOGS_ON: AtomicBool = AtomicBool::new(false);
static TRACE_ON: AtomicBool = AtomicBool::new(false);

/// An `EnvFilter` that can be switched off as a whole.
struct Switched {
    on: &'static AtomicBool,
    filter: EnvFilter,
}

impl<S> Filter<S> for Switched
where
    S: tracing::Subscriber + for<'a> tracing_subscriber::registry::LookupSpan<'a>,
{
    fn enabled(&self, meta: &Metadata<'_>, cx: &Context<'_, S>) -> bool {
        self.on.load(Ordering::Relaxed) && Filter::<S>::enabled(&self.filter, meta, cx)
    }

    fn callsite_enabled(&self, meta: &'static Metadata<'static>) -> Interest {
        if self.on.load(Ordering::Relaxed) {
            Filter::<S>::callsite_enabled(&self.filter, meta)
        } else {
            Interest::never()
        }
    }

    fn max_level_hint(&self) -> Option<tracing::level_filters::LevelFilter> {
        if self.on.load(Ordering::Relaxed) {
            Filter::<S>::max_level_hint(&self.filter)
        } else {
            Some(tracing::level_filters::LevelFilter::OFF)
        }
    }
}

fn set(logs: bool, trace: bool) {
    LOGS_ON.store(logs, Ordering::SeqCst);
    TRACE_ON.store(trace, Ordering::SeqCst);
    tracing::callsite::rebuild_interest_cache();
}

fn pick(v: &Value, a: &str, b: &str) -> f64 {
    v[a][b].as_f64().unwrap_or(f64::NAN)
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    if v.is_empty() {
        f64::NAN
    } else {
        v[v.len() / 2]
    }
}

/// Runs `rounds` × (none, exporters_off, trace_file) closed loops of `ticks` ticks on a
/// `cells`² world, writing the trace to `trace_file`. Installs the global subscriber, so call it
/// once per process.
pub async fn run(
    cells: u32,
    ticks: usize,
    rounds: usize,
    trace_file: &Path,
) -> Result<Value, AppError> {
    let (chrome, guard) = tracing_chrome::ChromeLayerBuilder::new()
        .writer(
            std::fs::File::create(trace_file).map_err(|source| AppError::Io {
                what: trace_file.display().to_string(),
                source,
            })?,
        )
        .trace_style(tracing_chrome::TraceStyle::Async)
        .include_args(true)
        .category_fn(Box::new(
            crate::telemetry::chrome::category::<tracing_subscriber::Registry>,
        ))
        .build();
    let logs = tracing_subscriber::fmt::layer()
        .with_writer(std::io::stderr)
        .with_filter(Switched {
            on: &LOGS_ON,
            filter: EnvFilter::new("info"),
        });
    let trace = chrome.with_filter(Switched {
        on: &TRACE_ON,
        filter: EnvFilter::new("neuropilot=trace"),
    });
    tracing_subscriber::registry()
        .with(trace)
        .with(logs)
        .try_init()
        .map_err(|e| {
            AppError::Telemetry(crate::telemetry::TelemetryError::AlreadyInstalled(
                e.to_string(),
            ))
        })?;
    let phases = [
        ("none", false, false),
        ("exporters_off", true, false),
        ("trace_file", true, true),
    ];
    let mut mean = vec![Vec::new(); 3];
    let mut p50 = vec![Vec::new(); 3];
    let mut compute = vec![Vec::new(); 3];
    let mut direct = Vec::new();
    for round in 0..rounds.max(1) {
        for (k, &(name, l, t)) in phases.iter().enumerate() {
            set(l, t);
            let r = crate::apps::bench::grpc::grpc(cells, ticks, 1).await?;
            set(false, false);
            eprintln!(
                "round {round} {name}: round trip mean {:.1} µs, p50 {:.1} µs",
                pick(&r, "grpc_round_trip", "mean_us"),
                pick(&r, "grpc_round_trip", "p50_us")
            );
            mean[k].push(pick(&r, "grpc_round_trip", "mean_us"));
            p50[k].push(pick(&r, "grpc_round_trip", "p50_us"));
            compute[k].push(pick(&r, "server_layer_compute", "mean_us"));
            direct.push(pick(&r, "direct_library_tick", "mean_us"));
        }
    }
    drop(guard); // finishes the trace file
    let m: Vec<f64> = mean.iter().cloned().map(median).collect();
    let p: Vec<f64> = p50.iter().cloned().map(median).collect();
    let c: Vec<f64> = compute.iter().cloned().map(median).collect();
    let bytes = std::fs::metadata(trace_file).map(|m| m.len()).unwrap_or(0);
    Ok(json!({
        "bench": "tracing overhead in the gRPC closed loop (rotation plant, 1 stream), phases interleaved; medians over rounds",
        "world": format!("{cells}x{cells}"),
        "ticks_per_run": ticks,
        "rounds": rounds,
        "round_trip_mean_us": {"none": m[0], "exporters_off": m[1], "trace_file": m[2]},
        "round_trip_p50_us": {"none": p[0], "exporters_off": p[1], "trace_file": p[2]},
        "server_layer_compute_mean_us": {"none": c[0], "exporters_off": c[1], "trace_file": c[2]},
        "direct_library_tick_mean_us": median(direct),
        "exporters_off_cost_mean": m[1] / m[0] - 1.0,
        "exporters_off_cost_p50": p[1] / p[0] - 1.0,
        "trace_file_ratio_mean": m[2] / m[1],
        "trace_file_ratio_p50": p[2] / p[1],
        "trace_file_bytes": bytes,
    }))
}
