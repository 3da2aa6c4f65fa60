//! Segmentation: each demo split into K contiguous stages by dynamic
//! programming over standardised, weighted features, and the stages'
//! prototypes and difficulty.
use vadf_api::{DemoTrace, Result};

use super::layout::{column_weights, layout_for, speeds_of, Layout, Signal};
use super::params::TrajectoryParams;
use super::prototype::Prototype;
use crate::error::HvtsError;

/// Segments `demos` into `k` stages: per-demo labels and the per-stage prototypes.
pub(super) fn segment(
    params: &TrajectoryParams,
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
    let layout = layout_for(params, demos)?;
    let weights = column_weights(params, &layout);
    let feats: Vec<Vec<Vec<f32>>> = demos
        .iter()
        .map(|d| layout.features_of(&d.states))
        .collect();
    let c = layout.n_cols();
    let (mu, sd) = standardisation(&feats, c);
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
        let min_len = ((f.len() as f32 * params.min_stage_frac) as usize).max(1);
        let starts = segment_rows(&z, k, min_len).ok_or_else(|| {
            HvtsError::Input(format!(
                "demo {i} has {} steps, too few for {k} stages of at least {min_len} steps",
                f.len()
            ))
        })?;
        labels.push(labels_from_starts(&starts, f.len()));
    }
    // Prototypes in raw units.
    let protos = (0..k)
        .map(|s| {
            let (mean, std) = stage_stats(s, &feats, &labels, &sd);
            let (mean_speed, gripper_events, frac) = stage_measures(s, demos, &labels, &layout);
            Prototype {
                layout: layout.clone(),
                weights: weights.clone(),
                mean,
                std,
                mean_speed,
                gripper_events,
                frac,
            }
        })
        .collect();
    Ok((labels, protos))
}

/// Per-column mean and standard deviation over every step of every demo.
fn standardisation(feats: &[Vec<Vec<f32>>], c: usize) -> (Vec<f64>, Vec<f64>) {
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
    (mu, sd)
}

/// Stage `s`'s per-column mean and (floored) standard deviation over the
/// rows labelled `s`; `sd` is the overall standard deviation.
fn stage_stats(
    s: usize,
    feats: &[Vec<Vec<f32>>],
    labels: &[Vec<usize>],
    sd: &[f64],
) -> (Vec<f32>, Vec<f32>) {
    let c = sd.len();
    let rows: Vec<&Vec<f32>> = feats
        .iter()
        .zip(labels)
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
    (mean, std)
}

/// Stage `s`'s difficulty measures over the demos: mean speed, gripper
/// events per demo and the mean fraction of a demo it lasts.
fn stage_measures(
    s: usize,
    demos: &[DemoTrace],
    labels: &[Vec<usize>],
    layout: &Layout,
) -> (f32, f32, f32) {
    let mut mean_speed = 0.0;
    let mut events = 0.0;
    let mut frac = 0.0;
    for (d, l) in demos.iter().zip(labels) {
        let idx: Vec<usize> = (0..l.len()).filter(|&t| l[t] == s).collect();
        frac += idx.len() as f32 / l.len() as f32 / demos.len() as f32;
        if let Some(g) = layout.gripper_dim {
            // A crossing between steps t and t + 1 belongs to step t's
            // stage (the stage that closes or opens the gripper, also
            // when the crossing ends it).
            let mid = gripper_mid(demos, g);
            for &t in &idx {
                if t + 1 < d.states.len() && (d.states[t][g] > mid) != (d.states[t + 1][g] > mid) {
                    events += 1.0 / demos.len() as f32;
                }
            }
        }
        let speeds = speeds_of(layout, &d.states);
        mean_speed += idx.iter().map(|&t| speeds[t]).sum::<f32>()
            / idx.len().max(1) as f32
            / demos.len() as f32;
    }
    (mean_speed, events, frac)
}

/// Difficulty scores of stages (higher = harder): slow stages and
/// stages with gripper events are precise; curvy ones slightly harder.
pub(super) fn difficulty(protos: &[Prototype]) -> Vec<f64> {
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
