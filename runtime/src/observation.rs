//! The one path from observations to the denoiser's input tensors, shared by
//! training batches (rows of an `EpisodeBuffer`) and inference (a robot's
//! observation history): states normalised, images HWC u8 → CHW f32 in
//! `[0, 1]`, point clouds flattened to `[N, 3]`, all shaped
//! `[B, n_obs_steps, ...]`.
use tch::{Device, Tensor};
use vadf_api::{ObsBatch, PointCloud, PolicyDims, RgbFrame};

use crate::data::LinearNormalizer;
use crate::error::{Result, RuntimeError};

/// One observation step as the builder takes it.
#[derive(Debug, Clone, Copy)]
pub struct ObsStep<'a> {
    /// Low-dimensional state.
    pub state: &'a [f32],
    /// Camera frame, when the source has one.
    pub image: Option<&'a RgbFrame>,
    /// Point cloud, when the source has one.
    pub points: Option<&'a PointCloud>,
}

/// Accumulates `batch × n_obs_steps` steps, then makes the [`ObsBatch`].
pub struct ObsBatchBuilder<'a> {
    dims: &'a PolicyDims,
    batch: usize,
    state: Vec<f32>,
    image: Vec<f32>,
    points: Vec<f32>,
    steps: usize,
}

impl<'a> ObsBatchBuilder<'a> {
    /// A builder for `batch` samples of `dims.n_obs_steps` steps each.
    pub fn new(dims: &'a PolicyDims, batch: usize) -> Self {
        let n = batch * dims.n_obs_steps;
        let px = dims.image_size.map_or(0, |[h, w]| 3 * (h * w) as usize);
        ObsBatchBuilder {
            dims,
            batch,
            state: Vec::with_capacity(n * dims.state_dim),
            image: Vec::with_capacity(n * px),
            points: Vec::with_capacity(n * dims.n_points.unwrap_or(0) * 3),
            steps: 0,
        }
    }

    /// Adds the next step (sample-major, oldest step first). `what` names the
    /// step in errors ("observation 2", "step 417 of the dataset").
    pub fn push(&mut self, what: &dyn Fn() -> String, step: ObsStep<'_>) -> Result<()> {
        let d = self.dims;
        if !d.takes_source_state(step.state.len()) {
            return Err(RuntimeError::Shape {
                what: format!("{} state", what()),
                expected: d.source_state_needs(),
                found: format!("[{}]", step.state.len()),
            });
        }
        let start = self.state.len();
        d.push_policy_state(step.state, &mut self.state);
        if let Some(j) = self.state[start..].iter().position(|v| !v.is_finite()) {
            let source = d.state_indices.as_ref().map_or(j, |ix| ix[j]);
            return Err(RuntimeError::Observation(format!(
                "state[{source}] of {} is {}",
                what(),
                step.state[source]
            )));
        }
        if let Some([h, w]) = d.image_size {
            let f = step.image.ok_or_else(|| {
                RuntimeError::Observation(format!(
                    "{} has no image; the policy uses images (policy.image_size is set)",
                    what()
                ))
            })?;
            if f.height != h || f.width != w || f.data.len() != 3 * (h * w) as usize {
                return Err(RuntimeError::Shape {
                    what: format!("{} image", what()),
                    expected: format!("{h}x{w} RGB (policy.image_size)"),
                    found: format!("{}x{}, {} bytes", f.height, f.width, f.data.len()),
                });
            }
            for c in 0..3 {
                self.image
                    .extend(f.data.iter().skip(c).step_by(3).map(|&v| v as f32 / 255.0));
            }
        }
        if let Some(n) = d.n_points {
            let c = step.points.ok_or_else(|| {
                RuntimeError::Observation(format!(
                    "{} has no point cloud; the policy uses points (policy.n_points is set)",
                    what()
                ))
            })?;
            if c.points.len() != n {
                return Err(RuntimeError::Shape {
                    what: format!("{} point cloud", what()),
                    expected: format!("{n} points (policy.n_points)"),
                    found: format!("{} points", c.points.len()),
                });
            }
            self.points.extend(c.points.iter().flatten());
        }
        self.steps += 1;
        Ok(())
    }

    /// The normalised batch on `device`; every sample must have all its steps.
    pub fn finish(mut self, obs_normalizer: &LinearNormalizer, device: Device) -> Result<ObsBatch> {
        let d = self.dims;
        let (b, no) = (self.batch as i64, d.n_obs_steps as i64);
        if self.steps != self.batch * d.n_obs_steps {
            return Err(RuntimeError::Observation(format!(
                "{} observation steps for a batch of {} × {} steps",
                self.steps, self.batch, d.n_obs_steps
            )));
        }
        obs_normalizer.normalize(&mut self.state);
        let tensor = |v: &[f32], shape: &[i64]| Tensor::from_slice(v).view(shape).to_device(device);
        Ok(ObsBatch {
            state: tensor(&self.state, &[b, no, d.state_dim as i64]),
            image: d
                .image_size
                .map(|[h, w]| tensor(&self.image, &[b, no, 3, h as i64, w as i64])),
            points: d
                .n_points
                .map(|n| tensor(&self.points, &[b, no, n as i64, 3])),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn dims(image: bool, points: bool) -> PolicyDims {
        PolicyDims {
            state_dim: 2,
            action_dim: 1,
            horizon: 4,
            n_obs_steps: 2,
            n_action_steps: 2,
            image_size: image.then_some([1, 2]),
            n_points: points.then_some(2),
            state_indices: None,
        }
    }

    #[test]
    fn images_become_chw_in_unit_range_and_points_flatten() {
        let d = dims(true, true);
        let frame = RgbFrame {
            width: 2,
            height: 1,
            data: vec![255, 0, 51, 0, 255, 102],
        };
        let cloud = PointCloud {
            points: vec![[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]],
        };
        let mut b = ObsBatchBuilder::new(&d, 1);
        for _ in 0..2 {
            let step = ObsStep {
                state: &[0.5, -1.0],
                image: Some(&frame),
                points: Some(&cloud),
            };
            b.push(&|| "obs".into(), step).unwrap();
        }
        let batch = b
            .finish(&LinearNormalizer::identity(2), Device::Cpu)
            .unwrap();
        assert_eq!(batch.state.size(), [1, 2, 2]);
        let img = batch.image.unwrap();
        assert_eq!(img.size(), [1, 2, 3, 1, 2]);
        let px: Vec<f32> = Vec::try_from(img.get(0).get(0).view([-1])).unwrap();
        assert_eq!(px, [1.0, 0.0, 0.0, 1.0, 0.2, 0.4]);
        let pts = batch.points.unwrap();
        assert_eq!(pts.size(), [1, 2, 2, 3]);
        assert_eq!(pts.double_value(&[0, 1, 1, 2]), 6.0);
    }

    #[test]
    fn missing_or_misshapen_inputs_are_named_errors() {
        let d = dims(true, false);
        let mut b = ObsBatchBuilder::new(&d, 1);
        let step = ObsStep {
            state: &[0.0, 0.0],
            image: None,
            points: None,
        };
        let e = b.push(&|| "observation 0".into(), step).unwrap_err();
        assert!(e.to_string().contains("observation 0 has no image"), "{e}");
        let step = ObsStep {
            state: &[0.0],
            image: None,
            points: None,
        };
        let e = b.push(&|| "observation 1".into(), step).unwrap_err();
        assert!(e.to_string().contains("observation 1 state"), "{e}");
        let step = ObsStep {
            state: &[f32::NAN, 0.0],
            image: None,
            points: None,
        };
        let e = b.push(&|| "observation 2".into(), step).unwrap_err();
        assert!(
            e.to_string().contains("state[0] of observation 2 is NaN"),
            "{e}"
        );
        let e = ObsBatchBuilder::new(&dims(false, false), 2)
            .finish(&LinearNormalizer::identity(2), Device::Cpu)
            .unwrap_err();
        assert!(e.to_string().contains("0 observation steps"), "{e}");
    }

    #[test]
    fn state_indices_pick_the_policys_entries_of_the_source_state() {
        let mut d = dims(false, false);
        d.state_indices = Some(vec![3, 1]);
        let mut b = ObsBatchBuilder::new(&d, 1);
        for row in [
            [0.0, 1.0, f32::NAN, 3.0, 4.0],
            [10.0, 11.0, 12.0, 13.0, 14.0],
        ] {
            // a NaN the policy does not see is no error
            let step = ObsStep {
                state: &row,
                image: None,
                points: None,
            };
            b.push(&|| "obs".into(), step).unwrap();
        }
        let batch = b
            .finish(&LinearNormalizer::identity(2), Device::Cpu)
            .unwrap();
        let v: Vec<f32> = Vec::try_from(batch.state.view([-1])).unwrap();
        assert_eq!(v, [3.0, 1.0, 13.0, 11.0]);
        let mut b = ObsBatchBuilder::new(&d, 1);
        let step = ObsStep {
            state: &[0.0, 1.0, 2.0],
            image: None,
            points: None,
        };
        let e = b
            .push(&|| "observation 4".into(), step)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("observation 4 state")
                && e.contains("more than 3 entries (policy.state_indices)"),
            "{e}"
        );
    }
}
