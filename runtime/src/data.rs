//! Diffusion Policy's window sampling, train/validation split and its
//! normaliser, over the `EpisodeBuffer` a `Dataset` loads.
use serde::{Deserialize, Serialize};
use vadf_api::rng::seeded;
use vadf_api::EpisodeBuffer;

use crate::error::{Result, RuntimeError};

/// A training window: `horizon` consecutive steps of one episode, possibly
/// starting before it (negative `start`) or running past its end.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Window {
    /// Episode index.
    pub episode: usize,
    /// First step, relative to the episode start.
    pub start: isize,
}

/// All windows of Diffusion Policy's `SequenceSampler`: starts run from
/// `-pad_before` to `len - horizon + pad_after`, with
/// `pad_before = n_obs_steps - 1` and `pad_after = n_action_steps - 1`.
pub fn windows(
    buffer: &EpisodeBuffer,
    episodes: &[usize],
    horizon: usize,
    pad_before: usize,
    pad_after: usize,
) -> Vec<Window> {
    let mut out = Vec::new();
    for &e in episodes {
        let len = buffer.episode_range(e).len() as isize;
        let first = -(pad_before as isize);
        let last = len - horizon as isize + pad_after as isize;
        for start in first..=last {
            out.push(Window { episode: e, start });
        }
    }
    out
}

/// Absolute step indices of a window; steps outside the episode repeat its
/// edge step (DP's padding rule).
pub fn window_steps(buffer: &EpisodeBuffer, w: Window, horizon: usize) -> Vec<usize> {
    let r = buffer.episode_range(w.episode);
    let len = r.len() as isize;
    (0..horizon as isize)
        .map(|i| r.start + (w.start + i).clamp(0, len - 1) as usize)
        .collect()
}

/// Splits episode indices into (train, validation), seeded, DP-style: a
/// fraction of episodes goes to validation, at least one when there are two or more.
pub fn split_episodes(n_episodes: usize, val_ratio: f64, seed: u64) -> (Vec<usize>, Vec<usize>) {
    use rand::seq::SliceRandom;
    let mut idx: Vec<usize> = (0..n_episodes).collect();
    let mut rng = seeded(seed);
    idx.shuffle(&mut rng);
    let mut n_val = (n_episodes as f64 * val_ratio).round() as usize;
    if val_ratio > 0.0 && n_episodes >= 2 {
        n_val = n_val.clamp(1, n_episodes - 1);
    }
    let val: Vec<usize> = idx[..n_val].to_vec();
    let mut train: Vec<usize> = idx[n_val..].to_vec();
    train.sort_unstable();
    let mut val = val;
    val.sort_unstable();
    (train, val)
}

/// Per-dimension affine map `y = x * scale + offset` to `[-1, 1]`
/// (Diffusion Policy's `LinearNormalizer`, mode "limits").
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LinearNormalizer {
    /// Multiplier per dimension.
    pub scale: Vec<f32>,
    /// Offset per dimension.
    pub offset: Vec<f32>,
}

impl LinearNormalizer {
    /// Fits "limits" mode on rows of `dim` values. A dimension whose range is
    /// below `1e-4` gets scale 1 and is centred, as DP does.
    pub fn fit_limits(data: &[f32], dim: usize) -> Result<Self> {
        if dim == 0 || data.is_empty() || data.len() % dim != 0 {
            return Err(RuntimeError::invalid(
                "normaliser data",
                format!("{} values cannot form rows of {dim}", data.len()),
            ));
        }
        let mut lo = vec![f32::INFINITY; dim];
        let mut hi = vec![f32::NEG_INFINITY; dim];
        for row in data.chunks_exact(dim) {
            for (j, &v) in row.iter().enumerate() {
                if !v.is_finite() {
                    return Err(RuntimeError::invalid(
                        "normaliser data",
                        format!("non-finite value {v} in dimension {j}"),
                    ));
                }
                lo[j] = lo[j].min(v);
                hi[j] = hi[j].max(v);
            }
        }
        let (out_min, out_max) = (-1.0f32, 1.0f32);
        let mut scale = vec![0.0; dim];
        let mut offset = vec![0.0; dim];
        for j in 0..dim {
            let range = hi[j] - lo[j];
            if range < 1e-4 {
                scale[j] = 1.0;
                offset[j] = (out_max + out_min) / 2.0 - lo[j];
            } else {
                scale[j] = (out_max - out_min) / range;
                offset[j] = out_min - scale[j] * lo[j];
            }
        }
        Ok(LinearNormalizer { scale, offset })
    }

    /// Identity map of `dim` dimensions.
    pub fn identity(dim: usize) -> Self {
        LinearNormalizer {
            scale: vec![1.0; dim],
            offset: vec![0.0; dim],
        }
    }

    /// Dimensions.
    pub fn dim(&self) -> usize {
        self.scale.len()
    }

    /// Normalises rows in place.
    pub fn normalize(&self, rows: &mut [f32]) {
        let d = self.dim();
        for (i, v) in rows.iter_mut().enumerate() {
            *v = *v * self.scale[i % d] + self.offset[i % d];
        }
    }

    /// Maps normalised rows back in place.
    pub fn unnormalize(&self, rows: &mut [f32]) {
        let d = self.dim();
        for (i, v) in rows.iter_mut().enumerate() {
            *v = (*v - self.offset[i % d]) / self.scale[i % d];
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    use vadf_api::testing::fixtures::counting_episodes as buffer;

    #[test]
    fn windows_follow_dp_padding() {
        let b = buffer(&[5, 3]);
        // horizon 4, n_obs 2 -> pad_before 1, n_action 3 -> pad_after 2
        let w = windows(&b, &[0], 4, 1, 2);
        assert_eq!(w.first().unwrap().start, -1);
        assert_eq!(w.last().unwrap().start, 3);
        assert_eq!(w.len(), 5);
        assert_eq!(window_steps(&b, w[0], 4), vec![0, 0, 1, 2]);
        assert_eq!(window_steps(&b, *w.last().unwrap(), 4), vec![3, 4, 4, 4]);
        let w1 = windows(&b, &[1], 4, 1, 2);
        assert_eq!(window_steps(&b, w1[0], 4), vec![5, 5, 6, 7]);
    }

    #[test]
    fn normalizer_limits_and_small_range() {
        let data = [0.0, 5.0, 10.0, 5.0, 5.0, 5.00001];
        let n = LinearNormalizer::fit_limits(&data, 2).unwrap();
        let mut x = data.to_vec();
        n.normalize(&mut x);
        assert!((x[0] + 1.0).abs() < 1e-6 && (x[2] - 1.0).abs() < 1e-6 && x[4].abs() < 1e-6);
        assert_eq!(n.scale[1], 1.0);
        assert!(x[1].abs() < 1e-4);
        n.unnormalize(&mut x);
        for (a, b) in x.iter().zip(data) {
            assert!((a - b).abs() < 1e-5);
        }
    }

    #[test]
    fn split_is_seeded_and_disjoint() {
        let (t1, v1) = split_episodes(10, 0.2, 7);
        let (t2, v2) = split_episodes(10, 0.2, 7);
        assert_eq!((t1.clone(), v1.clone()), (t2, v2));
        assert_eq!(v1.len(), 2);
        assert!(v1.iter().all(|v| !t1.contains(v)));
    }
}
