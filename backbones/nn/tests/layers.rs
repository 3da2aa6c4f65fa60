//! Layer shapes, names, the DP-C parameter count and the loader's errors.
use tch::nn::VarStore;
use tch::{Device, Kind, Tensor};
use vadf_nn::*;

#[test]
fn push_t_dp_c_has_the_reference_parameter_count() {
    // Diffusion Policy's Push-T low-dim DP-C (input 2, global cond 20 x 2) has 65,783,298.
    let vs = VarStore::new(Device::Cpu);
    let _net = ConditionalUnet1D::new(&vs.root(), &UnetConfig::dp_c(2, 40)).unwrap();
    assert_eq!(count_parameters(&vs), 65_783_298);
    let names = vs.variables();
    for n in [
        "diffusion_step_encoder.1.weight",
        "diffusion_step_encoder.3.bias",
        "down_modules.0.0.blocks.0.block.0.weight",
        "down_modules.0.0.blocks.0.block.1.weight",
        "down_modules.0.0.cond_encoder.1.weight",
        "down_modules.0.0.residual_conv.weight",
        "down_modules.1.2.conv.weight",
        "mid_modules.1.blocks.1.block.1.bias",
        "up_modules.0.0.residual_conv.bias",
        "up_modules.1.2.conv.weight",
        "final_conv.0.block.0.weight",
        "final_conv.1.weight",
    ] {
        assert!(names.contains_key(n), "missing {n}");
    }
    // no downsample after the last level; no residual conv where channels agree
    assert!(!names.contains_key("down_modules.2.2.conv.weight"));
    assert!(!names.contains_key("mid_modules.0.residual_conv.weight"));
    assert_eq!(names["up_modules.0.2.conv.weight"].size(), [512, 512, 4]);
    assert_eq!(
        names["down_modules.0.0.cond_encoder.1.weight"].size(),
        [512, 296]
    );
}

#[test]
fn sinusoidal_embedding_formula() {
    let e = SinusoidalPosEmb::new(8).forward(&Tensor::from_slice(&[0i64, 5]));
    assert_eq!(e.size(), [2, 8]);
    let v = Vec::<f32>::try_from(e.reshape([-1])).unwrap();
    // t = 0: sin = 0, cos = 1
    assert_eq!(&v[..8], &[0., 0., 0., 0., 1., 1., 1., 1.]);
    for i in 0..4 {
        let f = (-(i as f64) * (10000f64).ln() / 3.0).exp();
        assert!((v[8 + i] as f64 - (5.0 * f).sin()).abs() < 1e-5);
        assert!((v[12 + i] as f64 - (5.0 * f).cos()).abs() < 1e-5);
    }
}

#[test]
fn down_and_up_sample_halve_and_double() {
    let vs = VarStore::new(Device::Cpu);
    let d = Downsample1d::new(&(vs.root() / "d"), 8);
    let u = Upsample1d::new(&(vs.root() / "u"), 8);
    let x = Tensor::randn([2, 8, 16], (Kind::Float, Device::Cpu));
    assert_eq!(d.forward(&x).size(), [2, 8, 8]);
    assert_eq!(u.forward(&x).size(), [2, 8, 32]);
}

#[test]
fn residual_block_film_and_shapes() {
    let vs = VarStore::new(Device::Cpu);
    let b = ConditionalResidualBlock1D::new(&(vs.root() / "b"), 4, 8, 6, 3, 4, true);
    let x = Tensor::randn([3, 4, 10], (Kind::Float, Device::Cpu));
    let c = Tensor::randn([3, 6], (Kind::Float, Device::Cpu));
    let y = b.forward(&x, &c);
    assert_eq!(y.size(), [3, 8, 10]);
    // the condition matters
    let y2 = b.forward(&x, &(c + 1.0));
    assert!((y - y2).abs().max().double_value(&[]) > 1e-4);
    let v = vs.variables();
    assert_eq!(v["b.cond_encoder.1.weight"].size(), [16, 6]);
    assert!(v.contains_key("b.residual_conv.weight"));
}

fn tiny() -> (VarStore, ConditionalUnet1D) {
    let vs = VarStore::new(Device::Cpu);
    let cfg = UnetConfig {
        input_dim: 2,
        global_cond_dim: Some(6),
        diffusion_step_embed_dim: 16,
        down_dims: vec![16, 32],
        kernel_size: 5,
        n_groups: 8,
        cond_predict_scale: true,
    };
    let net = ConditionalUnet1D::new(&vs.root(), &cfg).unwrap();
    (vs, net)
}

#[test]
fn forward_validates_inputs() {
    let (_vs, net) = tiny();
    let f = (Kind::Float, Device::Cpu);
    let s = Tensor::randn([2, 8, 2], f);
    let t = Tensor::from_slice(&[3i64, 4]);
    let g = Tensor::randn([2, 6], f);
    assert_eq!(net.forward(&s, &t, Some(&g)).unwrap().size(), [2, 8, 2]);
    // a scalar timestep is broadcast
    assert!(net.forward(&s, &Tensor::from(3i64), Some(&g)).is_ok());
    let named = |r: Result<Tensor, NnError>| match r.unwrap_err() {
        NnError::Shape { tensor, .. } => tensor,
        e => panic!("{e}"),
    };
    assert_eq!(
        named(net.forward(&Tensor::randn([2, 8, 3], f), &t, Some(&g))),
        "sample"
    );
    assert_eq!(
        named(net.forward(&Tensor::randn([2, 7, 2], f), &t, Some(&g))),
        "sample"
    );
    assert_eq!(
        named(net.forward(&s, &Tensor::from_slice(&[1i64, 2, 3]), Some(&g))),
        "timesteps"
    );
    assert_eq!(
        named(net.forward(&s, &t, Some(&Tensor::randn([2, 5], f)))),
        "global_cond"
    );
    assert_eq!(named(net.forward(&s, &t, None)), "global_cond");
    let g64 = g.to_kind(Kind::Double);
    assert_eq!(named(net.forward(&s, &t, Some(&g64))), "global_cond");
    assert_eq!(
        named(net.forward(&s.to_kind(Kind::Double), &t, Some(&g))),
        "sample"
    );
}

#[test]
fn config_errors_are_named() {
    let bad = |f: fn(&mut UnetConfig)| {
        let mut c = UnetConfig::dp_c(2, 40);
        f(&mut c);
        c.validate().unwrap_err().to_string()
    };
    assert!(bad(|c| c.kernel_size = 4).contains("kernel_size"));
    assert!(bad(|c| c.down_dims = vec![]).contains("down_dims"));
    assert!(bad(|c| c.down_dims = vec![256, 500]).contains("multiple of n_groups"));
    assert!(bad(|c| c.diffusion_step_embed_dim = 7).contains("diffusion_step_embed_dim"));
}

#[test]
fn loader_names_missing_and_misshaped_tensors() {
    let (vs, _net) = tiny();
    let mut all: Vec<(String, Tensor)> = vs
        .variables()
        .into_iter()
        .map(|(n, t)| (n, t.detach().copy() + 0.5))
        .collect();
    all.sort_by(|a, b| a.0.cmp(&b.0));
    // prefixed names: the error suggests stripping the prefix
    let prefixed: Vec<(String, Tensor)> = all
        .iter()
        .map(|(n, t)| (format!("model.{n}"), t.shallow_clone()))
        .collect();
    let e = load_dp_state_dict(&vs, &prefixed).unwrap_err().to_string();
    assert!(e.contains("strip the prefix `model.`"), "{e}");
    let ok = load_dp_state_dict(&vs, &strip_prefix(prefixed, "model.")).unwrap();
    assert_eq!(ok.loaded, all.len());
    let (n0, t0) = &all[0];
    assert!(vs.variables()[n0].equal(t0));

    // missing
    let missing: Vec<_> = all[1..]
        .iter()
        .map(|(n, t)| (n.clone(), t.shallow_clone()))
        .collect();
    let e = load_dp_state_dict(&vs, &missing).unwrap_err();
    assert!(
        matches!(&e, NnError::MissingTensor { name, .. } if name == n0),
        "{e}"
    );
    // mis-shaped: names it and both shapes; nothing written
    let mut wrong: Vec<_> = all
        .iter()
        .map(|(n, t)| (n.clone(), t.shallow_clone() * 0.0))
        .collect();
    let last = wrong.len() - 1;
    wrong[last].1 = Tensor::zeros([3, 3], (Kind::Float, Device::Cpu));
    let e = load_dp_state_dict(&vs, &wrong).unwrap_err().to_string();
    assert!(e.contains(&all[last].0) && e.contains("[3, 3]"), "{e}");
    assert!(vs.variables()[n0].equal(t0), "a failed load wrote weights");
    // extra tensors are reported, not fatal
    let mut extra: Vec<_> = all
        .iter()
        .map(|(n, t)| (n.clone(), t.shallow_clone()))
        .collect();
    extra.push((
        "normalizer.scale".into(),
        Tensor::ones([2], (Kind::Float, Device::Cpu)),
    ));
    assert_eq!(
        load_dp_state_dict(&vs, &extra).unwrap().unused,
        vec!["normalizer.scale".to_string()]
    );
}
