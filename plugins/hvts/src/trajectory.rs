//! The `trajectory` stage oracle: VLM-free and offline. It segments
//! demonstrations into K stages from their state signals, gives budgets from
//! measured stage difficulty, and recognises the current stage online by the
//! nearest stage prototype under a forward-progress prior.
//!
//! Signals (`features`): the dynamics of the motion (gripper value, speed,
//! signed velocity, curvature), and task-relative signals a user declares:
//! `dist(A, B)`, the log distance between two named keypoints of the state
//! (`keypoints = { gripper = [0, 1], object = [4, 5] }`), `speed(A)`, the log
//! speed of one keypoint, and `state(I)`, the raw value of one state dim (a
//! binary contact/holding channel).
//!
//! Segmentation: per-step features are standardised over all demos, and each
//! demo is split into K contiguous segments by dynamic programming that
//! minimises the within-segment squared deviation (piecewise-constant fit),
//! with a minimum segment length. Segment k of every demo forms stage k's
//! prototype: per-feature mean and standard deviation in raw units, stored in
//! the stage template's `signature` (so a table read from disk classifies on
//! its own; layout in [`Prototype`]).
use std::collections::BTreeMap;
use std::fmt;
use std::str::FromStr;

use serde::{Deserialize, Serialize};
use vadf_api::{
    async_trait, BudgetRanges, BuildContext, DemoTrace, Result, StageBelief, StageBudget,
    StageOracle, StageQuery, StageTemplate, TaskContext,
};

use crate::budgets;
use crate::error::HvtsError;

/// A per-step demonstration signal, as written in `features`.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(try_from = "String", into = "String")]
pub enum Feature {
    /// `gripper`: the gripper state value (one column).
    Gripper,
    /// `speed`: log speed of the position dims (one column; see [`SPEED_FLOOR`]).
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

const FEATURE_SYNTAX: &str =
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
    fn default_weight(&self) -> f32 {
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

/// A resolved signal: [`Feature`] with keypoints turned into state indices.
#[derive(Debug, Clone, PartialEq)]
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
    fn code(&self) -> f32 {
        match self {
            Signal::Gripper => 1.0,
            Signal::Speed => 2.0,
            Signal::Velocity => 3.0,
            Signal::Curvature => 4.0,
            Signal::Dist { .. } => 5.0,
            Signal::State(_) => 6.0,
            Signal::SpeedOf(_) => 7.0,
        }
    }
    /// Whether the signal is a function of the current state alone (online:
    /// the newest step is used, not the mean of the recent window).
    pub fn is_instant(&self) -> bool {
        matches!(self, Signal::Dist { .. } | Signal::State(_))
    }
}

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

/// Checks of the params that need no demos; `state_dim` (when known, > 0)
/// bounds every state index. The message names the key and what to change.
fn check_params(
    p: &TrajectoryParams,
    state_dim: Option<usize>,
) -> std::result::Result<(), (String, String)> {
    let err = |k: &str, m: String| Err((k.to_string(), m));
    if p.features.is_empty() {
        return err("features", format!("empty; choose from {FEATURE_SYNTAX}"));
    }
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
            return err("weights", "weights must be finite and >= 0".into());
        }
    }
    let in_state = |key: &str, i: usize| -> std::result::Result<(), (String, String)> {
        match state_dim {
            Some(n) if n > 0 && i >= n => Err((
                key.to_string(),
                format!(
                    "state index {i} is out of range: the state has {n} values (indices 0 ..= {})",
                    n - 1
                ),
            )),
            _ => Ok(()),
        }
    };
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
            return err(
                &key,
                "no state indices; give its coordinates, e.g. [4, 5]".into(),
            );
        }
        for &d in dims {
            in_state(&key, d)?;
        }
    }
    let declared = || {
        if p.keypoints.is_empty() {
            "no keypoints are declared; add e.g. keypoints = { gripper = [0, 1], object = [4, 5] }"
                .to_string()
        } else {
            format!(
                "declared keypoints: {}",
                p.keypoints.keys().cloned().collect::<Vec<_>>().join(", ")
            )
        }
    };
    for f in &p.features {
        match f {
            Feature::Dist(a, b) => {
                for n in [a, b] {
                    if !p.keypoints.contains_key(n) {
                        return err(
                            "features",
                            format!("`{f}`: unknown keypoint `{n}`; {}", declared()),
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
            }
            Feature::SpeedOf(a) if !p.keypoints.contains_key(a) => {
                return err(
                    "features",
                    format!("`{f}`: unknown keypoint `{a}`; {}", declared()),
                );
            }
            Feature::State(i) => {
                in_state("features", *i).map_err(|(k, m)| (k, format!("`{f}`: {m}")))?
            }
            _ => {}
        }
    }
    if let Some(g) = p.gripper_dim {
        in_state("gripper_dim", g)?;
    }
    if let Some(pd) = &p.position_dims {
        for &d in pd {
            in_state("position_dims", d)?;
        }
    }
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
            return err(&format!("prior.{k}"), "must be finite and >= 0".into());
        }
    }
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

fn check(ctx: &BuildContext, p: &TrajectoryParams) -> Result<()> {
    check_params(p, Some(ctx.policy.state_dim)).map_err(|(k, m)| ctx.config_error(&k, m))
}

pub(crate) fn validate(ctx: &BuildContext, table: &toml::Table) -> Result<()> {
    let p: TrajectoryParams = ctx.parse(table)?;
    check(ctx, &p)
}

pub(crate) fn build(ctx: &BuildContext, table: &toml::Table) -> Result<Box<dyn StageOracle>> {
    let p: TrajectoryParams = ctx.parse(table)?;
    check(ctx, &p)?;
    Ok(Box::new(TrajectoryOracle::new(p)))
}

/// A stage's recognisable signature: the feature layout and per-feature
/// mean/std in raw units, plus difficulty measures.
///
/// Encoded in [`StageTemplate::signature`] as
/// `[2 (version), gripper_dim or -1, n_pos, pos dims.., n_signals, signals..,
/// smooth, n_cols, weights.., means.., stds.., mean_speed, gripper_events, frac]`,
/// a signal being its code (1 gripper, 2 speed, 3 velocity, 4 curvature) or
/// `5, n, a dims.., n, b dims.., floor` (dist) or `6, dim` (state).
/// Version 1 (codes 1–4 only, same layout) is read too.
#[derive(Debug, Clone, PartialEq)]
pub struct Prototype {
    /// The feature layout.
    pub layout: Layout,
    /// Per-column weight.
    pub weights: Vec<f32>,
    /// Per-column mean.
    pub mean: Vec<f32>,
    /// Per-column standard deviation (floored).
    pub std: Vec<f32>,
    /// Mean speed in the stage.
    pub mean_speed: f32,
    /// Gripper events (open/close) per demo in the stage.
    pub gripper_events: f32,
    /// Mean fraction of a demo the stage lasts.
    pub frac: f32,
}

/// Which state dims and signals make a feature vector.
#[derive(Debug, Clone, PartialEq)]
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
    fn width(&self, s: &Signal) -> usize {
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
fn distance(s: &[f32], a: &[usize], b: &[usize]) -> f32 {
    a.iter()
        .zip(b)
        .map(|(&i, &j)| {
            let d = s.get(i).copied().unwrap_or(0.0) - s.get(j).copied().unwrap_or(0.0);
            d * d
        })
        .sum::<f32>()
        .sqrt()
}

impl Prototype {
    /// Encodes into a signature vector.
    pub fn to_signature(&self) -> Vec<f32> {
        let l = &self.layout;
        let mut s = vec![2.0, l.gripper_dim.map(|g| g as f32).unwrap_or(-1.0)];
        s.push(l.position_dims.len() as f32);
        s.extend(l.position_dims.iter().map(|&d| d as f32));
        s.push(l.signals.len() as f32);
        for sig in &l.signals {
            s.push(sig.code());
            match sig {
                Signal::Dist { a, b, floor } => {
                    s.push(a.len() as f32);
                    s.extend(a.iter().map(|&d| d as f32));
                    s.push(b.len() as f32);
                    s.extend(b.iter().map(|&d| d as f32));
                    s.push(*floor);
                }
                Signal::State(d) => s.push(*d as f32),
                Signal::SpeedOf(a) => {
                    s.push(a.len() as f32);
                    s.extend(a.iter().map(|&d| d as f32));
                }
                _ => {}
            }
        }
        s.push(l.smooth as f32);
        s.push(self.mean.len() as f32);
        s.extend(&self.weights);
        s.extend(&self.mean);
        s.extend(&self.std);
        s.extend([self.mean_speed, self.gripper_events, self.frac]);
        s
    }

    /// Decodes [`Prototype::to_signature`]'s output; errors say what is wrong.
    pub fn from_signature(sig: &[f32]) -> std::result::Result<Self, String> {
        let mut it = sig.iter().copied();
        let mut next = |what: &str| {
            it.next()
                .ok_or_else(|| format!("signature ends before {what}"))
        };
        let version = next("the version")?;
        if version != 1.0 && version != 2.0 {
            return Err(format!(
                "signature version {version} is not 1 or 2; re-plan the table with the trajectory oracle"
            ));
        }
        let index = |v: f32, what: &str| -> std::result::Result<usize, String> {
            if v >= 0.0 && v.fract() == 0.0 && v < 1e6 {
                Ok(v as usize)
            } else {
                Err(format!("{what} {v} is not a state index"))
            }
        };
        let g = next("gripper_dim")?;
        let gripper_dim = if g >= 0.0 {
            Some(index(g, "gripper_dim")?)
        } else {
            None
        };
        let n_pos = index(next("n_pos")?, "n_pos")?;
        let mut position_dims = Vec::new();
        for _ in 0..n_pos {
            position_dims.push(index(next("position dims")?, "position dim")?);
        }
        let n_sig = index(next("n_signals")?, "n_signals")?;
        let mut signals = Vec::new();
        for _ in 0..n_sig {
            let c = next("signals")?;
            let s = match c as i32 {
                1 => Signal::Gripper,
                2 => Signal::Speed,
                3 => Signal::Velocity,
                4 => Signal::Curvature,
                5 if version >= 2.0 => {
                    let mut point = |what: &str| -> std::result::Result<Vec<usize>, String> {
                        let n = index(next(what)?, what)?;
                        (0..n).map(|_| index(next(what)?, what)).collect()
                    };
                    let a = point("dist point a")?;
                    let b = point("dist point b")?;
                    if a.len() != b.len() || a.is_empty() {
                        return Err("dist points of different sizes".into());
                    }
                    let floor = next("dist floor")?;
                    Signal::Dist { a, b, floor }
                }
                6 if version >= 2.0 => Signal::State(index(next("state dim")?, "state dim")?),
                7 if version >= 2.0 => {
                    let n = index(next("speed point")?, "speed point")?;
                    let a = (0..n)
                        .map(|_| index(next("speed point")?, "speed point"))
                        .collect::<std::result::Result<Vec<_>, _>>()?;
                    if a.is_empty() {
                        return Err("a speed point without coordinates".into());
                    }
                    Signal::SpeedOf(a)
                }
                _ => return Err(format!("unknown signal code {c}")),
            };
            signals.push(s);
        }
        let smooth = index(next("smooth")?, "smooth")?;
        let n_cols = index(next("n_cols")?, "n_cols")?;
        let layout = Layout {
            gripper_dim,
            position_dims,
            signals,
            smooth: smooth.max(1),
        };
        if layout.n_cols() != n_cols {
            return Err(format!(
                "signature has {n_cols} columns but its layout gives {}",
                layout.n_cols()
            ));
        }
        let mut take = |n: usize, what: &str| -> std::result::Result<Vec<f32>, String> {
            (0..n).map(|_| next(what)).collect()
        };
        let weights = take(n_cols, "weights")?;
        let mean = take(n_cols, "means")?;
        let std = take(n_cols, "stds")?;
        let rest = take(3, "difficulty measures")?;
        if std.iter().any(|s| !(s.is_finite() && *s > 0.0)) {
            return Err("a standard deviation is not positive".into());
        }
        Ok(Prototype {
            layout,
            weights,
            mean,
            std,
            mean_speed: rest[0],
            gripper_events: rest[1],
            frac: rest[2],
        })
    }

    /// Log-likelihood of a feature row (weighted diagonal Gaussian).
    pub fn log_likelihood(&self, x: &[f32]) -> f32 {
        self.log_likelihood_where(x, |_| true)
    }

    /// [`Prototype::log_likelihood`] over the columns `use_col` accepts.
    fn log_likelihood_where(&self, x: &[f32], use_col: impl Fn(usize) -> bool) -> f32 {
        let mut ll = 0.0;
        for j in (0..self.mean.len().min(x.len())).filter(|&j| use_col(j)) {
            let z = (x[j] - self.mean[j]) / self.std[j];
            ll -= 0.5 * self.weights[j] * (z * z) + self.weights[j] * self.std[j].ln();
        }
        ll
    }
}

/// The `trajectory` oracle.
pub struct TrajectoryOracle {
    params: TrajectoryParams,
}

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

/// Optimal split of `x` (rows × cols, already weighted and standardised)
/// into `k` contiguous segments of at least `min_len` rows minimising the
/// within-segment squared deviation; returns the start index of each segment.
pub fn segment_rows(x: &[Vec<f32>], k: usize, min_len: usize) -> Option<Vec<usize>> {
    let t = x.len();
    let min_len = min_len.max(1);
    if k == 0 || t < k * min_len {
        return None;
    }
    let c = x.first().map(|r| r.len()).unwrap_or(0);
    // Prefix sums per column.
    let mut s1 = vec![vec![0f64; c]; t + 1];
    let mut s2 = vec![0f64; t + 1];
    for i in 0..t {
        let mut sq = 0f64;
        for j in 0..c {
            let v = x[i][j] as f64;
            s1[i + 1][j] = s1[i][j] + v;
            sq += v * v;
        }
        s2[i + 1] = s2[i] + sq;
    }
    let cost = |a: usize, b: usize| -> f64 {
        let n = (b - a) as f64;
        let mut m2 = 0f64;
        for j in 0..c {
            let s = s1[b][j] - s1[a][j];
            m2 += s * s;
        }
        (s2[b] - s2[a]) - m2 / n
    };
    let inf = f64::INFINITY;
    let mut dp = vec![vec![inf; t + 1]; k + 1];
    let mut arg = vec![vec![0usize; t + 1]; k + 1];
    dp[0][0] = 0.0;
    for m in 1..=k {
        for b in (m * min_len)..=t {
            if t - b < (k - m) * min_len {
                continue;
            }
            let mut best = inf;
            let mut best_a = 0;
            for a in ((m - 1) * min_len)..=(b - min_len) {
                if dp[m - 1][a] == inf {
                    continue;
                }
                let v = dp[m - 1][a] + cost(a, b);
                if v < best {
                    best = v;
                    best_a = a;
                }
            }
            dp[m][b] = best;
            arg[m][b] = best_a;
        }
    }
    if dp[k][t] == inf {
        return None;
    }
    let mut starts = vec![0; k];
    let mut b = t;
    for m in (1..=k).rev() {
        let a = arg[m][b];
        starts[m - 1] = a;
        b = a;
    }
    Some(starts)
}

/// Per-step stage labels from segment starts.
pub fn labels_from_starts(starts: &[usize], t: usize) -> Vec<usize> {
    let mut out = vec![0; t];
    for (k, &s) in starts.iter().enumerate() {
        for l in out.iter_mut().skip(s) {
            *l = k;
        }
    }
    out
}

impl TrajectoryOracle {
    /// An oracle with these parameters.
    pub fn new(params: TrajectoryParams) -> Self {
        TrajectoryOracle { params }
    }

    fn layout_for(&self, demos: &[DemoTrace]) -> std::result::Result<Layout, HvtsError> {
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
        check_params(&self.params, Some(dim)).map_err(|(k, m)| {
            HvtsError::Input(format!(
                "trajectory oracle `{k}` does not fit the demos: {m}"
            ))
        })?;
        let uses_gripper = self.params.features.contains(&Feature::Gripper);
        let gripper_dim = match self.params.gripper_dim {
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
        };
        let position_dims = match &self.params.position_dims {
            Some(p) => p.clone(),
            None => (0..dim).filter(|&d| Some(d) != gripper_dim).collect(),
        };
        let signals = self
            .params
            .features
            .iter()
            .map(|f| match f {
                Feature::Gripper => Signal::Gripper,
                Feature::Speed => Signal::Speed,
                Feature::Velocity => Signal::Velocity,
                Feature::Curvature => Signal::Curvature,
                Feature::State(i) => Signal::State(*i),
                Feature::SpeedOf(a) => Signal::SpeedOf(self.params.keypoints[a].clone()),
                Feature::Dist(a, b) => {
                    let (a, b) = (
                        self.params.keypoints[a].clone(),
                        self.params.keypoints[b].clone(),
                    );
                    let floor = self.params.dist_floor.unwrap_or_else(|| {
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
            })
            .collect();
        Ok(Layout {
            gripper_dim,
            position_dims,
            signals,
            smooth: self.params.smooth,
        })
    }

    fn column_weights(&self, layout: &Layout) -> Vec<f32> {
        let mut w = Vec::new();
        for (i, (f, s)) in self.params.features.iter().zip(&layout.signals).enumerate() {
            let wf = self
                .params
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

    /// Segments `demos` into `k` stages: per-demo labels and the per-stage prototypes.
    pub fn segment(
        &self,
        demos: &[DemoTrace],
        k: usize,
    ) -> Result<(Vec<Vec<usize>>, Vec<Prototype>)> {
        if demos.is_empty() {
            return Err(
                HvtsError::Input("the trajectory oracle needs at least one demo".into()).into(),
            );
        }
        if k == 0 {
            return Err(HvtsError::Input("n_stages must be at least 1".into()).into());
        }
        let layout = self.layout_for(demos)?;
        let weights = self.column_weights(&layout);
        let feats: Vec<Vec<Vec<f32>>> = demos
            .iter()
            .map(|d| layout.features_of(&d.states))
            .collect();
        let c = layout.n_cols();
        // Global standardisation.
        let n: usize = feats.iter().map(|f| f.len()).sum();
        let mut mu = vec![0f64; c];
        let mut var = vec![0f64; c];
        for f in feats.iter().flatten() {
            for j in 0..c {
                mu[j] += f[j] as f64 / n as f64;
            }
        }
        for f in feats.iter().flatten() {
            for j in 0..c {
                var[j] += (f[j] as f64 - mu[j]).powi(2) / n as f64;
            }
        }
        let sd: Vec<f64> = var.iter().map(|v| v.sqrt().max(1e-9)).collect();
        let mut labels = Vec::new();
        for (i, f) in feats.iter().enumerate() {
            let z: Vec<Vec<f32>> = f
                .iter()
                .map(|r| {
                    (0..c)
                        .map(|j| ((r[j] as f64 - mu[j]) / sd[j]) as f32 * weights[j].sqrt())
                        .collect()
                })
                .collect();
            let min_len = ((f.len() as f32 * self.params.min_stage_frac) as usize).max(1);
            let starts = segment_rows(&z, k, min_len).ok_or_else(|| {
                HvtsError::Input(format!(
                    "demo {i} has {} steps, too few for {k} stages of at least {min_len} steps",
                    f.len()
                ))
            })?;
            labels.push(labels_from_starts(&starts, f.len()));
        }
        // Prototypes in raw units.
        let mut protos = Vec::with_capacity(k);
        for s in 0..k {
            let rows: Vec<&Vec<f32>> = feats
                .iter()
                .zip(&labels)
                .flat_map(|(f, l)| f.iter().zip(l).filter(|(_, &x)| x == s).map(|(r, _)| r))
                .collect();
            let m = rows.len().max(1) as f32;
            let mean: Vec<f32> = (0..c)
                .map(|j| rows.iter().map(|r| r[j]).sum::<f32>() / m)
                .collect();
            let std: Vec<f32> = (0..c)
                .map(|j| {
                    let v = rows.iter().map(|r| (r[j] - mean[j]).powi(2)).sum::<f32>() / m;
                    v.sqrt().max(STD_FLOOR * sd[j] as f32).max(1e-6)
                })
                .collect();
            let mut mean_speed = 0.0;
            let mut events = 0.0;
            let mut frac = 0.0;
            for (d, l) in demos.iter().zip(&labels) {
                let idx: Vec<usize> = (0..l.len()).filter(|&t| l[t] == s).collect();
                frac += idx.len() as f32 / l.len() as f32 / demos.len() as f32;
                if let Some(g) = layout.gripper_dim {
                    // A crossing between steps t and t + 1 belongs to step t's
                    // stage (the stage that closes or opens the gripper, also
                    // when the crossing ends it).
                    let mid = gripper_mid(demos, g);
                    for &t in &idx {
                        if t + 1 < d.states.len()
                            && (d.states[t][g] > mid) != (d.states[t + 1][g] > mid)
                        {
                            events += 1.0 / demos.len() as f32;
                        }
                    }
                }
                let speeds = speeds_of(&layout, &d.states);
                mean_speed += idx.iter().map(|&t| speeds[t]).sum::<f32>()
                    / idx.len().max(1) as f32
                    / demos.len() as f32;
            }
            protos.push(Prototype {
                layout: layout.clone(),
                weights: weights.clone(),
                mean,
                std,
                mean_speed,
                gripper_events: events,
                frac,
            });
        }
        Ok((labels, protos))
    }

    /// Difficulty scores of stages (higher = harder): slow stages and
    /// stages with gripper events are precise; curvy ones slightly harder.
    pub fn difficulty(protos: &[Prototype]) -> Vec<f64> {
        let max_speed = protos
            .iter()
            .map(|p| p.mean_speed)
            .fold(0.0f32, f32::max)
            .max(1e-9);
        let curv = |p: &Prototype| -> f32 {
            p.layout
                .column_signals()
                .iter()
                .position(|s| **s == Signal::Curvature)
                .map(|j| p.mean[j])
                .unwrap_or(0.0)
        };
        let max_curv = protos.iter().map(curv).fold(0.0f32, f32::max).max(1e-9);
        protos
            .iter()
            .map(|p| {
                let slow = 1.0 - (p.mean_speed / max_speed) as f64;
                slow + 0.5 * (p.gripper_events.min(1.0) as f64) + 0.25 * (curv(p) / max_curv) as f64
            })
            .collect()
    }

    /// Classifies a state history against stage prototypes under the forward prior.
    pub fn classify_states(
        &self,
        protos: &[Prototype],
        states: &[Vec<f32>],
        current: Option<usize>,
        top_k: usize,
    ) -> std::result::Result<Vec<(usize, f32)>, HvtsError> {
        let first = protos
            .first()
            .ok_or_else(|| HvtsError::Input("no stages to classify into".into()))?;
        if states.is_empty() {
            return Err(HvtsError::Input("the query has no states".into()));
        }
        let layout = &first.layout;
        let need = layout.max_dim().unwrap_or(0);
        if let Some(bad) = states.iter().find(|s| s.len() <= need) {
            return Err(HvtsError::Input(format!(
                "query states have {} values but the table's layout reads dim {need}",
                bad.len()
            )));
        }
        let rows = layout.features_of(states);
        // Dynamics: the mean over the newest part of the buffer (the smoothing
        // window); state functions (dist, state): the newest step. A single
        // state has no motion: then only the state functions count, if any.
        let w = layout.smooth.max(1).min(rows.len());
        let recent = &rows[rows.len() - w..];
        let newest = &rows[rows.len() - 1];
        let cols = layout.column_signals();
        let instant: Vec<bool> = cols.iter().map(|s| s.is_instant()).collect();
        let only_instant = states.len() < 2 && instant.iter().any(|&i| i);
        let x: Vec<f32> = cols
            .iter()
            .enumerate()
            .map(|(j, s)| {
                if s.is_instant() {
                    newest[j]
                } else {
                    recent.iter().map(|r| r[j]).sum::<f32>() / w as f32
                }
            })
            .collect();
        let k = protos.len();
        let pr = self.params.prior;
        let prior = |s: usize| -> f32 {
            match current {
                None => (-(s as f32)).exp(),
                Some(c) if s == c => pr.stay,
                Some(c) if s == c + 1 => pr.advance,
                Some(c) if s == c + 2 => pr.skip,
                Some(c) if s + 1 == c => pr.back,
                Some(_) => pr.other,
            }
        };
        let logp: Vec<f32> = (0..k)
            .map(|s| {
                protos[s].log_likelihood_where(&x, |j| instant[j] || !only_instant)
                    + prior(s).max(1e-12).ln()
            })
            .collect();
        let m = logp.iter().cloned().fold(f32::NEG_INFINITY, f32::max);
        let e: Vec<f32> = logp.iter().map(|l| (l - m).exp()).collect();
        let z: f32 = e.iter().sum();
        let mut ranked: Vec<(usize, f32)> = e.iter().map(|v| v / z).enumerate().collect();
        ranked.sort_by(|a, b| b.1.total_cmp(&a.1));
        ranked.truncate(top_k.max(1));
        Ok(ranked)
    }
}

/// Prototype standard deviations are at least this fraction of the feature's
/// overall standard deviation.
const STD_FLOOR: f32 = 0.15;

fn gripper_mid(demos: &[DemoTrace], g: usize) -> f32 {
    let (mut lo, mut hi) = (f32::INFINITY, f32::NEG_INFINITY);
    for d in demos {
        for s in &d.states {
            lo = lo.min(s[g]);
            hi = hi.max(s[g]);
        }
    }
    (lo + hi) / 2.0
}

fn speeds_of(layout: &Layout, states: &[Vec<f32>]) -> Vec<f32> {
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

fn prototypes_of(stages: &[StageTemplate]) -> std::result::Result<Vec<Prototype>, HvtsError> {
    stages
        .iter()
        .map(|s| {
            Prototype::from_signature(&s.signature).map_err(|e| {
                HvtsError::Input(format!(
                    "stage `{}` has no usable trajectory signature ({e}); build the table with the trajectory oracle (`vadf hvts plan --force`)",
                    s.name
                ))
            })
        })
        .collect()
}

#[async_trait]
impl StageOracle for TrajectoryOracle {
    fn describe(&self) -> String {
        "trajectory".into()
    }

    async fn decompose(&self, task: &TaskContext) -> Result<Vec<StageTemplate>> {
        let k = task.n_stages;
        let names: Vec<String> = match &self.params.stage_names {
            Some(n) if n.len() == k => n.clone(),
            Some(n) => {
                return Err(HvtsError::Input(format!(
                    "stage_names has {} names but n_stages = {k}",
                    n.len()
                ))
                .into())
            }
            None => (1..=k).map(|i| format!("stage_{i}")).collect(),
        };
        let (_, protos) = self.segment(&task.demos, k)?;
        let diff = Self::difficulty(&protos);
        Ok(protos
            .iter()
            .zip(names)
            .zip(diff)
            .map(|((p, name), d)| StageTemplate {
                description: format!(
                    "segment {} of the demos: {:.0}% of a demo, mean speed {:.4}, {:.1} gripper events, difficulty {:.2}",
                    name,
                    p.frac * 100.0,
                    p.mean_speed,
                    p.gripper_events,
                    d
                ),
                name,
                signature: p.to_signature(),
            })
            .collect())
    }

    async fn assign(
        &self,
        _task: &TaskContext,
        stages: &[StageTemplate],
        ranges: &BudgetRanges,
    ) -> Result<Vec<StageBudget>> {
        let protos = prototypes_of(stages)?;
        let names: Vec<String> = stages.iter().map(|s| s.name.clone()).collect();
        Ok(budgets::spread(&names, &Self::difficulty(&protos), ranges))
    }

    async fn classify(
        &self,
        stages: &[StageTemplate],
        query: &StageQuery,
        top_k: usize,
    ) -> Result<StageBelief> {
        let protos = prototypes_of(stages)?;
        let ranked = self.classify_states(&protos, &query.states, query.current_stage, top_k)?;
        Ok(StageBelief {
            ranked: ranked
                .into_iter()
                .map(|(i, p)| (stages[i].name.clone(), p))
                .collect(),
        })
    }
}
