//! Both encoders against the reference Python on the same weights
//! (fixtures: tools/make_vision_fixtures.py, DP's encoder around the real
//! torchvision ResNet-18, LeRobot's real `DiffusionRgbEncoder`): the
//! parameter names and shapes are exactly the references', and the
//! eval-mode features agree to 1e-5.
use serde_json::Value;
use tch::nn::VarStore;
use tch::{Device, Tensor};
use vadf_vision::testing::{read_fixture as fixture, rule_weights};
use vadf_vision::{keypoint_grid, EncoderKind, ImageEncoder, ImageEncoderConfig};

fn get<'a>(t: &'a [(String, Tensor)], name: &str) -> &'a Tensor {
    &t.iter().find(|(n, _)| n == name).unwrap().1
}

/// Builds the encoder, checks its variables are the reference's (names
/// through `ours`), fills them by the fixture's rule and returns it.
fn build(
    meta: &Value,
    config: &ImageEncoderConfig,
    ours: impl Fn(&str) -> String,
) -> (VarStore, ImageEncoder) {
    let vs = VarStore::new(Device::Cpu);
    let enc = ImageEncoder::new(&vs.root(), config, [96, 96]).unwrap();
    let reference = rule_weights(&meta["params"]);
    let mut vars = vs.variables();
    assert_eq!(vars.len(), reference.len(), "parameter count");
    tch::no_grad(|| {
        for (name, w) in &reference {
            let mut v = vars
                .remove(&ours(name))
                .unwrap_or_else(|| panic!("{name}: no variable {}", ours(name)));
            assert_eq!(v.size(), w.size(), "{name}");
            v.copy_(w);
        }
    });
    (vs, enc)
}

fn assert_close(ours: &Tensor, expected: &Tensor, what: &str) {
    assert_eq!(ours.size(), expected.size(), "{what}");
    let scale = expected.abs().max().double_value(&[]).max(1.0);
    let diff = (ours - expected).abs().max().double_value(&[]);
    assert!(
        diff <= 1e-5 * scale,
        "{what}: max |diff| {diff} (scale {scale})"
    );
}

#[test]
fn dp_encoder_matches_diffusion_policys_on_the_same_weights() {
    let (meta, t) = fixture();
    let mut c = ImageEncoderConfig::new(EncoderKind::Dp);
    c.crop = Some([76, 76]);
    let (_vs, enc) = build(&meta["dp"], &c, |n| n.to_string());
    assert_eq!(enc.feature_dim(), 512);
    let out = tch::no_grad(|| enc.forward(get(&t, "frames"), false)).unwrap();
    assert_close(&out, get(&t, "dp.expected"), "dp features");
}

#[test]
fn lerobot_encoder_matches_lerobots_on_the_same_weights() {
    let (meta, t) = fixture();
    let mut c = ImageEncoderConfig::new(EncoderKind::Lerobot);
    c.crop = Some([84, 84]);
    let (_vs, enc) = build(&meta["lerobot"], &c, |n| {
        n.strip_prefix("diffusion.").unwrap().to_string()
    });
    assert_eq!(enc.feature_dim(), 64);
    let out = tch::no_grad(|| enc.forward(get(&t, "frames"), false)).unwrap();
    assert_close(&out, get(&t, "lerobot.expected"), "lerobot features");
    // the keypoint grid LeRobot registers as a buffer, for its 3x3 feature map
    let grid: Vec<f32> = meta["lerobot"]["buffers"]["diffusion.rgb_encoder.pool.pos_grid"]
        .as_array()
        .unwrap()
        .iter()
        .flat_map(|r| {
            r.as_array()
                .unwrap()
                .iter()
                .map(|v| v.as_f64().unwrap() as f32)
        })
        .collect();
    assert_eq!(
        Vec::<f32>::try_from(keypoint_grid(3, 3).view([-1])).unwrap(),
        grid
    );
}

#[test]
fn training_mode_crops_at_random_and_eval_is_deterministic() {
    let (meta, t) = fixture();
    let mut c = ImageEncoderConfig::new(EncoderKind::Dp);
    c.crop = Some([76, 76]);
    let (_vs, enc) = build(&meta["dp"], &c, |n| n.to_string());
    let x = get(&t, "frames");
    tch::no_grad(|| {
        let a = enc.forward(x, false).unwrap();
        let b = enc.forward(x, false).unwrap();
        assert_eq!((&a - &b).abs().max().double_value(&[]), 0.0);
        tch::manual_seed(1);
        let r = enc.forward(x, true).unwrap();
        assert!(
            (&r - &a).abs().max().double_value(&[]) > 1e-4,
            "a random crop changes the features"
        );
    });
}
