//! Success-rate statistics shared by the expert, evaluation and benchmarks.

use serde::Serialize;

/// A success rate with its 95% Wilson score interval.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct SuccessRate {
    /// Successful episodes.
    pub successes: usize,
    /// Episodes run.
    pub episodes: usize,
    /// `successes / episodes` (0 when no episode ran).
    pub rate: f64,
    /// Lower bound of the 95% Wilson interval.
    pub ci_low: f64,
    /// Upper bound of the 95% Wilson interval.
    pub ci_high: f64,
}

impl SuccessRate {
    /// The rate and its Wilson interval for `successes` out of `episodes`.
    pub fn new(successes: usize, episodes: usize) -> Self {
        let (ci_low, ci_high) = wilson_interval(successes, episodes, 1.959_964);
        SuccessRate {
            successes,
            episodes,
            rate: if episodes == 0 {
                0.0
            } else {
                successes as f64 / episodes as f64
            },
            ci_low,
            ci_high,
        }
    }
}

impl std::fmt::Display for SuccessRate {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{:.1}% ({}/{}, 95% CI {:.1}-{:.1}%)",
            100.0 * self.rate,
            self.successes,
            self.episodes,
            100.0 * self.ci_low,
            100.0 * self.ci_high
        )
    }
}

/// Wilson score interval of a binomial proportion at `z` standard deviations.
pub fn wilson_interval(successes: usize, n: usize, z: f64) -> (f64, f64) {
    if n == 0 {
        return (0.0, 1.0);
    }
    let n = n as f64;
    let p = successes as f64 / n;
    let z2 = z * z;
    let centre = (p + z2 / (2.0 * n)) / (1.0 + z2 / n);
    let half = z * (p * (1.0 - p) / n + z2 / (4.0 * n * n)).sqrt() / (1.0 + z2 / n);
    ((centre - half).max(0.0), (centre + half).min(1.0))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wilson_matches_a_textbook_value() {
        // 27 of 30: the interval is about 74.4%..96.5%.
        let (lo, hi) = wilson_interval(27, 30, 1.959_964);
        assert!((lo - 0.7438).abs() < 1e-3, "{lo}");
        assert!((hi - 0.9654).abs() < 1e-3, "{hi}");
    }

    #[test]
    fn wilson_stays_inside_zero_one() {
        assert_eq!(wilson_interval(0, 10, 1.96).0, 0.0);
        assert_eq!(wilson_interval(10, 10, 1.96).1, 1.0);
        assert_eq!(wilson_interval(0, 0, 1.96), (0.0, 1.0));
    }
}
