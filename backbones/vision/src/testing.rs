//! The deterministic weights the parity fixtures are made with
//! (`rule_fill` in tools/make_vision_fixtures.py): ResNet-18's 45 MB of
//! weights are computed on both sides instead of committed.
use tch::{Kind, Tensor};

/// Parameter `index` (the reference's `named_parameters` order) called
/// `name`, of `shape`: `v_j = sin(0.7 j + 0.3 index)` in f64, then
/// `1 + 0.2 v` for a 1-D `weight`, `0.1 v` for other 1-D tensors,
/// `1.5 v / √fan_in` otherwise; f32.
pub fn rule_tensor(index: usize, name: &str, shape: &[i64]) -> Tensor {
    let n: i64 = shape.iter().product();
    let v = (Tensor::arange(n, (Kind::Double, tch::Device::Cpu)) * 0.7 + 0.3 * index as f64).sin();
    let v = if shape.len() == 1 && name.ends_with("weight") {
        v * 0.2 + 1.0
    } else if shape.len() == 1 {
        v * 0.1
    } else {
        v * (1.5 / ((n / shape[0]) as f64).sqrt())
    };
    v.view(shape).to_kind(Kind::Float)
}
