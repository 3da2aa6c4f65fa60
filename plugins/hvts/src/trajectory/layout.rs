//! Feature extraction: which state dims and signals make a feature vector
//! ([`Layout`]), resolved from the params on the demos, and the per-step
//! feature rows of a state sequence.
use serde::{Deserialize, Serialize};
use vadf_api::DemoTrace;

use super::feature::Feature;
use super::params::{check_params, TrajectoryParams};
use crate::error::HvtsError;

/// A resolved signal: [`Feature`] with keypoints turned into state indices.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Signal {
    /// The gripper value (state dim [`Layout::gripper_dim`]).
    Gripper,
    /// Log speed of the position dims.
    Speed,
    /// Signed velocity of each position dim.
    Velocity,
    /// Turning angle of the velocity direction.
    Curvature,
    /// `ln(|s[a] - s[b]| + floor)`.
    Dist {
        /// State indices of the first point.
        a: Vec<usize>,
        /// State indices of the second point (same length).
        b: Vec<usize>,
        /// Added before the log, in state units.
        floor: f32,
    },
    /// The raw value of one state dim.
    State(usize),
    /// Log speed of the point at these state indices.
    SpeedOf(Vec<usize>),
}

impl Signal {
    /// Whether the signal is a function of the current state alone (online:
    /// the newest step is used, not the mean of the recent window).
    pub fn is_instant(&self) -> bool {
        matches!(self, Signal::Dist { .. } | Signal::State(_))
    }
}

/// Which state dims and signals make a feature vector.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Layout {
    /// Gripper state index.
    pub gripper_dim: Option<usize>,
    /// Position state indices.
    pub position_dims: Vec<usize>,
    /// Signals in column order.
    pub signals: Vec<Signal>,
    /// Velocity smoothing window.
    pub smooth: usize,
}

impl Layout {
    /// Number of columns signal `s` takes.
    pub(super) fn width(&self, s: &Signal) -> usize {
        match s {
            Signal::Velocity => self.position_dims.len(),
            Signal::Gripper => usize::from(self.gripper_dim.is_some()),
            _ => 1,
        }
    }

    /// Number of feature columns.
    pub fn n_cols(&self) -> usize {
        self.signals.iter().map(|s| self.width(s)).sum()
    }

    /// The signal of every column.
    pub fn column_signals(&self) -> Vec<&Signal> {
        self.signals
            .iter()
            .flat_map(|s| std::iter::repeat_n(s, self.width(s)))
            .collect()
    }

    /// Largest state index the layout reads.
    pub fn max_dim(&self) -> Option<usize> {
        let mut dims: Vec<usize> = self.position_dims.clone();
        dims.extend(self.gripper_dim);
        for s in &self.signals {
            match s {
                Signal::Dist { a, b, .. } => dims.extend(a.iter().chain(b)),
                Signal::State(i) => dims.push(*i),
                Signal::SpeedOf(a) => dims.extend(a),
                _ => {}
            }
        }
        dims.into_iter().max()
    }

    /// Per-step feature rows of a state sequence.
    pub fn features_of(&self, states: &[Vec<f32>]) -> Vec<Vec<f32>> {
        let t = states.len();
        if t == 0 {
            return Vec::new();
        }
        let at = |s: &Vec<f32>, d: usize| s.get(d).copied().unwrap_or(0.0);
        let h = self.smooth / 2;
        let vel = smoothed_velocity(states, &self.position_dims, self.smooth);
        let speed: Vec<f32> = vel
            .iter()
            .map(|v| v.iter().map(|x| x * x).sum::<f32>().sqrt())
            .collect();
        let max_speed = speed.iter().cloned().fold(0.0f32, f32::max);
        let eps = 0.05 * max_speed + 1e-9;
        let curv: Vec<f32> = (0..t)
            .map(|i| {
                let a = i.saturating_sub(h.max(1));
                let b = (i + h.max(1)).min(t - 1);
                if speed[a] < eps || speed[b] < eps {
                    return 0.0;
                }
                let dot: f32 = vel[a].iter().zip(&vel[b]).map(|(x, y)| x * y).sum();
                (dot / (speed[a] * speed[b])).clamp(-1.0, 1.0).acos()
            })
            .collect();
        // Per signal: the log speed series of a `speed(A)` point.
        let point_speeds: Vec<Vec<f32>> = self
            .signals
            .iter()
            .map(|s| match s {
                Signal::SpeedOf(dims) => smoothed_velocity(states, dims, self.smooth)
                    .iter()
                    .map(|v| (v.iter().map(|x| x * x).sum::<f32>().sqrt() + SPEED_FLOOR).ln())
                    .collect(),
                _ => Vec::new(),
            })
            .collect();
        (0..t)
            .map(|i| {
                let mut row = Vec::with_capacity(self.n_cols());
                for (k, s) in self.signals.iter().enumerate() {
                    match s {
                        Signal::Gripper => {
                            if let Some(g) = self.gripper_dim {
                                row.push(at(&states[i], g));
                            }
                        }
                        Signal::Speed => row.push((speed[i] + SPEED_FLOOR).ln()),
                        Signal::Velocity => row.extend_from_slice(&vel[i]),
                        Signal::Curvature => row.push(curv[i]),
                        Signal::Dist { a, b, floor } => {
                            row.push((distance(&states[i], a, b) + floor).ln())
                        }
                        Signal::State(d) => row.push(at(&states[i], *d)),
                        Signal::SpeedOf(_) => row.push(point_speeds[k][i]),
                    }
                }
                row
            })
            .collect()
    }
}

/// Per-step velocity of the point at state indices `dims`: central
/// differences, then a centred moving average over `smooth` steps.
fn smoothed_velocity(states: &[Vec<f32>], dims: &[usize], smooth: usize) -> Vec<Vec<f32>> {
    let t = states.len();
    let p = dims.len();
    let pos: Vec<Vec<f32>> = states
        .iter()
        .map(|s| {
            dims.iter()
                .map(|&d| s.get(d).copied().unwrap_or(0.0))
                .collect()
        })
        .collect();
    let raw_vel: Vec<Vec<f32>> = (0..t)
        .map(|i| {
            if t == 1 {
                return vec![0.0; p];
            }
            let (a, b) = if i == 0 {
                (0, 1)
            } else if i == t - 1 {
                (t - 2, t - 1)
            } else {
                (i - 1, i + 1)
            };
            let dt = (b - a) as f32;
            (0..p).map(|j| (pos[b][j] - pos[a][j]) / dt).collect()
        })
        .collect();
    let h = smooth / 2;
    (0..t)
        .map(|i| {
            let lo = i.saturating_sub(h);
            let hi = (i + h + 1).min(t);
            let n = (hi - lo) as f32;
            (0..p)
                .map(|j| raw_vel[lo..hi].iter().map(|v| v[j]).sum::<f32>() / n)
                .collect()
        })
        .collect()
}

/// Euclidean distance between the points at state indices `a` and `b`.
pub(super) fn distance(s: &[f32], a: &[usize], b: &[usize]) -> f32 {
    a.iter()
        .zip(b)
        .map(|(&i, &j)| {
            let d = s.get(i).copied().unwrap_or(0.0) - s.get(j).copied().unwrap_or(0.0);
            d * d
        })
        .sum::<f32>()
        .sqrt()
}

/// Speed of the position dims at every step.
pub(super) fn speeds_of(layout: &Layout, states: &[Vec<f32>]) -> Vec<f32> {
    let l = Layout {
        signals: vec![Signal::Velocity],
        ..layout.clone()
    };
    l.features_of(states)
        .into_iter()
        .map(|r| r.iter().map(|x| x * x).sum::<f32>().sqrt())
        .collect()
}

/// Speeds enter the features as `ln(speed + SPEED_FLOOR)`: slow, precise
/// motion is told apart from rest as well as fast motion from slow.
pub const SPEED_FLOOR: f32 = 1e-3;

/// Detects the gripper dim: the dim whose total variation is most
/// concentrated in a few steps (step-like), if clearly step-like.
pub fn detect_gripper(demos: &[DemoTrace]) -> Option<usize> {
    let dim = demos.iter().find_map(|d| d.states.first())?.len();
    let mut best: Option<(usize, f32)> = None;
    for j in 0..dim {
        let mut diffs: Vec<f32> = Vec::new();
        for d in demos {
            for w in d.states.windows(2) {
                diffs.push((w[1][j] - w[0][j]).abs());
            }
        }
        let total: f32 = diffs.iter().sum();
        if total <= 1e-6 || diffs.is_empty() {
            continue;
        }
        diffs.sort_by(|a, b| b.total_cmp(a));
        // Top 5% of steps (at least 12 per demo: a gripper opens and closes a few times).
        let top = ((diffs.len() as f32 * 0.05) as usize)
            .max(12 * demos.len())
            .min(diffs.len());
        let share = diffs[..top].iter().sum::<f32>() / total;
        if best.is_none_or(|(_, s)| share > s) {
            best = Some((j, share));
        }
    }
    best.filter(|(_, s)| *s > 0.8).map(|(j, _)| j)
}

/// The layout `params` give on `demos`: state size checked, the gripper
/// detected when not given, keypoints resolved, distance floors measured.
pub(super) fn layout_for(
    params: &TrajectoryParams,
    demos: &[DemoTrace],
) -> std::result::Result<Layout, HvtsError> {
    let dim = state_dim(demos)?;
    check_params(params, Some(dim)).map_err(|(k, m)| {
        HvtsError::Input(format!(
            "trajectory oracle `{k}` does not fit the demos: {m}"
        ))
    })?;
    let gripper_dim = gripper_dim_for(params, demos);
    let position_dims = match &params.position_dims {
        Some(p) => p.clone(),
        None => (0..dim).filter(|&d| Some(d) != gripper_dim).collect(),
    };
    let signals = params
        .features
        .iter()
        .map(|f| signal_of(params, f, demos))
        .collect();
    Ok(Layout {
        gripper_dim,
        position_dims,
        signals,
        smooth: params.smooth,
    })
}

/// The state size shared by every demo.
fn state_dim(demos: &[DemoTrace]) -> std::result::Result<usize, HvtsError> {
    let dim = demos
        .iter()
        .find_map(|d| d.states.first())
        .map(|s| s.len())
        .ok_or_else(|| HvtsError::Input("the demos have no states".into()))?;
    for (i, d) in demos.iter().enumerate() {
        if let Some(bad) = d.states.iter().find(|s| s.len() != dim) {
            return Err(HvtsError::Input(format!(
                "demo {i}: state of {} values, expected {dim} like the first demo",
                bad.len()
            )));
        }
    }
    Ok(dim)
}

/// The configured gripper dim, or the detected one when `gripper` is a feature.
fn gripper_dim_for(params: &TrajectoryParams, demos: &[DemoTrace]) -> Option<usize> {
    let uses_gripper = params.features.contains(&Feature::Gripper);
    match params.gripper_dim {
        Some(g) => Some(g),
        None if !uses_gripper => None,
        None => {
            let g = detect_gripper(demos);
            match g {
                Some(g) => {
                    tracing::info!(target: "vadf::hvts", "trajectory oracle: detected the gripper at state dim {g} (set gripper_dim to override)")
                }
                None => {
                    tracing::info!(target: "vadf::hvts", "trajectory oracle: no step-like state dim found; no gripper feature (set gripper_dim to use one)")
                }
            }
            g
        }
    }
}

/// Feature `f` with its keypoints turned into state indices (and a
/// distance's floor measured on the demos when not given).
fn signal_of(params: &TrajectoryParams, f: &Feature, demos: &[DemoTrace]) -> Signal {
    match f {
        Feature::Gripper => Signal::Gripper,
        Feature::Speed => Signal::Speed,
        Feature::Velocity => Signal::Velocity,
        Feature::Curvature => Signal::Curvature,
        Feature::State(i) => Signal::State(*i),
        Feature::SpeedOf(a) => Signal::SpeedOf(params.keypoints[a].clone()),
        Feature::Dist(a, b) => {
            let (a, b) = (params.keypoints[a].clone(), params.keypoints[b].clone());
            let floor = params.dist_floor.unwrap_or_else(|| {
                let mut d: Vec<f32> = demos
                    .iter()
                    .flat_map(|x| x.states.iter().map(|s| distance(s, &a, &b)))
                    .collect();
                d.sort_by(f32::total_cmp);
                let p95 = d[((d.len() - 1) as f32 * 0.95) as usize];
                (0.02 * p95).max(1e-6)
            });
            Signal::Dist { a, b, floor }
        }
    }
}

/// Per-column weights: the feature's (given or default) weight, velocity's
/// shared by its columns.
pub(super) fn column_weights(params: &TrajectoryParams, layout: &Layout) -> Vec<f32> {
    let mut w = Vec::new();
    for (i, (f, s)) in params.features.iter().zip(&layout.signals).enumerate() {
        let wf = params
            .weights
            .as_ref()
            .map(|w| w[i])
            .unwrap_or(f.default_weight());
        let n = layout.width(s);
        // Velocity's weight is shared by its columns.
        let per = if n > 0 && *s == Signal::Velocity {
            wf / n as f32
        } else {
            wf
        };
        w.extend(std::iter::repeat_n(per, n));
    }
    w
}
