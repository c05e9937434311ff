//! The experiments of Sec. 4 (placeholder until written).
