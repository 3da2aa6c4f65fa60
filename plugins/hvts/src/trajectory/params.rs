//! The `trajectory` oracle's TOML table and its checks.
use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use super::feature::{Feature, FEATURE_SYNTAX};

fn default_features() -> Vec<Feature> {
    vec![
        Feature::Gripper,
        Feature::Speed,
        Feature::Velocity,
        Feature::Curvature,
    ]
}
fn default_smooth() -> usize {
    21
}
fn default_min_stage_frac() -> f32 {
    0.04
}
fn default_prior() -> ProgressPrior {
    ProgressPrior::default()
}

/// Transition prior of online classification given the current stage.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ProgressPrior {
    /// Weight of staying in the current stage.
    pub stay: f32,
    /// Weight of the next stage.
    pub advance: f32,
    /// Weight of skipping one stage ahead.
    pub skip: f32,
    /// Weight of the previous stage.
    pub back: f32,
    /// Weight of any other stage.
    pub other: f32,
}

impl Default for ProgressPrior {
    fn default() -> Self {
        ProgressPrior {
            stay: 0.6,
            advance: 0.3,
            skip: 0.04,
            back: 0.04,
            other: 0.005,
        }
    }
}

/// Config of the `trajectory` oracle.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrajectoryParams {
    /// Signals used, in this order (default: gripper, speed, velocity, curvature;
    /// also `dist(A, B)` over `keypoints` and `state(I)`).
    #[serde(default = "default_features")]
    pub features: Vec<Feature>,
    /// Per-feature weights in segmentation and classification, same order as
    /// `features` (default: gripper 2, speed 1, velocity 0.5, curvature 0.25,
    /// dist 2, state 2).
    #[serde(default)]
    pub weights: Option<Vec<f32>>,
    /// Named points of the state, each a list of state indices (e.g.
    /// `object = [4, 5]`), for `dist(A, B)` features.
    #[serde(default)]
    pub keypoints: BTreeMap<String, Vec<usize>>,
    /// Added to distances before the log, in state units; absent: 2% of the
    /// 95th percentile of that distance over the demos.
    #[serde(default)]
    pub dist_floor: Option<f32>,
    /// State index of the gripper; absent: detected as the most step-like dim.
    #[serde(default)]
    pub gripper_dim: Option<usize>,
    /// State indices whose motion gives speed/velocity/curvature; absent: all but the gripper.
    #[serde(default)]
    pub position_dims: Option<Vec<usize>>,
    /// Moving-average window (steps) for velocities.
    #[serde(default = "default_smooth")]
    pub smooth: usize,
    /// Minimum stage length as a fraction of a demo.
    #[serde(default = "default_min_stage_frac")]
    pub min_stage_frac: f32,
    /// Names of the K stages in order (default: `stage_1` ... `stage_K`).
    #[serde(default)]
    pub stage_names: Option<Vec<String>>,
    /// Forward-progress prior of online classification.
    #[serde(default = "default_prior")]
    pub prior: ProgressPrior,
}

impl Default for TrajectoryParams {
    fn default() -> Self {
        TrajectoryParams {
            features: default_features(),
            weights: None,
            keypoints: BTreeMap::new(),
            dist_floor: None,
            gripper_dim: None,
            position_dims: None,
            smooth: default_smooth(),
            min_stage_frac: default_min_stage_frac(),
            stage_names: None,
            prior: ProgressPrior::default(),
        }
    }
}

/// A config error: the key and what to change.
type KeyError = (String, String);

fn err(k: &str, m: impl Into<String>) -> std::result::Result<(), KeyError> {
    Err((k.to_string(), m.into()))
}

/// Checks of the params that need no demos; `state_dim` (when known, > 0)
/// bounds every state index. The message names the key and what to change.
pub(super) fn check_params(
    p: &TrajectoryParams,
    state_dim: Option<usize>,
) -> std::result::Result<(), KeyError> {
    if p.features.is_empty() {
        return err("features", format!("empty; choose from {FEATURE_SYNTAX}"));
    }
    check_weights(p)?;
    check_keypoints(p, state_dim)?;
    check_features(p, state_dim)?;
    if let Some(g) = p.gripper_dim {
        in_state(state_dim, "gripper_dim", g)?;
    }
    if let Some(pd) = &p.position_dims {
        for &d in pd {
            in_state(state_dim, "position_dims", d)?;
        }
    }
    check_numbers(p)?;
    check_stage_names(p)
}

/// State index `i` (under `key`) exists when the state size is known.
fn in_state(state_dim: Option<usize>, key: &str, i: usize) -> std::result::Result<(), KeyError> {
    match state_dim {
        Some(n) if n > 0 && i >= n => err(
            key,
            format!(
                "state index {i} is out of range: the state has {n} values (indices 0 ..= {})",
                n - 1
            ),
        ),
        _ => Ok(()),
    }
}

fn check_weights(p: &TrajectoryParams) -> std::result::Result<(), KeyError> {
    if let Some(w) = &p.weights {
        if w.len() != p.features.len() {
            return err(
                "weights",
                format!(
                    "{} weights for {} features; give one per feature",
                    w.len(),
                    p.features.len()
                ),
            );
        }
        if w.iter().any(|x| !(x.is_finite() && *x >= 0.0)) {
            return err("weights", "weights must be finite and >= 0");
        }
    }
    Ok(())
}

fn check_keypoints(
    p: &TrajectoryParams,
    state_dim: Option<usize>,
) -> std::result::Result<(), KeyError> {
    for (name, dims) in &p.keypoints {
        let key = format!("keypoints.{name}");
        if name.trim().is_empty() || name.contains([',', '(', ')']) {
            return err(
                "keypoints",
                format!(
                    "`{name}` is not a usable keypoint name (a word without commas or parentheses)"
                ),
            );
        }
        if dims.is_empty() {
            return err(&key, "no state indices; give its coordinates, e.g. [4, 5]");
        }
        for &d in dims {
            in_state(state_dim, &key, d)?;
        }
    }
    Ok(())
}

/// The keypoints a message can point to.
fn declared_keypoints(p: &TrajectoryParams) -> String {
    if p.keypoints.is_empty() {
        "no keypoints are declared; add e.g. keypoints = { gripper = [0, 1], object = [4, 5] }"
            .to_string()
    } else {
        format!(
            "declared keypoints: {}",
            p.keypoints.keys().cloned().collect::<Vec<_>>().join(", ")
        )
    }
}

/// Every `dist`/`speed` keypoint declared (paired ones of one size), every
/// `state(I)` inside the state.
fn check_features(
    p: &TrajectoryParams,
    state_dim: Option<usize>,
) -> std::result::Result<(), KeyError> {
    for f in &p.features {
        match f {
            Feature::Dist(a, b) => check_dist(p, f, a, b)?,
            Feature::SpeedOf(a) if !p.keypoints.contains_key(a) => {
                return err(
                    "features",
                    format!("`{f}`: unknown keypoint `{a}`; {}", declared_keypoints(p)),
                );
            }
            Feature::State(i) => {
                in_state(state_dim, "features", *i).map_err(|(k, m)| (k, format!("`{f}`: {m}")))?
            }
            _ => {}
        }
    }
    Ok(())
}

fn check_dist(
    p: &TrajectoryParams,
    f: &Feature,
    a: &str,
    b: &str,
) -> std::result::Result<(), KeyError> {
    for n in [a, b] {
        if !p.keypoints.contains_key(n) {
            return err(
                "features",
                format!("`{f}`: unknown keypoint `{n}`; {}", declared_keypoints(p)),
            );
        }
    }
    if a == b {
        return err(
            "features",
            format!("`{f}`: a distance needs two different keypoints"),
        );
    }
    let (la, lb) = (p.keypoints[a].len(), p.keypoints[b].len());
    if la != lb {
        return err(
            "features",
            format!("`{f}`: keypoint `{a}` has {la} coordinates but `{b}` has {lb}"),
        );
    }
    Ok(())
}

/// `dist_floor`, `smooth`, `min_stage_frac` and the prior in range.
fn check_numbers(p: &TrajectoryParams) -> std::result::Result<(), KeyError> {
    if let Some(f) = p.dist_floor {
        if !(f.is_finite() && f > 0.0) {
            return err("dist_floor", format!("{f}: must be finite and > 0"));
        }
    }
    if p.smooth < 1 || p.smooth > 100 {
        return err(
            "smooth",
            format!("{} is out of range; valid: 1 ..= 100", p.smooth),
        );
    }
    if !(0.0..=0.5).contains(&p.min_stage_frac) {
        return err(
            "min_stage_frac",
            format!("{} is out of range; valid: 0 ..= 0.5", p.min_stage_frac),
        );
    }
    let pr = p.prior;
    for (k, v) in [
        ("stay", pr.stay),
        ("advance", pr.advance),
        ("skip", pr.skip),
        ("back", pr.back),
        ("other", pr.other),
    ] {
        if !(v.is_finite() && v >= 0.0) {
            return err(&format!("prior.{k}"), "must be finite and >= 0");
        }
    }
    Ok(())
}

fn check_stage_names(p: &TrajectoryParams) -> std::result::Result<(), KeyError> {
    if let Some(n) = &p.stage_names {
        for s in n {
            if crate::repair::normalise_name(s) != *s || s.is_empty() {
                return err(
                    "stage_names",
                    format!("`{s}`: names are lowercase words joined by underscores"),
                );
            }
        }
    }
    Ok(())
}
