//! Quantiles, with one definition for the whole project (loop lateness, round trips, netem's
//! delays, the demo's and the benchmarks' figures): the nearest-rank rule, the smallest sample
//! with at least `q·n` samples at or below it. Two forms: a fixed-bin [`Histogram`] a control
//! loop can feed without allocating, and [`quantile`] over a slice of samples.

use serde::Serialize;

/// 0-based index of the `q`-quantile among `n` sorted samples (nearest rank; `n > 0`).
#[inline]
pub fn rank(n: usize, q: f64) -> usize {
    let r = (q.clamp(0.0, 1.0) * n as f64).ceil() as usize;
    r.clamp(1, n) - 1
}

/// The `q`-quantile of already sorted samples; `None` when there are none.
pub fn quantile_sorted(sorted: &[f64], q: f64) -> Option<f64> {
    (!sorted.is_empty()).then(|| sorted[rank(sorted.len(), q)])
}

/// The `q`-quantile of the finite values among `samples` (NaN and infinities are left out:
/// a recording writes NaN where a value was not measured yet).
pub fn quantile(samples: impl IntoIterator<Item = f64>, q: f64) -> Option<f64> {
    let mut v: Vec<f64> = samples.into_iter().filter(|x| x.is_finite()).collect();
    v.sort_by(f64::total_cmp);
    quantile_sorted(&v, q)
}

/// The median of the finite values among `samples`.
pub fn median(samples: impl IntoIterator<Item = f64>) -> Option<f64> {
    quantile(samples, 0.5)
}

/// Durations in 1 µs bins up to a ceiling (longer ones land in the last bin; the maximum is
/// kept exactly). Storage is allocated once, in `new`: `add_ns` never allocates.
#[derive(Debug, Clone)]
pub struct Histogram {
    bins: Vec<u64>,
    count: u64,
    max_ns: u64,
}

/// The usual figures of a [`Histogram`], in µs.
#[derive(Debug, Clone, Copy, Serialize, PartialEq)]
pub struct Quantiles {
    pub count: u64,
    pub p50_us: f64,
    pub p99_us: f64,
    pub p999_us: f64,
    pub max_us: f64,
}

impl Histogram {
    /// A histogram resolving durations up to `ceiling_us`.
    pub fn new(ceiling_us: usize) -> Histogram {
        Histogram {
            bins: vec![0; ceiling_us.max(1) + 1],
            count: 0,
            max_ns: 0,
        }
    }

    #[inline]
    pub fn add_ns(&mut self, ns: u64) {
        self.count += 1;
        self.max_ns = self.max_ns.max(ns);
        let last = self.bins.len() - 1;
        self.bins[((ns / 1000) as usize).min(last)] += 1;
    }

    pub fn count(&self) -> u64 {
        self.count
    }

    pub fn max_ns(&self) -> u64 {
        self.max_ns
    }

    /// The `q`-quantile in µs, to the bin (0 when empty).
    pub fn quantile_us(&self, q: f64) -> f64 {
        if self.count == 0 {
            return 0.0;
        }
        let target = rank(self.count as usize, q) as u64 + 1;
        let mut acc = 0;
        for (us, &n) in self.bins.iter().enumerate() {
            acc += n;
            if acc >= target {
                return us as f64;
            }
        }
        (self.bins.len() - 1) as f64
    }

    pub fn quantiles(&self) -> Quantiles {
        Quantiles {
            count: self.count,
            p50_us: self.quantile_us(0.5),
            p99_us: self.quantile_us(0.99),
            p999_us: self.quantile_us(0.999),
            max_us: self.max_ns as f64 / 1000.0,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn histogram_and_slice_quantiles_agree() {
        let mut h = Histogram::new(1000);
        let samples: Vec<f64> = (0..100).map(f64::from).collect();
        for &us in &samples {
            h.add_ns(us as u64 * 1000);
        }
        for q in [0.0, 0.01, 0.5, 0.99, 0.999, 1.0] {
            assert_eq!(
                Some(h.quantile_us(q)),
                quantile(samples.iter().copied(), q),
                "q {q}"
            );
        }
        assert_eq!(h.quantile_us(0.5), 49.0);
        assert_eq!(h.quantile_us(0.99), 98.0);
        assert_eq!(h.quantiles().max_us, 99.0);
    }

    #[test]
    fn slices_skip_what_was_not_measured() {
        assert_eq!(median([3.0, f64::NAN, 1.0, 2.0]), Some(2.0));
        assert_eq!(median([f64::NAN]), None);
        assert_eq!(quantile_sorted(&[], 0.5), None);
        assert_eq!(rank(1, 0.99), 0);
    }

    #[test]
    fn long_durations_land_in_the_last_bin_and_keep_the_maximum() {
        let mut h = Histogram::new(10);
        h.add_ns(5_000_000);
        assert_eq!(h.quantile_us(0.5), 10.0);
        assert_eq!(h.max_ns(), 5_000_000);
    }
}
