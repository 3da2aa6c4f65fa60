//! The vision parity fixtures (tests/fixtures/parity/vision_encoders.*,
//! made by tools/make_vision_fixtures.py) and the deterministic weights
//! they are made with (`rule_fill` there): ResNet-18's 45 MB of weights are
//! computed on both sides instead of committed.
use std::path::PathBuf;

use serde_json::Value;
use tch::{Kind, Tensor};

/// The fixture: its JSON (names, shapes, settings) and its tensors
/// (frames, inputs, the references' outputs).
pub fn read_fixture() -> (Value, Vec<(String, Tensor)>) {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../tests/fixtures/parity");
    let text = std::fs::read_to_string(dir.join("vision_encoders.json"))
        .expect("tests/fixtures/parity/vision_encoders.json");
    let meta = serde_json::from_str(&text).expect("the fixture's JSON");
    let tensors = Tensor::read_safetensors(dir.join("vision_encoders.safetensors"))
        .expect("tests/fixtures/parity/vision_encoders.safetensors");
    (meta, tensors)
}

/// The tensors of one of the fixture's `[name, shape]` lists, each filled
/// by [`rule_tensor`] with its index in the list (the reference's
/// `named_parameters` order of one module).
pub fn rule_weights(list: &Value) -> Vec<(String, Tensor)> {
    let list = list.as_array().expect("a [name, shape] list");
    list.iter()
        .enumerate()
        .map(|(i, p)| {
            let name = p[0].as_str().expect("a name").to_string();
            let shape: Vec<i64> = p[1]
                .as_array()
                .expect("a shape")
                .iter()
                .map(|d| d.as_i64().expect("a dimension"))
                .collect();
            let t = rule_tensor(i, &name, &shape);
            (name, t)
        })
        .collect()
}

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
