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
    tiny_with(true)
}

fn tiny_with(cond_predict_scale: bool) -> (VarStore, ConditionalUnet1D) {
    let vs = VarStore::new(Device::Cpu);
    let cfg = UnetConfig {
        input_dim: 2,
        global_cond_dim: Some(6),
        diffusion_step_embed_dim: 16,
        down_dims: vec![16, 32],
        kernel_size: 5,
        n_groups: 8,
        cond_predict_scale,
    };
    let net = ConditionalUnet1D::new(&vs.root(), &cfg).unwrap();
    (vs, net)
}

#[test]
fn a_planned_process_predicts_what_forward_does_at_each_step() {
    let f = (Kind::Float, Device::Cpu);
    for scale in [true, false] {
        let (_vs, net) = tiny_with(scale);
        for b in [1, 3] {
            let g = Tensor::randn([b, 6], f);
            let steps = [99i64, 40, 7, 0];
            let plan = net.plan(&steps, Some(&g), b).unwrap();
            for (i, &t) in steps.iter().enumerate() {
                let s = Tensor::randn([b, 8, 2], f);
                let want = net.forward(
                    &s,
                    &Tensor::full([b], t, (Kind::Int64, Device::Cpu)),
                    Some(&g),
                );
                let got = net.forward_planned(&s, &plan, i).unwrap();
                let diff = (got - want.unwrap()).abs().max().double_value(&[]);
                assert!(diff < 1e-5, "scale {scale}, batch {b}, step {i}: {diff}");
            }
            // another batch or a step past the plan is an error
            assert!(net
                .forward_planned(&Tensor::randn([b + 1, 8, 2], f), &plan, 0)
                .is_err());
            assert!(net
                .forward_planned(&Tensor::randn([b, 8, 2], f), &plan, 4)
                .is_err());
        }
        assert!(net.plan(&[1], Some(&Tensor::randn([2, 5], f)), 2).is_err());
    }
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

fn tensors(vs: &VarStore) -> Vec<(String, Tensor)> {
    let mut all: Vec<(String, Tensor)> = vs
        .variables()
        .into_iter()
        .map(|(n, t)| (n, t.detach().copy() + 0.5))
        .collect();
    all.sort_by(|a, b| a.0.cmp(&b.0));
    all
}

fn report(e: NnError) -> LoadReport {
    match e {
        NnError::Weights(r) => *r,
        other => panic!("not a weights error: {other}"),
    }
}

#[test]
fn loader_copies_and_suggests_the_prefix_to_strip() {
    let (vs, _net) = tiny();
    let all = tensors(&vs);
    let prefixed: Vec<(String, Tensor)> = all
        .iter()
        .map(|(n, t)| (format!("model.{n}"), t.shallow_clone()))
        .collect();
    let e = load_strict(&vs, &prefixed, |_| false)
        .unwrap_err()
        .to_string();
    assert!(e.contains("strip the prefix `model.`"), "{e}");
    // and the other way round
    let under = VarStore::new(Device::Cpu);
    let _ = (under.root() / "model").zeros("w", &[2]);
    let bare = [(
        "w".to_string(),
        Tensor::zeros([2], (Kind::Float, Device::Cpu)),
    )];
    let e = load_strict(&under, &bare, |_| false)
        .unwrap_err()
        .to_string();
    assert!(e.contains("they lack the prefix `model.`"), "{e}");
    let ok = load_strict(&vs, &strip_prefix(&prefixed, "model"), |_| false).unwrap();
    assert_eq!(ok.loaded, all.len());
    assert!(ok.fits() && ok.unused.is_empty());
    let (n0, t0) = &all[0];
    assert!(vs.variables()[n0].equal(t0));
    // float64 weights convert to the variables' float32
    let f64s: Vec<_> = all
        .iter()
        .map(|(n, t)| (n.clone(), t.to_kind(Kind::Double) * 2.0))
        .collect();
    load_strict(&vs, &f64s, |_| false).unwrap();
    assert_eq!(vs.variables()[n0].kind(), Kind::Float);
    assert!(vs.variables()[n0].equal(&(t0 * 2.0)));
}

#[test]
fn loader_refuses_missing_unexpected_misshaped_and_wrong_kind_naming_each() {
    let (vs, _net) = tiny();
    let all = tensors(&vs);
    let before = vs.variables()[&all[0].0].copy();
    let last = all.len() - 1;
    let mut bad: Vec<(String, Tensor)> = all[1..]
        .iter()
        .map(|(n, t)| (n.clone(), t.shallow_clone()))
        .collect();
    let i = bad.len() - 1;
    bad[i].1 = Tensor::zeros([3, 3], (Kind::Float, Device::Cpu));
    let k = bad.len() - 2;
    bad[k].1 = bad[k].1.to_kind(Kind::Int64);
    bad.push((
        "normalizer.scale".into(),
        Tensor::ones([2], (Kind::Float, Device::Cpu)),
    ));
    let e = load_strict(&vs, &bad, |_| false).unwrap_err();
    let msg = e.to_string();
    let r = report(e);
    assert_eq!(r.missing, vec![(all[0].0.clone(), all[0].1.size())]);
    assert_eq!(
        r.unexpected,
        vec![("normalizer.scale".to_string(), vec![2])]
    );
    assert_eq!(
        r.mismatched,
        vec![(all[last].0.clone(), all[last].1.size(), vec![3, 3])]
    );
    assert_eq!(
        r.wrong_kind,
        vec![(all[last - 1].0.clone(), Kind::Float, Kind::Int64)]
    );
    assert_eq!(r.loaded, 0);
    for (name, what) in [
        (&all[0].0, "is missing"),
        (
            &"normalizer.scale".to_string(),
            "is not a variable of the model",
        ),
        (&all[last].0, "weights [3, 3]"),
        (&all[last - 1].0, "weights Int64"),
    ] {
        assert!(
            msg.contains(&format!("`{name}`")) && msg.contains(what),
            "{msg}"
        );
    }
    assert!(
        vs.variables()[&all[0].0].equal(&before),
        "a failed load wrote weights"
    );
    // set aside by the caller: listed, not refused
    let mut extra: Vec<_> = all
        .iter()
        .map(|(n, t)| (n.clone(), t.shallow_clone()))
        .collect();
    extra.push((
        "normalizer.scale".into(),
        Tensor::ones([2], (Kind::Float, Device::Cpu)),
    ));
    let r = load_strict(&vs, &extra, |n| n.starts_with("normalizer.")).unwrap();
    assert_eq!(r.unused, vec!["normalizer.scale".to_string()]);
    // names in the caller's spelling
    let r = report(
        load_strict(&vs, &all[1..], |_| false)
            .unwrap_err()
            .map_names(|n| format!("diffusion.unet.{n}")),
    );
    assert_eq!(r.missing[0].0, format!("diffusion.unet.{}", all[0].0));
}
