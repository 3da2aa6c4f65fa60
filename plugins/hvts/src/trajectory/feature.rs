//! The feature DSL: the per-step signals a user names in `features`
//! (`gripper`, `dist(A, B)`, `state(I)`...), parsed and printed.
use std::fmt;
use std::str::FromStr;

use serde::{Deserialize, Serialize};

/// A per-step demonstration signal, as written in `features`.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(try_from = "String", into = "String")]
pub enum Feature {
    /// `gripper`: the gripper state value (one column).
    Gripper,
    /// `speed`: log speed of the position dims (one column; see [`SPEED_FLOOR`](super::layout::SPEED_FLOOR)).
    Speed,
    /// `velocity`: signed velocity of each position dim (one column per dim).
    Velocity,
    /// `curvature`: turning angle of the velocity direction, radians (one column).
    Curvature,
    /// `dist(A, B)`: `ln(|A - B| + floor)` between two declared keypoints (one column).
    Dist(String, String),
    /// `state(I)`: the raw value of state dim `I`, e.g. a holding/contact flag (one column).
    State(usize),
    /// `speed(A)`: log speed of a declared keypoint, e.g. the object (one column).
    SpeedOf(String),
}

/// The feature syntax, for messages.
pub(super) const FEATURE_SYNTAX: &str =
    "gripper, speed, velocity, curvature, dist(A, B) and speed(A) with A, B names from `keypoints`, state(I) with I a state index";

impl FromStr for Feature {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        let t = s.trim();
        let call = |name: &str| -> Option<&str> {
            t.strip_prefix(name)
                .map(str::trim_start)
                .and_then(|r| r.strip_prefix('('))
                .and_then(|r| r.strip_suffix(')'))
                .map(str::trim)
        };
        match t {
            "gripper" => return Ok(Feature::Gripper),
            "speed" => return Ok(Feature::Speed),
            "velocity" => return Ok(Feature::Velocity),
            "curvature" => return Ok(Feature::Curvature),
            _ => {}
        }
        if let Some(args) = call("dist") {
            let parts: Vec<&str> = args.split(',').map(str::trim).collect();
            if parts.len() != 2 || parts.iter().any(|p| p.is_empty()) {
                return Err(format!(
                    "feature `{s}`: dist takes two keypoint names, e.g. dist(gripper, object)"
                ));
            }
            return Ok(Feature::Dist(parts[0].into(), parts[1].into()));
        }
        if let Some(arg) = call("speed") {
            if arg.is_empty() || arg.contains(',') {
                return Err(format!(
                    "feature `{s}`: speed takes one keypoint name, e.g. speed(object)"
                ));
            }
            return Ok(Feature::SpeedOf(arg.into()));
        }
        if let Some(arg) = call("state") {
            return arg
                .parse::<usize>()
                .map(Feature::State)
                .map_err(|_| format!("feature `{s}`: state takes one state index, e.g. state(3)"));
        }
        Err(format!(
            "unknown feature `{s}`; choose from {FEATURE_SYNTAX}"
        ))
    }
}

impl fmt::Display for Feature {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Feature::Gripper => write!(f, "gripper"),
            Feature::Speed => write!(f, "speed"),
            Feature::Velocity => write!(f, "velocity"),
            Feature::Curvature => write!(f, "curvature"),
            Feature::Dist(a, b) => write!(f, "dist({a}, {b})"),
            Feature::State(i) => write!(f, "state({i})"),
            Feature::SpeedOf(a) => write!(f, "speed({a})"),
        }
    }
}

impl TryFrom<String> for Feature {
    type Error = String;
    fn try_from(s: String) -> std::result::Result<Self, String> {
        s.parse()
    }
}

impl From<Feature> for String {
    fn from(f: Feature) -> String {
        f.to_string()
    }
}

impl Feature {
    /// Weight of the feature when `weights` is not given.
    pub(super) fn default_weight(&self) -> f32 {
        match self {
            Feature::Gripper => 2.0,
            Feature::Speed => 1.0,
            Feature::Velocity => 0.5,
            Feature::Curvature => 0.25,
            Feature::Dist(..) => 2.0,
            Feature::State(_) => 2.0,
            Feature::SpeedOf(_) => 1.0,
        }
    }
}
