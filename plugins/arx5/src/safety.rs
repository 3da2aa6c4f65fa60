//! Client-side safety checks, applied before anything is sent (the sidecar
//! applies its own, independently).
use vadf_api::{Result, VadfError};

/// Converts an action to f64, refusing NaN and infinity with the index named.
pub fn finite_action(action: &[f32], expected_len: usize) -> Result<Vec<f64>> {
    if action.len() != expected_len {
        return Err(VadfError::shape(
            "arx5 action",
            format!("{expected_len} values"),
            format!("{} values", action.len()),
        ));
    }
    action
        .iter()
        .enumerate()
        .map(|(i, &x)| {
            if x.is_finite() {
                Ok(x as f64)
            } else {
                Err(VadfError::invalid(
                    "arx5 action",
                    format!(
                        "action[{i}] is {x}; NaN and infinity are refused and nothing was sent to the arm"
                    ),
                ))
            }
        })
        .collect()
}

/// Box limits and a per-step jump cap for one vector-valued command.
#[derive(Debug, Clone, PartialEq)]
pub struct StepLimits {
    /// Lower bound per element.
    pub low: Vec<f64>,
    /// Upper bound per element.
    pub high: Vec<f64>,
    /// Largest change per command, per element.
    pub max_step: Vec<f64>,
}

/// What [`StepLimits::apply`] changed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Clipped {
    /// Some element was outside `[low, high]`.
    pub limit: bool,
    /// Some element jumped more than `max_step` from the previous target.
    pub step: bool,
}

impl StepLimits {
    /// Clips `target` into the box, then caps its change from `previous`
    /// (itself inside the box, so the result stays inside).
    pub fn apply(&self, target: &[f64], previous: &[f64]) -> (Vec<f64>, Clipped) {
        let mut c = Clipped::default();
        let out = target
            .iter()
            .zip(previous)
            .enumerate()
            .map(|(i, (&t, &p))| {
                let lim = t.clamp(self.low[i], self.high[i]);
                if lim != t {
                    c.limit = true;
                }
                let p = p.clamp(self.low[i], self.high[i]);
                let capped = lim.clamp(p - self.max_step[i], p + self.max_step[i]);
                if capped != lim {
                    c.step = true;
                }
                capped
            })
            .collect();
        (out, c)
    }
}

/// Wraps an angle to `[-π, π)`.
pub fn wrap_angle(a: f64) -> f64 {
    (a + std::f64::consts::PI).rem_euclid(2.0 * std::f64::consts::PI) - std::f64::consts::PI
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nan_and_inf_are_refused_with_the_index() {
        let e = finite_action(&[0.0, f32::NAN, 0.0], 3)
            .unwrap_err()
            .to_string();
        assert!(e.contains("action[1] is NaN"), "{e}");
        let e = finite_action(&[0.0, 0.0, f32::INFINITY], 3)
            .unwrap_err()
            .to_string();
        assert!(e.contains("action[2] is inf"), "{e}");
        let e = finite_action(&[0.0; 2], 3).unwrap_err().to_string();
        assert!(e.contains("expected 3 values, found 2 values"), "{e}");
        assert_eq!(finite_action(&[1.5, -2.0], 2).unwrap(), vec![1.5, -2.0]);
    }

    #[test]
    fn limits_then_step_cap() {
        let l = StepLimits {
            low: vec![-1.0, -1.0],
            high: vec![1.0, 1.0],
            max_step: vec![0.1, 0.5],
        };
        let (v, c) = l.apply(&[5.0, 0.2], &[0.95, 0.0]);
        assert_eq!(v, vec![1.0, 0.2]);
        assert_eq!(
            c,
            Clipped {
                limit: true,
                step: false
            }
        );
        let (v, c) = l.apply(&[-0.5, 0.9], &[0.0, 0.0]);
        assert!(
            (v[0] + 0.1).abs() < 1e-12 && (v[1] - 0.5).abs() < 1e-12,
            "{v:?}"
        );
        assert_eq!(
            c,
            Clipped {
                limit: false,
                step: true
            }
        );
        let (v, c) = l.apply(&[0.05, -0.3], &[0.0, 0.0]);
        assert_eq!(v, vec![0.05, -0.3]);
        assert_eq!(c, Clipped::default());
    }

    #[test]
    fn angles_wrap() {
        assert!((wrap_angle(3.0 * std::f64::consts::PI) + std::f64::consts::PI).abs() < 1e-12);
        assert!((wrap_angle(0.5) - 0.5).abs() < 1e-12);
        assert!((wrap_angle(-0.5 - 2.0 * std::f64::consts::PI) + 0.5).abs() < 1e-12);
    }
}
