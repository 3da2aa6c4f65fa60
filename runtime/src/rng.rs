//! Gaussian tensors from the seeded ChaCha8 generator (never torch's global
//! RNG), so training and inference are reproducible and resumable.
use rand_distr::{Distribution, StandardNormal};
use tch::{Device, Tensor};
use vadf_api::rng::Rng;

/// Standard-normal tensor of `shape` drawn from `rng` (f32, row-major).
pub fn randn(rng: &mut Rng, shape: &[i64], device: Device) -> Tensor {
    let n: i64 = shape.iter().product();
    let v: Vec<f32> = (0..n).map(|_| StandardNormal.sample(rng)).collect();
    Tensor::from_slice(&v).view(shape).to_device(device)
}
