//! The `trajectory` stage oracle: VLM-free and offline. It segments
//! demonstrations into K stages from their state signals (gripper events,
//! speed, signed velocity, curvature), gives budgets from measured stage
//! difficulty, and recognises the current stage online by the nearest stage
//! prototype under a forward-progress prior.
//!
//! Segmentation: per-step features are standardised over all demos, and each
//! demo is split into K contiguous segments by dynamic programming that
//! minimises the within-segment squared deviation (piecewise-constant fit),
//! with a minimum segment length. Segment k of every demo forms stage k's
//! prototype: per-feature mean and standard deviation in raw units, stored in
//! the stage template's `signature` (so a table read from disk classifies on
//! its own; layout in [`Prototype`]).
use serde::{Deserialize, Serialize};
use vadf_api::{
    async_trait, BudgetRanges, BuildContext, DemoTrace, Result, StageBelief, StageBudget,
    StageOracle, StageQuery, StageTemplate, TaskContext,
};

use crate::{budgets, HvtsError};

/// A per-step demonstration signal.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Feature {
    /// The gripper state value (one column).
    Gripper,
    /// Log speed of the position dims (one column; see [`SPEED_FLOOR`]).
    Speed,
    /// Signed velocity of each position dim (one column per dim).
    Velocity,
    /// Turning angle of the velocity direction, radians (one column).
    Curvature,
}

impl Feature {
    fn code(self) -> f32 {
        match self {
            Feature::Gripper => 1.0,
            Feature::Speed => 2.0,
            Feature::Velocity => 3.0,
            Feature::Curvature => 4.0,
        }
    }
    fn from_code(c: f32) -> Option<Self> {
        match c as i32 {
            1 => Some(Feature::Gripper),
            2 => Some(Feature::Speed),
            3 => Some(Feature::Velocity),
            4 => Some(Feature::Curvature),
            _ => None,
        }
    }
    fn default_weight(self) -> f32 {
        match self {
            Feature::Gripper => 2.0,
            Feature::Speed => 1.0,
            Feature::Velocity => 0.5,
            Feature::Curvature => 0.25,
        }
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
    /// Signals used, in this order (default: gripper, speed, velocity, curvature).
    #[serde(default = "default_features")]
    pub features: Vec<Feature>,
    /// Per-feature weights in segmentation and classification, same order as
    /// `features` (default: gripper 2, speed 1, velocity 0.5, curvature 0.25).
    #[serde(default)]
    pub weights: Option<Vec<f32>>,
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
            gripper_dim: None,
            position_dims: None,
            smooth: default_smooth(),
            min_stage_frac: default_min_stage_frac(),
            stage_names: None,
            prior: ProgressPrior::default(),
        }
    }
}

fn check(ctx: &BuildContext, p: &TrajectoryParams) -> Result<()> {
    if p.features.is_empty() {
        return Err(ctx.config_error(
            "features",
            "empty; choose from gripper, speed, velocity, curvature",
        ));
    }
    if let Some(w) = &p.weights {
        if w.len() != p.features.len() {
            return Err(ctx.config_error(
                "weights",
                format!(
                    "{} weights for {} features; give one per feature",
                    w.len(),
                    p.features.len()
                ),
            ));
        }
        if w.iter().any(|x| !(x.is_finite() && *x >= 0.0)) {
            return Err(ctx.config_error("weights", "weights must be finite and >= 0"));
        }
    }
    ctx.check_range("smooth", p.smooth, 1, 100)?;
    ctx.check_range("min_stage_frac", p.min_stage_frac, 0.0, 0.5)?;
    let pr = p.prior;
    for (k, v) in [
        ("stay", pr.stay),
        ("advance", pr.advance),
        ("skip", pr.skip),
        ("back", pr.back),
        ("other", pr.other),
    ] {
        if !(v.is_finite() && v >= 0.0) {
            return Err(ctx.config_error(&format!("prior.{k}"), "must be finite and >= 0"));
        }
    }
    if let Some(n) = &p.stage_names {
        for s in n {
            if crate::repair::normalise_name(s) != *s || s.is_empty() {
                return Err(ctx.config_error(
                    "stage_names",
                    format!("`{s}`: names are lowercase words joined by underscores"),
                ));
            }
        }
    }
    Ok(())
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
/// `[1 (version), gripper_dim or -1, n_pos, pos dims.., n_feat, feature codes..,
/// smooth, n_cols, weights.., means.., stds.., mean_speed, gripper_events, frac]`.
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

/// Which state dims and features make a feature vector.
#[derive(Debug, Clone, PartialEq)]
pub struct Layout {
    /// Gripper state index.
    pub gripper_dim: Option<usize>,
    /// Position state indices.
    pub position_dims: Vec<usize>,
    /// Features in column order.
    pub features: Vec<Feature>,
    /// Velocity smoothing window.
    pub smooth: usize,
}

impl Layout {
    /// Number of feature columns.
    pub fn n_cols(&self) -> usize {
        self.features
            .iter()
            .map(|f| match f {
                Feature::Velocity => self.position_dims.len(),
                Feature::Gripper => usize::from(self.gripper_dim.is_some()),
                _ => 1,
            })
            .sum()
    }

    /// Per-step feature rows of a state sequence.
    pub fn features_of(&self, states: &[Vec<f32>]) -> Vec<Vec<f32>> {
        let t = states.len();
        if t == 0 {
            return Vec::new();
        }
        let p = self.position_dims.len();
        let pos: Vec<Vec<f32>> = states
            .iter()
            .map(|s| {
                self.position_dims
                    .iter()
                    .map(|&d| s.get(d).copied().unwrap_or(0.0))
                    .collect()
            })
            .collect();
        // Central differences, then a centred moving average.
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
        let h = self.smooth / 2;
        let vel: Vec<Vec<f32>> = (0..t)
            .map(|i| {
                let lo = i.saturating_sub(h);
                let hi = (i + h + 1).min(t);
                let n = (hi - lo) as f32;
                (0..p)
                    .map(|j| raw_vel[lo..hi].iter().map(|v| v[j]).sum::<f32>() / n)
                    .collect()
            })
            .collect();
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
        (0..t)
            .map(|i| {
                let mut row = Vec::with_capacity(self.n_cols());
                for f in &self.features {
                    match f {
                        Feature::Gripper => {
                            if let Some(g) = self.gripper_dim {
                                row.push(states[i].get(g).copied().unwrap_or(0.0));
                            }
                        }
                        Feature::Speed => row.push((speed[i] + SPEED_FLOOR).ln()),
                        Feature::Velocity => row.extend_from_slice(&vel[i]),
                        Feature::Curvature => row.push(curv[i]),
                    }
                }
                row
            })
            .collect()
    }
}

impl Prototype {
    /// Encodes into a signature vector.
    pub fn to_signature(&self) -> Vec<f32> {
        let l = &self.layout;
        let mut s = vec![1.0, l.gripper_dim.map(|g| g as f32).unwrap_or(-1.0)];
        s.push(l.position_dims.len() as f32);
        s.extend(l.position_dims.iter().map(|&d| d as f32));
        s.push(l.features.len() as f32);
        s.extend(l.features.iter().map(|f| f.code()));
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
        if version != 1.0 {
            return Err(format!(
                "signature version {version} is not 1; re-plan the table with the trajectory oracle"
            ));
        }
        let g = next("gripper_dim")?;
        let gripper_dim = (g >= 0.0).then_some(g as usize);
        let n_pos = next("n_pos")? as usize;
        let mut position_dims = Vec::new();
        for _ in 0..n_pos {
            position_dims.push(next("position dims")? as usize);
        }
        let n_feat = next("n_feat")? as usize;
        let mut features = Vec::new();
        for _ in 0..n_feat {
            let c = next("features")?;
            features
                .push(Feature::from_code(c).ok_or_else(|| format!("unknown feature code {c}"))?);
        }
        let smooth = next("smooth")? as usize;
        let n_cols = next("n_cols")? as usize;
        let layout = Layout {
            gripper_dim,
            position_dims,
            features,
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
        let mut ll = 0.0;
        for j in 0..self.mean.len().min(x.len()) {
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
        let gripper_dim = match self.params.gripper_dim {
            Some(g) if g >= dim => {
                return Err(HvtsError::Input(format!(
                    "gripper_dim = {g} but states have {dim} values"
                )))
            }
            Some(g) => Some(g),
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
            Some(p) => {
                if let Some(&bad) = p.iter().find(|&&d| d >= dim) {
                    return Err(HvtsError::Input(format!(
                        "position_dims contains {bad} but states have {dim} values"
                    )));
                }
                p.clone()
            }
            None => (0..dim).filter(|&d| Some(d) != gripper_dim).collect(),
        };
        Ok(Layout {
            gripper_dim,
            position_dims,
            features: self.params.features.clone(),
            smooth: self.params.smooth,
        })
    }

    fn column_weights(&self, layout: &Layout) -> Vec<f32> {
        let mut w = Vec::new();
        for (i, f) in layout.features.iter().enumerate() {
            let wf = self
                .params
                .weights
                .as_ref()
                .map(|w| w[i])
                .unwrap_or(f.default_weight());
            let n = match f {
                Feature::Velocity => layout.position_dims.len(),
                Feature::Gripper => usize::from(layout.gripper_dim.is_some()),
                _ => 1,
            };
            // Velocity's weight is shared by its columns.
            let per = if n > 0 && *f == Feature::Velocity {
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
                    v.sqrt().max(0.15 * sd[j] as f32).max(1e-6)
                })
                .collect();
            let mut mean_speed = 0.0;
            let mut events = 0.0;
            let mut frac = 0.0;
            for (d, l) in demos.iter().zip(&labels) {
                let idx: Vec<usize> = (0..l.len()).filter(|&t| l[t] == s).collect();
                frac += idx.len() as f32 / l.len() as f32 / demos.len() as f32;
                if let Some(g) = layout.gripper_dim {
                    let mid = gripper_mid(demos, g);
                    for w in idx.windows(2) {
                        if (d.states[w[0]][g] > mid) != (d.states[w[1]][g] > mid) {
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
            let mut col = 0;
            for f in &p.layout.features {
                match f {
                    Feature::Curvature => return p.mean[col],
                    Feature::Velocity => col += p.layout.position_dims.len(),
                    Feature::Gripper => col += usize::from(p.layout.gripper_dim.is_some()),
                    Feature::Speed => col += 1,
                }
            }
            0.0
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
        let need = layout
            .position_dims
            .iter()
            .chain(layout.gripper_dim.iter())
            .max()
            .copied()
            .unwrap_or(0);
        if states.iter().any(|s| s.len() <= need) {
            return Err(HvtsError::Input(format!(
                "query states have {} values but the table's layout reads dim {need}",
                states[0].len()
            )));
        }
        let rows = layout.features_of(states);
        // Summarise the newest part of the buffer (the smoothing window).
        let w = layout.smooth.max(1).min(rows.len());
        let recent = &rows[rows.len() - w..];
        let c = layout.n_cols();
        let x: Vec<f32> = (0..c)
            .map(|j| recent.iter().map(|r| r[j]).sum::<f32>() / w as f32)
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
            .map(|s| protos[s].log_likelihood(&x) + prior(s).max(1e-12).ln())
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
        features: vec![Feature::Velocity],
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
