//! Small, deterministic values tests need: policy dims, a build context,
//! synthetic episodes, observations and observation batches.
use std::path::PathBuf;

use rand::Rng as _;
use tch::{Device, Kind, Tensor};

use crate::rng::seeded;
use crate::{BuildContext, EpisodeBuffer, ObsBatch, Observation, PolicyDims, Registry, RgbFrame};

/// Low-dimensional policy dims: 2 observation steps, `min(8, horizon - 1)`
/// executed actions, no images, no point clouds. Override fields with
/// struct update syntax: `PolicyDims { n_points: Some(64), ..dims(9, 4, 4) }`.
pub fn dims(state_dim: usize, action_dim: usize, horizon: usize) -> PolicyDims {
    PolicyDims {
        state_dim,
        action_dim,
        horizon,
        n_obs_steps: 2,
        n_action_steps: horizon.saturating_sub(1).clamp(1, 8),
        image_size: None,
        n_points: None,
        state_indices: None,
    }
}

/// A context on the CPU, for config file `<inline>`, key `test`, seed 0;
/// change them with [`BuildContext::with_file`], [`BuildContext::with_key`]
/// and [`BuildContext::with_seed`].
pub fn context(registry: &Registry, policy: PolicyDims) -> BuildContext<'_> {
    BuildContext {
        registry,
        policy,
        device: Device::Cpu,
        file: PathBuf::from("<inline>"),
        key: "test".into(),
        seed: 0,
    }
}

impl BuildContext<'_> {
    /// The same context for config file `file` (relative paths resolve against its folder).
    pub fn with_file(self, file: impl Into<PathBuf>) -> Self {
        BuildContext {
            file: file.into(),
            ..self
        }
    }

    /// The same context for the table at dotted key `key`.
    pub fn with_key(self, key: impl Into<String>) -> Self {
        BuildContext {
            key: key.into(),
            ..self
        }
    }

    /// The same context with run seed `seed`.
    pub fn with_seed(self, seed: u64) -> Self {
        BuildContext { seed, ..self }
    }
}

/// Episodes of the given lengths with smooth, distinct values (episode `e`,
/// step `t`, column `j` is `sin(0.3 t + j) + e`), one frame per step when
/// `frame_size` (`[height, width]`) is given.
pub fn episodes(
    state_dim: usize,
    action_dim: usize,
    lens: &[usize],
    frame_size: Option<[u32; 2]>,
) -> EpisodeBuffer {
    let row = |e: usize, t: usize, n: usize| -> Vec<f32> {
        (0..n)
            .map(|j| (0.3 * t as f32 + j as f32).sin() + e as f32)
            .collect()
    };
    let mut b = EpisodeBuffer {
        state_dim,
        action_dim,
        ..Default::default()
    };
    let mut frames = Vec::new();
    for (e, &len) in lens.iter().enumerate() {
        for t in 0..len {
            b.state.extend(row(e, t, state_dim));
            b.action.extend(row(e, t + 1, action_dim));
            if let Some([h, w]) = frame_size {
                frames.push(frame(w, h, (e * 31 + t * 7) as u8));
            }
        }
        b.episode_ends.push(b.state.len() / state_dim.max(1));
    }
    if frame_size.is_some() {
        b.frames = Some(frames);
    }
    b
}

/// One-dimensional episodes of the given lengths whose state and action at
/// every step is the running step count (1, 2, 3... across episodes), so a
/// window's values say which steps it took.
pub fn counting_episodes(lens: &[usize]) -> EpisodeBuffer {
    let mut b = EpisodeBuffer {
        state_dim: 1,
        action_dim: 1,
        ..Default::default()
    };
    let mut t = 0.0;
    for &l in lens {
        let rows: Vec<Vec<f32>> = (0..l)
            .map(|_| {
                t += 1.0;
                vec![t]
            })
            .collect();
        b.push_episode(&rows, &rows)
            .expect("rows of one value match dims of 1");
    }
    b
}

/// A `width` x `height` frame filled with `value`.
pub fn frame(width: u32, height: u32, value: u8) -> RgbFrame {
    RgbFrame {
        width,
        height,
        data: vec![value; width as usize * height as usize * 3],
    }
}

/// An observation of `state_dim` values drawn from `seed` in `[-1, 1]`,
/// with a frame when `frame_size` (`[height, width]`) is given.
pub fn observation(state_dim: usize, frame_size: Option<[u32; 2]>, seed: u64) -> Observation {
    Observation {
        state: uniform(state_dim, seed),
        image: frame_size.map(|[h, w]| frame(w, h, (seed % 251) as u8)),
        points: None,
    }
}

/// A batch of `batch` observation windows shaped as `dims` says (state, and
/// images or point clouds when `dims` has them), values drawn from `seed`.
pub fn obs_batch(dims: &PolicyDims, batch: usize, device: Device, seed: u64) -> ObsBatch {
    let (b, to) = (batch as i64, dims.n_obs_steps as i64);
    ObsBatch {
        state: tensor(&[b, to, dims.state_dim as i64], seed, device),
        image: dims
            .image_size
            .map(|[h, w]| (tensor(&[b, to, 3, h as i64, w as i64], seed ^ 1, device) + 1.0) / 2.0),
        points: dims
            .n_points
            .map(|n| tensor(&[b, to, n as i64, 3], seed ^ 2, device)),
    }
}

/// A float tensor of `shape` with values drawn from `seed` in `[-1, 1]`
/// (not from torch's global generator, so tests running in parallel agree).
pub fn tensor(shape: &[i64], seed: u64, device: Device) -> Tensor {
    let n: i64 = shape.iter().product();
    Tensor::from_slice(&uniform(n.max(0) as usize, seed))
        .view(shape)
        .to_kind(Kind::Float)
        .to_device(device)
}

fn uniform(n: usize, seed: u64) -> Vec<f32> {
    let mut rng = seeded(seed);
    (0..n).map(|_| rng.random_range(-1.0f32..=1.0)).collect()
}
