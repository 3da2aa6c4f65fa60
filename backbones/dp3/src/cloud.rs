//! Point-cloud preparation as DP3 does it before the encoder: an
//! axis-aligned workspace crop, then farthest-point sampling to a fixed count.
use serde::{Deserialize, Serialize};

use crate::Dp3Error;

/// An axis-aligned workspace box; points with `min <= p <= max` on every
/// axis are kept (bounds inclusive). Coordinates are the cloud's own frame
/// (robot frame, metres, before any normalisation).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Crop {
    /// Lower corner `[x, y, z]`.
    pub min: [f32; 3],
    /// Upper corner `[x, y, z]`.
    pub max: [f32; 3],
}

impl Crop {
    /// Whether `p` lies inside the box (non-finite points never do).
    pub fn contains(&self, p: &[f32; 3]) -> bool {
        (0..3).all(|i| p[i].is_finite() && p[i] >= self.min[i] && p[i] <= self.max[i])
    }

    /// Errors unless `min <= max` on every axis and all bounds are finite.
    pub fn check(&self) -> Result<(), Dp3Error> {
        for i in 0..3 {
            if !(self.min[i].is_finite() && self.max[i].is_finite()) || self.min[i] > self.max[i] {
                return Err(Dp3Error::Config {
                    key: "crop".into(),
                    message: format!(
                        "axis {i}: min {} / max {}; need finite bounds with min <= max",
                        self.min[i], self.max[i]
                    ),
                });
            }
        }
        Ok(())
    }
}

/// Keeps the finite points inside `crop` (all finite points when `None`), in order.
pub fn crop_cloud(points: &[[f32; 3]], crop: Option<&Crop>) -> Vec<[f32; 3]> {
    points
        .iter()
        .filter(|p| match crop {
            Some(c) => c.contains(p),
            None => p.iter().all(|v| v.is_finite()),
        })
        .copied()
        .collect()
}

/// Farthest-point sampling: indices of `k` points, starting from point 0
/// (deterministic, as pytorch3d's `sample_farthest_points` without a random
/// start), each next point the one farthest (squared Euclidean) from those
/// chosen so far; ties go to the lowest index. `k` is capped at
/// `points.len()`; once every distinct point is chosen, exact duplicates (or
/// point 0) may be picked again, as in pytorch3d.
pub fn farthest_point_sample(points: &[[f32; 3]], k: usize) -> Vec<usize> {
    let n = points.len();
    let k = k.min(n);
    if k == 0 {
        return Vec::new();
    }
    let mut chosen = Vec::with_capacity(k);
    let mut dist = vec![f32::INFINITY; n];
    let mut last = 0usize;
    chosen.push(0);
    while chosen.len() < k {
        let q = points[last];
        let mut best = 0usize;
        let mut best_d = f32::NEG_INFINITY;
        for (i, p) in points.iter().enumerate() {
            let d = (p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2) + (p[2] - q[2]).powi(2);
            if d < dist[i] {
                dist[i] = d;
            }
            if dist[i] > best_d {
                best_d = dist[i];
                best = i;
            }
        }
        chosen.push(best);
        last = best;
    }
    chosen
}

/// Crops a raw cloud to the workspace and farthest-point samples exactly
/// `n_points` points. A cloud with fewer points left after the crop is padded
/// by repeating its points cyclically (in FPS order), which leaves DP3's
/// max-pooled features unchanged. Errors when no point survives the crop
/// (or the cloud is empty), naming the box.
pub fn prepare_cloud(
    points: &[[f32; 3]],
    crop: Option<&Crop>,
    n_points: usize,
) -> Result<Vec<[f32; 3]>, Dp3Error> {
    let kept = crop_cloud(points, crop);
    if kept.is_empty() {
        return Err(Dp3Error::EmptyCloud {
            raw: points.len(),
            crop: crop.copied(),
        });
    }
    let idx = farthest_point_sample(&kept, n_points);
    Ok((0..n_points).map(|i| kept[idx[i % idx.len()]]).collect())
}
