//! DP3Encoder parity with a PyTorch transcription (tools/make_dp3_fixture.py).
use std::collections::HashMap;
use std::path::PathBuf;

use tch::{Device, Tensor};
use vadf_dp3::{load_named, Dp3Encoder, EncoderConfig};

#[test]
fn encoder_matches_pytorch() {
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../../tests/fixtures/parity/dp3_encoder.safetensors");
    let map: HashMap<String, Tensor> = Tensor::read_safetensors(path)
        .unwrap()
        .into_iter()
        .collect();
    let vs = tch::nn::VarStore::new(Device::Cpu);
    let enc = Dp3Encoder::new(vs.root() / "obs_encoder", &EncoderConfig::dp3(5));
    let report = load_named(&vs, &map).unwrap();
    assert_eq!(report.unused, vec!["io.expected", "io.points", "io.state"]);
    let y = enc.forward(&map["io.points"], &map["io.state"]);
    let err = (&y - &map["io.expected"]).abs().max().double_value(&[]);
    eprintln!("dp3 encoder: max abs error {err:.3e}");
    assert!(err < 1e-5, "max abs error {err}");

    // a wrong state width is refused by name with both shapes
    let vs2 = tch::nn::VarStore::new(Device::Cpu);
    let _ = Dp3Encoder::new(vs2.root() / "obs_encoder", &EncoderConfig::dp3(6));
    let e = load_named(&vs2, &map).unwrap_err().to_string();
    assert!(
        e.contains("obs_encoder.state_mlp.0.weight: model [64, 6], weights [64, 5]"),
        "{e}"
    );
}
