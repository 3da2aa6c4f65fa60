//! The crops of the reference encoders, on `[N, C, H, W]` images:
//! torchvision's `CenterCrop` (eval, both), robomimic's `CropRandomizer`
//! (DP at train: one position per image) and torchvision's `RandomCrop`
//! (LeRobot at train: one position for the whole batch).
use tch::{Kind, Tensor};

use crate::VisionError;

/// How a training crop picks its position.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RandomCrop {
    /// A position per image, `⌊U·(H − h)⌋` (robomimic's `sample_random_image_crops`).
    PerImage,
    /// One position for the batch, uniform in `0..=H − h` (torchvision's
    /// `RandomCrop` applied to a batched tensor).
    PerBatch,
}

/// A crop of `[h, w]` pixels.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Crop {
    /// Output height and width.
    pub size: [i64; 2],
    /// The position rule at training time.
    pub random: RandomCrop,
}

fn check(x: &Tensor, size: [i64; 2]) -> Result<(i64, i64), VisionError> {
    let s = x.size();
    if s.len() != 4 || s[2] < size[0] || s[3] < size[1] {
        return Err(VisionError::Shape {
            tensor: "image",
            expected: format!(
                "[N, C, H, W] with H >= {} and W >= {} (the crop)",
                size[0], size[1]
            ),
            found: format!("{s:?}"),
        });
    }
    Ok((s[2], s[3]))
}

impl Crop {
    /// Centre crop at evaluation, random at training.
    pub fn apply(&self, x: &Tensor, train: bool) -> Result<Tensor, VisionError> {
        if train {
            self.random(x)
        } else {
            self.centre(x)
        }
    }

    /// torchvision's `center_crop`: the top-left corner at
    /// `round((H − h) / 2)`, Python's round (ties to even).
    pub fn centre(&self, x: &Tensor) -> Result<Tensor, VisionError> {
        let (h, w) = check(x, self.size)?;
        let top = ((h - self.size[0]) as f64 / 2.0).round_ties_even() as i64;
        let left = ((w - self.size[1]) as f64 / 2.0).round_ties_even() as i64;
        Ok(x.f_narrow(2, top, self.size[0])?
            .f_narrow(3, left, self.size[1])?)
    }

    /// A random crop, drawn from torch's global generator.
    pub fn random(&self, x: &Tensor) -> Result<Tensor, VisionError> {
        let (h, w) = check(x, self.size)?;
        let (mh, mw) = (h - self.size[0], w - self.size[1]);
        match self.random {
            RandomCrop::PerBatch => {
                let draw = |m: i64| -> Result<i64, VisionError> {
                    Ok(
                        Tensor::f_randint(m + 1, [1], (Kind::Int64, tch::Device::Cpu))?
                            .int64_value(&[0]),
                    )
                };
                let (top, left) = (draw(mh)?, draw(mw)?);
                Ok(x.f_narrow(2, top, self.size[0])?
                    .f_narrow(3, left, self.size[1])?)
            }
            RandomCrop::PerImage => {
                let n = x.size()[0];
                let u = Tensor::f_rand([n, 2], (Kind::Float, tch::Device::Cpu))?;
                let scale = Tensor::from_slice(&[mh as f32, mw as f32]).view([1, 2]);
                let pos: Vec<i64> = Vec::try_from((u * scale).to_kind(Kind::Int64).view([-1]))?;
                let crops = (0..n as usize)
                    .map(|i| {
                        Ok(x.f_get(i as i64)?
                            .f_narrow(1, pos[2 * i], self.size[0])?
                            .f_narrow(2, pos[2 * i + 1], self.size[1])?)
                    })
                    .collect::<Result<Vec<_>, VisionError>>()?;
                Ok(Tensor::f_stack(&crops, 0)?)
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ramp(n: i64, h: i64, w: i64) -> Tensor {
        Tensor::arange(n * h * w, (Kind::Float, tch::Device::Cpu)).view([n, 1, h, w])
    }

    #[test]
    fn centre_crop_rounds_like_torchvision() {
        // (5 - 2) / 2 = 1.5 rounds to 2 (ties to even); (6 - 2) / 2 = 2
        let c = Crop {
            size: [2, 2],
            random: RandomCrop::PerImage,
        };
        let out = c.centre(&ramp(1, 5, 6)).unwrap();
        assert_eq!(out.size(), [1, 1, 2, 2]);
        assert_eq!(out.double_value(&[0, 0, 0, 0]), (2 * 6 + 2) as f64);
        let c = Crop {
            size: [2, 2],
            random: RandomCrop::PerImage,
        };
        let out = c.centre(&ramp(1, 4, 7)).unwrap();
        // (4 - 2) / 2 = 1; (7 - 2) / 2 = 2.5 rounds to 2
        assert_eq!(out.double_value(&[0, 0, 0, 0]), (7 + 2) as f64);
    }

    #[test]
    fn random_crops_stay_inside_and_differ_per_image_or_per_batch() {
        tch::manual_seed(3);
        let x = ramp(64, 8, 8);
        for rule in [RandomCrop::PerImage, RandomCrop::PerBatch] {
            let c = Crop {
                size: [5, 5],
                random: rule,
            };
            let out = c.random(&x).unwrap();
            assert_eq!(out.size(), [64, 1, 5, 5]);
            // the top-left value tells each image's crop position
            let corners: Vec<f64> = (0..64)
                .map(|i| out.double_value(&[i, 0, 0, 0]) - (i * 64) as f64)
                .collect();
            for &c in &corners {
                let (top, left) = ((c / 8.0).floor(), c % 8.0);
                assert!(top <= 3.0 && left <= 3.0, "corner {c} outside");
            }
            let distinct = corners.iter().any(|&c| c != corners[0]);
            assert_eq!(distinct, rule == RandomCrop::PerImage, "{rule:?}");
        }
    }

    #[test]
    fn a_crop_larger_than_the_image_is_refused() {
        let c = Crop {
            size: [9, 4],
            random: RandomCrop::PerBatch,
        };
        let e = c.apply(&ramp(1, 8, 8), true).unwrap_err().to_string();
        assert!(e.contains("H >= 9"), "{e}");
    }
}
