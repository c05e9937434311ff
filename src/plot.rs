//! PNG plotting helpers (placeholder until the reproduce module lands).
