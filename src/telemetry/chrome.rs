//! `--trace-file FILE`: a Chrome trace-event JSON file (tracing-chrome) that opens in
//! <https://ui.perfetto.dev> or `chrome://tracing`.
//!
//! Spans are written in tracing-chrome's *async* style: a slice's track is the id of its root
//! span, and every tick's spans descend from their session's `session` span, so each session
//! gets its own track with `grpc` → `discretizing` / `interneuron` / `control` nested on it.
//! All categories are `neuropilot` so that Perfetto keeps one track per session. Span fields
//! (session, seq, solver, iterations, residual, blob, ...) are the slices' args.

use super::TelemetryError;
use std::fs::File;
use std::path::Path;
use tracing_chrome::{ChromeLayerBuilder, EventOrSpan, FlushGuard, TraceStyle};
use tracing_subscriber::{EnvFilter, Layer, Registry};

/// Finishes the trace file when dropped.
pub struct ChromeGuard {
    inner: FlushGuard,
}

impl ChromeGuard {
    /// Flushes what was written so far (the JSON array stays open until the guard drops).
    pub fn flush(&self) {
        self.inner.flush();
    }

    /// Closes the current file (a complete JSON array) and continues in `path`.
    pub fn restart(&self, path: &Path) -> Result<(), TelemetryError> {
        let file = create(path)?;
        self.inner.start_new(Some(Box::new(file)));
        Ok(())
    }
}

fn create(path: &Path) -> Result<File, TelemetryError> {
    File::create(path).map_err(|source| TelemetryError::TraceFile {
        path: path.to_path_buf(),
        source,
    })
}

/// The trace-file layer writing to `path`, recording what `filter` (an `EnvFilter` directive)
/// lets through.
#[allow(clippy::type_complexity)]
pub fn layer(
    path: &Path,
    filter: &str,
) -> Result<(Box<dyn Layer<Registry> + Send + Sync>, ChromeGuard), TelemetryError> {
    let filter = EnvFilter::try_new(filter).map_err(|e| TelemetryError::Filter(e.to_string()))?;
    let file = create(path)?;
    let (layer, guard) = ChromeLayerBuilder::new()
        .writer(file)
        .trace_style(TraceStyle::Async)
        .include_args(true)
        .category_fn(Box::new(category::<Registry>))
        .build();
    Ok((
        layer.with_filter(filter).boxed(),
        ChromeGuard { inner: guard },
    ))
}

/// One category for every slice, so that Perfetto keeps a session's slices on one track.
pub fn category<S>(_: &EventOrSpan<'_, '_, S>) -> String
where
    S: tracing::Subscriber + for<'a> tracing_subscriber::registry::LookupSpan<'a> + Send + Sync,
{
    "neuropilot".to_string()
}
