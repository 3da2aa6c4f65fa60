//! `vadf import` of image policies: a DP image policy `state_dict` and a
//! LeRobot image policy (its `config.json` written by lerobot 0.4.4's
//! `_save_pretrained`) become vadf checkpoints whose network reproduces the
//! reference's noise prediction from frames and state (through `vadf inspect
//! forward`). The weights (ResNet-18's 45 MB) are rebuilt here from the
//! reference's parameter names by the fixtures' rule
//! (tools/make_vision_fixtures.py); the files are laid out as the references
//! write them. Mismatched configs are named errors.
use std::path::{Path, PathBuf};

use serde_json::Value;
use tch::Tensor;
use vadf_runtime::checkpoint::Weights;
use vadf_vision::testing::{read_fixture, rule_weights};

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures")
}

struct Fixture {
    meta: Value,
    tensors: Vec<(String, Tensor)>,
}

impl Fixture {
    fn read() -> Self {
        let (meta, tensors) = read_fixture();
        Fixture { meta, tensors }
    }

    fn get(&self, name: &str) -> Tensor {
        self.tensors
            .iter()
            .find(|(n, _)| n == name)
            .unwrap()
            .1
            .shallow_clone()
    }

    /// The tensors of one `[name, shape]` list, filled by the rule (indices
    /// restart at 0 per list, as `rule_fill` runs per module).
    fn rule_weights(&self, path: &[&str]) -> Vec<(String, Tensor)> {
        rule_weights(path.iter().fold(&self.meta, |v, k| &v[*k]))
    }

    /// `vadf inspect forward` on the fixture's policy inputs; the relative
    /// max difference from `expected`.
    fn forward_error(&self, ckpt: &Path, tmp: &Path, expected: &str) -> f64 {
        let inputs = tmp.join("inputs.safetensors");
        Tensor::write_safetensors(
            &[
                ("sample", self.get("policy.sample")),
                ("timestep", self.get("policy.timestep")),
                ("obs", self.get("policy.state")),
                ("image", self.get("policy.images")),
            ],
            &inputs,
        )
        .unwrap();
        let out = tmp.join("out.safetensors");
        vadf::cli::inspect::forward(ckpt, &inputs, &out, Weights::Ema, &Default::default())
            .unwrap();
        let out = Tensor::read_safetensors(&out).unwrap();
        let got = out
            .iter()
            .find(|(n, _)| n == "output")
            .unwrap()
            .1
            .shallow_clone();
        let want = self.get(expected);
        assert_eq!(got.size(), want.size());
        let scale = want.abs().max().double_value(&[]).max(1.0);
        (got - want).abs().max().double_value(&[]) / scale
    }
}

fn write(path: &Path, tensors: &[(String, Tensor)]) {
    Tensor::write_safetensors(tensors, path).unwrap();
}

fn normaliser(key: &str, scale: f32, offset: f32, dim: i64) -> Vec<(String, Tensor)> {
    ["scale", "offset"]
        .iter()
        .zip([scale, offset])
        .map(|(w, v)| {
            (
                format!("normalizer.params_dict.{key}.{w}"),
                Tensor::full([dim], v as f64, (tch::Kind::Float, tch::Device::Cpu)),
            )
        })
        .collect()
}

/// A DP image policy state_dict: `obs_encoder.*`, `model.*` and the
/// `LinearNormalizer` of agent_pos, action and image (DP's range normaliser).
fn dp_state_dict(f: &Fixture, image_scale: f32) -> Vec<(String, Tensor)> {
    let mut t = f.rule_weights(&["dp_policy", "obs_encoder"]);
    t.extend(f.rule_weights(&["dp_policy", "model"]));
    t.extend(normaliser("agent_pos", 1.0, 0.0, 2));
    t.extend(normaliser("action", 1.0, 0.0, 2));
    t.extend(normaliser("image", image_scale, -1.0, 1));
    t
}

#[test]
fn dp_image_policy_imports_and_matches_diffusion_policy() {
    tch::set_num_threads(1);
    let f = Fixture::read();
    let tmp = tempfile::tempdir().unwrap();
    let sd = tmp.path().join("policy.safetensors");
    write(&sd, &dp_state_dict(&f, 2.0));
    let ckpt = tmp.path().join("ck");
    let config = root().join("import/image-dp.toml");
    let r = vadf::cli::import::import_dp(&sd, &config, &ckpt, "agent_pos").unwrap();
    assert!(r.unused.is_empty(), "{:?}", r.unused);
    let err = f.forward_error(&ckpt, tmp.path(), "dp_policy.expected");
    // The expected values were computed by PyTorch on the machine that made
    // the fixture; libtorch's convolution kernels differ by CPU (AVX2 vs
    // AVX-512), and through ResNet-18 + the U-Net the sums' order shows:
    // below 1e-5 on the fixture's AVX2 EPYC, 3.4e-5 on an AVX-512 Xeon.
    assert!(err <= 1e-4, "relative max |vadf - DP| = {err}");

    // an image normaliser other than DP's range normaliser is refused by name
    write(&sd, &dp_state_dict(&f, 1.0));
    let e = vadf::cli::import::import_dp(&sd, &config, &tmp.path().join("ck2"), "agent_pos")
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("`normalizer.params_dict.image.scale`") && e.contains("range"),
        "{e}"
    );
    // a state-only config for an image checkpoint names the encoder's tensor
    write(&sd, &dp_state_dict(&f, 2.0));
    let state_only = tmp.path().join("state-only.toml");
    let text = std::fs::read_to_string(&config).unwrap();
    let text = text.replace("image_size = [96, 96]\n", "").replace(
        "[backbone.image_encoder]\nkind = \"dp\"\ncrop = [76, 76]\n",
        "",
    );
    std::fs::write(&state_only, text).unwrap();
    let e = vadf::cli::import::import_dp(&sd, &state_only, &tmp.path().join("ck3"), "agent_pos")
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("`obs_encoder.key_model_map.image.") && e.contains("is an image encoder's"),
        "{e}"
    );
}

/// A LeRobot image policy directory: its `config.json` and a
/// `model.safetensors` with every parameter and the `pos_grid` buffer.
fn lerobot_dir(f: &Fixture, dir: &Path, config_json: &str) {
    std::fs::create_dir_all(dir).unwrap();
    std::fs::write(dir.join("config.json"), config_json).unwrap();
    let mut t = f.rule_weights(&["lerobot_policy", "policy"]);
    // LeRobot's buffer for the 3x3 feature map of an 84x84 crop (equal to
    // its own: backbones/vision/tests/parity.rs)
    t.push((
        "diffusion.rgb_encoder.pool.pos_grid".into(),
        vadf_vision::keypoint_grid(3, 3),
    ));
    write(&dir.join("model.safetensors"), &t);
}

#[test]
fn lerobot_image_policy_imports_and_matches_lerobot() {
    tch::set_num_threads(1);
    let f = Fixture::read();
    let tmp = tempfile::tempdir().unwrap();
    let json = std::fs::read_to_string(root().join("import/lerobot-image/config.json")).unwrap();
    let dir = tmp.path().join("lerobot");
    lerobot_dir(&f, &dir, &json);
    let config = root().join("import/image-lerobot.toml");
    let ckpt = tmp.path().join("ck");
    let r = vadf::cli::import::import_lerobot(&dir, &config, &ckpt, true).unwrap();
    assert_eq!(
        r.unused,
        vec!["diffusion.rgb_encoder.pool.pos_grid".to_string()]
    );
    let err = f.forward_error(&ckpt, tmp.path(), "lerobot_policy.expected");
    assert!(err <= 1e-5, "relative max |vadf - LeRobot| = {err}");

    // a crop or keypoint count other than config.json's is named
    let mut v: Value = serde_json::from_str(&json).unwrap();
    v["crop_shape"] = serde_json::json!([80, 80]);
    v["spatial_softmax_num_keypoints"] = serde_json::json!(16);
    let bad = tmp.path().join("bad");
    lerobot_dir(&f, &bad, &v.to_string());
    let e = vadf::cli::import::import_lerobot(&bad, &config, &tmp.path().join("ck2"), true)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("crop (crop_shape)") && e.contains("keypoints (spatial_softmax_num_keypoints)"),
        "{e}"
    );
}
