//! Summary statistics of one metric over the eval states.

use serde::{Deserialize, Serialize};

/// Mean, median, 90th percentile and range of a sample.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Stats {
    /// Number of values summarised.
    pub n: usize,
    pub mean: f64,
    pub median: f64,
    /// 90th percentile (linear interpolation between order statistics).
    pub p90: f64,
    pub min: f64,
    pub max: f64,
}

impl Stats {
    /// The statistics of the finite values of `xs`; `None` when there are none.
    pub fn of(xs: &[f64]) -> Option<Stats> {
        let mut v: Vec<f64> = xs.iter().copied().filter(|x| x.is_finite()).collect();
        if v.is_empty() {
            return None;
        }
        v.sort_by(f64::total_cmp);
        Some(Stats {
            n: v.len(),
            mean: v.iter().sum::<f64>() / v.len() as f64,
            median: percentile_sorted(&v, 0.5),
            p90: percentile_sorted(&v, 0.9),
            min: v[0],
            max: v[v.len() - 1],
        })
    }
}

/// The `p`-quantile (p ∈ [0, 1]) of ascending `sorted` values, interpolated linearly between
/// the order statistics at rank p·(n − 1) (Hyndman & Fan 1996, type 7; numpy's default).
pub fn percentile_sorted(sorted: &[f64], p: f64) -> f64 {
    match sorted.len() {
        0 => f64::NAN,
        1 => sorted[0],
        n => {
            let rank = p.clamp(0.0, 1.0) * (n - 1) as f64;
            let lo = rank.floor() as usize;
            let hi = (lo + 1).min(n - 1);
            let frac = rank - lo as f64;
            sorted[lo] + frac * (sorted[hi] - sorted[lo])
        }
    }
}

/// Fraction of `true` in `flags` (`None` when empty).
pub fn fraction(flags: impl IntoIterator<Item = bool>) -> Option<f64> {
    let (mut yes, mut n) = (0usize, 0usize);
    for f in flags {
        n += 1;
        yes += f as usize;
    }
    (n > 0).then(|| yes as f64 / n as f64)
}

/// Trailing moving average over `window` values (shorter at the start).
pub fn moving_average(xs: &[f64], window: usize) -> Vec<f64> {
    let w = window.max(1);
    let mut out = Vec::with_capacity(xs.len());
    let mut sum = 0.0;
    for i in 0..xs.len() {
        sum += xs[i];
        if i >= w {
            sum -= xs[i - w];
        }
        out.push(sum / (i + 1).min(w) as f64);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn statistics_match_hand_computation() {
        // Sorted: 1 2 3 4 10. Mean 4, median 3, p90 at rank 3.6: 4 + 0.6·(10 − 4) = 7.6.
        let s = Stats::of(&[4.0, 1.0, 10.0, 3.0, 2.0]).unwrap();
        assert_eq!(s.n, 5);
        assert!((s.mean - 4.0).abs() < 1e-12);
        assert!((s.median - 3.0).abs() < 1e-12);
        assert!((s.p90 - 7.6).abs() < 1e-12);
        assert_eq!((s.min, s.max), (1.0, 10.0));
        // Even count: median is the midpoint of the two middle values.
        let s = Stats::of(&[1.0, 2.0, 3.0, 4.0]).unwrap();
        assert!((s.median - 2.5).abs() < 1e-12);
        // p90 at rank 2.7: 3 + 0.7 = 3.7.
        assert!((s.p90 - 3.7).abs() < 1e-12);
    }

    #[test]
    fn non_finite_values_are_left_out_and_empty_is_none() {
        assert_eq!(Stats::of(&[]), None);
        assert_eq!(Stats::of(&[f64::NAN]), None);
        let s = Stats::of(&[2.0, f64::INFINITY, 4.0]).unwrap();
        assert_eq!(s.n, 2);
        assert!((s.mean - 3.0).abs() < 1e-12);
    }

    #[test]
    fn fraction_and_moving_average() {
        assert_eq!(fraction([true, false, true, true]), Some(0.75));
        assert_eq!(fraction(Vec::<bool>::new()), None);
        let m = moving_average(&[1.0, 3.0, 5.0, 7.0], 2);
        assert_eq!(m, vec![1.0, 2.0, 4.0, 6.0]);
    }
}
