//! Latency summaries for the bench and the plant's report.

use serde::Serialize;

/// Order statistics of a set of durations, in microseconds.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Default)]
pub struct LatencyStats {
    /// Number of samples.
    pub count: usize,
    /// Median.
    pub p50_us: f64,
    /// 90th percentile.
    pub p90_us: f64,
    /// 99th percentile.
    pub p99_us: f64,
    /// Mean.
    pub mean_us: f64,
    /// Smallest.
    pub min_us: f64,
    /// Largest.
    pub max_us: f64,
}

impl LatencyStats {
    /// Summarises samples given in nanoseconds (empty → all zero).
    pub fn from_ns(samples: &[u64]) -> Self {
        if samples.is_empty() {
            return LatencyStats::default();
        }
        let mut s = samples.to_vec();
        s.sort_unstable();
        let q = |p: f64| {
            let i = ((s.len() - 1) as f64 * p).round() as usize;
            s[i] as f64 / 1e3
        };
        LatencyStats {
            count: s.len(),
            p50_us: q(0.5),
            p90_us: q(0.9),
            p99_us: q(0.99),
            mean_us: s.iter().map(|&x| x as f64).sum::<f64>() / s.len() as f64 / 1e3,
            min_us: s[0] as f64 / 1e3,
            max_us: s[s.len() - 1] as f64 / 1e3,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quantiles() {
        let v: Vec<u64> = (1..=100).map(|i| i * 1000).collect();
        let s = LatencyStats::from_ns(&v);
        assert_eq!(s.count, 100);
        assert!((s.p50_us - 51.0).abs() < 1.01);
        assert!((s.p99_us - 99.0).abs() < 1.01);
        assert_eq!(s.max_us, 100.0);
        assert_eq!(LatencyStats::from_ns(&[]).count, 0);
    }
}
