//! Crop, farthest-point sampling and encoder shapes.
use tch::{Device, Kind, Tensor};
use vadf_dp3::{
    crop_cloud, farthest_point_sample, prepare_batch, prepare_cloud, Crop, Dp3Encoder,
    EncoderConfig,
};

#[test]
fn fps_picks_the_extremes_first() {
    // points on a line: 0 is the start, the far end is picked next, then the middle
    let line: Vec<[f32; 3]> = (0..11).map(|i| [i as f32, 0.0, 0.0]).collect();
    assert_eq!(farthest_point_sample(&line, 3), vec![0, 10, 5]);
    // the 8 corners of a cube hidden among interior points are chosen first
    let mut pts: Vec<[f32; 3]> = Vec::new();
    for x in 1..4 {
        for y in 1..4 {
            for z in 1..4 {
                pts.push([x as f32 * 0.25, y as f32 * 0.25, z as f32 * 0.25]);
            }
        }
    }
    pts.insert(0, [0.0, 0.0, 0.0]);
    for c in 1..8 {
        pts.push([(c & 1) as f32, ((c >> 1) & 1) as f32, ((c >> 2) & 1) as f32]);
    }
    let idx = farthest_point_sample(&pts, 8);
    let mut corners: Vec<[f32; 3]> = idx.iter().map(|&i| pts[i]).collect();
    corners.sort_by(|a, b| a.partial_cmp(b).unwrap());
    for p in &corners {
        assert!(p.iter().all(|&v| v == 0.0 || v == 1.0), "{corners:?}");
    }
    // k larger than the cloud is capped; each point once
    let mut all = farthest_point_sample(&line, 50);
    all.sort();
    assert_eq!(all, (0..11).collect::<Vec<_>>());
    assert!(farthest_point_sample(&[], 4).is_empty());
}

#[test]
fn crop_drops_outside_and_non_finite_points() {
    let crop = Crop {
        min: [-1.0, -1.0, 0.0],
        max: [1.0, 1.0, 2.0],
    };
    let pts = vec![
        [0.0, 0.0, 1.0],
        [1.0, 1.0, 2.0], // on the boundary: kept
        [1.5, 0.0, 1.0],
        [0.0, 0.0, -0.1],
        [f32::NAN, 0.0, 1.0],
        [0.5, -0.5, 0.5],
    ];
    assert_eq!(
        crop_cloud(&pts, Some(&crop)),
        vec![[0.0, 0.0, 1.0], [1.0, 1.0, 2.0], [0.5, -0.5, 0.5]]
    );
    assert_eq!(crop_cloud(&pts, None).len(), 5);
    assert!(Crop {
        min: [0.0; 3],
        max: [-1.0, 1.0, 1.0]
    }
    .check()
    .is_err());
}

#[test]
fn prepare_cloud_crops_samples_and_pads() {
    let crop = Crop {
        min: [0.0; 3],
        max: [10.0; 3],
    };
    let mut pts: Vec<[f32; 3]> = (0..=10).map(|i| [i as f32, 0.0, 0.0]).collect();
    pts.push([20.0, 0.0, 0.0]); // outside: would be the farthest point otherwise
    let out = prepare_cloud(&pts, Some(&crop), 3).unwrap();
    assert_eq!(
        out,
        vec![[0.0, 0.0, 0.0], [10.0, 0.0, 0.0], [5.0, 0.0, 0.0]]
    );
    // fewer points than asked: repeated cyclically
    let out = prepare_cloud(&pts[..2], Some(&crop), 5).unwrap();
    assert_eq!(out.len(), 5);
    assert_eq!(out[2], out[0]);
    assert_eq!(out[3], out[1]);
    let e = prepare_cloud(&[[20.0, 0.0, 0.0]], Some(&crop), 4)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("empty after the workspace crop") && e.contains("1 raw points"),
        "{e}"
    );
}

#[test]
fn prepare_batch_applies_fps_when_counts_differ() {
    let raw = Tensor::rand([2, 2, 40, 3], (Kind::Float, Device::Cpu));
    let out = prepare_batch(&raw, None, 16).unwrap();
    assert_eq!(out.size(), vec![2, 2, 16, 3]);
    // the first sampled point of each cloud is its point 0
    assert!(out.select(2, 0).equal(&raw.select(2, 0)));
    let same = prepare_batch(&out, None, 16).unwrap();
    assert!(same.equal(&out));
    assert!(prepare_batch(
        &Tensor::zeros([2, 40, 3], (Kind::Float, Device::Cpu)),
        None,
        16
    )
    .is_err());
}

#[test]
fn encoder_shapes_and_dp3_names() {
    let vs = tch::nn::VarStore::new(Device::Cpu);
    let cfg = EncoderConfig::dp3(9);
    let enc = Dp3Encoder::new(vs.root() / "obs_encoder", &cfg);
    vadf_dp3::init_torch_default(&vs, "obs_encoder", 0);
    assert_eq!(cfg.output_dim(), 128);
    let y = enc.forward(
        &Tensor::randn([6, 32, 3], (Kind::Float, Device::Cpu)),
        &Tensor::randn([6, 9], (Kind::Float, Device::Cpu)),
    );
    assert_eq!(y.size(), vec![6, 128]);
    let v = vs.variables();
    for (name, shape) in [
        ("obs_encoder.extractor.mlp.0.weight", vec![64, 3]),
        ("obs_encoder.extractor.mlp.1.weight", vec![64]),
        ("obs_encoder.extractor.mlp.3.weight", vec![128, 64]),
        ("obs_encoder.extractor.mlp.4.bias", vec![128]),
        ("obs_encoder.extractor.mlp.6.weight", vec![256, 128]),
        ("obs_encoder.extractor.mlp.7.weight", vec![256]),
        (
            "obs_encoder.extractor.final_projection.0.weight",
            vec![64, 256],
        ),
        ("obs_encoder.extractor.final_projection.1.weight", vec![64]),
        ("obs_encoder.state_mlp.0.weight", vec![64, 9]),
        ("obs_encoder.state_mlp.2.weight", vec![64, 64]),
    ] {
        assert_eq!(v[name].size(), shape, "{name}");
    }
    assert_eq!(v.len(), 20);
    // DP3Encoder parameter count: pointnet 3*64+64 + 128 + 64*128+128 + 256 + 128*256+256
    // + 512 + 256*64+64 + 128, state 9*64+64 + 64*64+64
    let n: i64 = v.values().map(|t| t.numel() as i64).sum();
    assert_eq!(
        n,
        256 + 128 + 8320 + 256 + 33024 + 512 + 16448 + 128 + 640 + 4160
    );
    // torch default init bound 1/sqrt(fan_in) and LayerNorm ones
    let w = &v["obs_encoder.extractor.mlp.3.weight"];
    assert!(w.abs().max().double_value(&[]) <= 1.0 / 8.0 + 1e-6);
    assert!(w.std(true).double_value(&[]) > 0.05);
    assert_eq!(
        v["obs_encoder.extractor.mlp.1.weight"]
            .mean(Kind::Float)
            .double_value(&[]),
        1.0
    );
}

#[test]
fn encoder_is_permutation_invariant_over_points() {
    let vs = tch::nn::VarStore::new(Device::Cpu);
    let enc = Dp3Encoder::new(vs.root() / "obs_encoder", &EncoderConfig::dp3(4));
    vadf_dp3::init_torch_default(&vs, "obs_encoder", 1);
    let pts = Tensor::randn([2, 20, 3], (Kind::Float, Device::Cpu));
    let perm = Tensor::randperm(20, (Kind::Int64, Device::Cpu));
    let st = Tensor::randn([2, 4], (Kind::Float, Device::Cpu));
    let a = enc.forward(&pts, &st);
    let b = enc.forward(&pts.index_select(1, &perm), &st);
    assert!(a.allclose(&b, 1e-6, 1e-6, false));
    // and sensitive to the cloud
    let c = enc.forward(&(&pts * 2.0), &st);
    assert!(!a.allclose(&c, 1e-3, 1e-3, false));
}
