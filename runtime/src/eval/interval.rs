//! 95% confidence intervals of success rates: Wilson's score interval for
//! one rate (sound at 0% and 100% and for small counts, unlike the normal
//! approximation), and Newcombe's hybrid score interval for the difference
//! of two independent rates (Newcombe 1998, method 10), which the
//! benchmarks use to say whether one variant is less successful than another;
//! and a paired percentile bootstrap for statistics of paired episodes (the
//! speedup of a variant over its twin on the same reset seeds).
use rand::{Rng, SeedableRng};

/// The two-sided 95% normal quantile.
pub const Z95: f64 = 1.959_963_984_540_054;

/// Wilson's 95% score interval of `successes` out of `n` (`[0, 1]` for `n = 0`).
pub fn wilson(successes: usize, n: usize) -> [f64; 2] {
    if n == 0 {
        return [0.0, 1.0];
    }
    let n = n as f64;
    let p = successes.min(n as usize) as f64 / n;
    let z2 = Z95 * Z95;
    let denom = 1.0 + z2 / n;
    let centre = (p + z2 / (2.0 * n)) / denom;
    let half = Z95 * (p * (1.0 - p) / n + z2 / (4.0 * n * n)).sqrt() / denom;
    let s = successes.min(n as usize);
    // Exact at the ends (the formula leaves rounding dust there).
    let lo = if s == 0 {
        0.0
    } else {
        (centre - half).max(0.0)
    };
    let hi = if s == n as usize {
        1.0
    } else {
        (centre + half).min(1.0)
    };
    [lo, hi]
}

/// Newcombe's 95% interval of `s1/n1 − s2/n2` from the two Wilson intervals.
pub fn difference(s1: usize, n1: usize, s2: usize, n2: usize) -> [f64; 2] {
    let rate = |s: usize, n: usize| if n == 0 { 0.0 } else { s as f64 / n as f64 };
    let (p1, p2) = (rate(s1, n1), rate(s2, n2));
    let ([l1, u1], [l2, u2]) = (wilson(s1, n1), wilson(s2, n2));
    let d = p1 - p2;
    [
        d - ((p1 - l1).powi(2) + (u2 - p2).powi(2)).sqrt(),
        d + ((u1 - p1).powi(2) + (p2 - l2).powi(2)).sqrt(),
    ]
}

/// Resamples of [`paired_bootstrap`] in the benchmarks.
pub const BOOTSTRAP_RESAMPLES: usize = 2000;

/// Paired percentile-bootstrap 95% interval of `stat` over `n` paired units
/// (episodes on the same reset seed in both arms): `stat` gets the unit
/// indices of one resample (drawn with replacement, `n` of them). Fixed
/// `seed`, so a report is reproducible; `[NaN, NaN]` for `n = 0`.
pub fn paired_bootstrap(
    n: usize,
    resamples: usize,
    seed: u64,
    stat: impl Fn(&[usize]) -> f64,
) -> [f64; 2] {
    if n == 0 || resamples == 0 {
        return [f64::NAN; 2];
    }
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let mut idx = vec![0usize; n];
    let mut stats: Vec<f64> = (0..resamples)
        .map(|_| {
            idx.iter_mut().for_each(|i| *i = rng.random_range(0..n));
            stat(&idx)
        })
        .filter(|s| s.is_finite())
        .collect();
    if stats.is_empty() {
        return [f64::NAN; 2];
    }
    stats.sort_by(f64::total_cmp);
    let at = |q: f64| stats[((q * (stats.len() - 1) as f64).round() as usize).min(stats.len() - 1)];
    [at(0.025), at(0.975)]
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: [f64; 2], b: [f64; 2]) -> bool {
        (a[0] - b[0]).abs() < 5e-4 && (a[1] - b[1]).abs() < 5e-4
    }

    #[test]
    fn wilson_matches_the_published_values() {
        // Newcombe (1998), table I: 81/263 → 0.2553..0.3662; 15/148 → 0.0624..0.1605.
        assert!(
            close(wilson(81, 263), [0.2553, 0.3662]),
            "{:?}",
            wilson(81, 263)
        );
        assert!(
            close(wilson(15, 148), [0.0624, 0.1605]),
            "{:?}",
            wilson(15, 148)
        );
        // The extremes stay inside [0, 1] and are not degenerate.
        let [lo, hi] = wilson(50, 50);
        assert!(hi == 1.0 && (lo - 0.9287).abs() < 5e-4, "{lo}");
        assert_eq!(wilson(0, 0), [0.0, 1.0]);
        assert_eq!(wilson(0, 50)[0], 0.0, "no rounding dust below the rate");
    }

    #[test]
    fn newcombe_difference_matches_the_published_example() {
        // Newcombe (1998), table II, example (a): 56/70 − 48/80 → 0.0524..0.3339.
        assert!(close(difference(56, 70, 48, 80), [0.0524, 0.3339]));
        // Equal rates: the interval holds 0 on both sides.
        let [lo, hi] = difference(45, 50, 45, 50);
        assert!(lo < 0.0 && hi > 0.0);
    }

    #[test]
    fn the_paired_bootstrap_covers_a_known_ratio_and_narrows_with_more_units() {
        // Twin times 2.0 ± noise, variant 1.0 ± noise, paired: ratio of sums ≈ 2.
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        let make = |n: usize, rng: &mut rand_chacha::ChaCha8Rng| -> Vec<(f64, f64)> {
            (0..n)
                .map(|_| {
                    (
                        2.0 + rng.random_range(-0.5..0.5),
                        1.0 + rng.random_range(-0.5..0.5),
                    )
                })
                .collect()
        };
        let ratio = |pairs: &[(f64, f64)], idx: &[usize]| {
            idx.iter().map(|&i| pairs[i].0).sum::<f64>()
                / idx.iter().map(|&i| pairs[i].1).sum::<f64>()
        };
        let small = make(10, &mut rng);
        let big = make(1000, &mut rng);
        let [lo, hi] = paired_bootstrap(small.len(), BOOTSTRAP_RESAMPLES, 0, |i| ratio(&small, i));
        let [blo, bhi] = paired_bootstrap(big.len(), BOOTSTRAP_RESAMPLES, 0, |i| ratio(&big, i));
        assert!(lo < 2.0 && 2.0 < hi, "[{lo}, {hi}]");
        assert!(
            blo < 2.0 && 2.0 < bhi && bhi - blo < (hi - lo) / 3.0,
            "[{blo}, {bhi}]"
        );
        // Equal arms: the interval holds 1, so "faster" cannot be claimed.
        let same: Vec<(f64, f64)> = big
            .iter()
            .map(|p| (p.1, p.1 + rng.random_range(-0.3..0.3)))
            .collect();
        let [slo, shi] = paired_bootstrap(same.len(), BOOTSTRAP_RESAMPLES, 0, |i| ratio(&same, i));
        assert!(slo < 1.0 && shi > 1.0, "[{slo}, {shi}]");
        assert!(paired_bootstrap(0, 10, 0, |_| 1.0)[0].is_nan());
    }
}
