//! 95% confidence intervals of success rates: Wilson's score interval for
//! one rate (sound at 0% and 100% and for small counts, unlike the normal
//! approximation), and Newcombe's hybrid score interval for the difference
//! of two independent rates (Newcombe 1998, method 10), which the
//! benchmarks use to say whether one variant is less successful than another.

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
}
